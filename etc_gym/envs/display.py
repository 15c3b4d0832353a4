"""Which render modes an environment declares here: ``"human"`` only where a window can open.

Imports nothing but the standard library, so that every environment can declare its render
modes without loading matplotlib (:mod:`etc_gym.envs.rendering` is imported only by an
environment that renders).

Every etc-gym environment *accepts* ``render_mode="human"`` (without a display it warns once and
shows nothing), but an environment's ``metadata["render_modes"]`` lists ``"human"`` only where a
display exists: Gymnasium's environment checker makes and renders one environment per declared
mode, and on a headless machine the ``"human"`` one could only warn.
"""

from __future__ import annotations

import os
import sys

__all__ = ["ALL_RENDER_MODES", "NON_INTERACTIVE_BACKENDS", "display_problem", "declared_render_modes"]

ALL_RENDER_MODES = ["human", "rgb_array"]
"""The render modes every etc-gym environment accepts."""

NON_INTERACTIVE_BACKENDS = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}
"""matplotlib backends that draw into files or memory only."""


def display_problem() -> str | None:
    """Why no window can open here, judged from the environment variables alone (no matplotlib
    import): a Linux machine with neither ``DISPLAY`` nor ``WAYLAND_DISPLAY``, or ``MPLBACKEND``
    naming a non-interactive backend; None where one probably can."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    backend = os.environ.get("MPLBACKEND", "").strip().lower()
    if backend in NON_INTERACTIVE_BACKENDS or "inline" in backend:
        return f"matplotlib's backend {backend!r} (MPLBACKEND) is not interactive"
    return None


def declared_render_modes(render_mode: str | None = None) -> list[str]:
    """The render modes an environment made with ``render_mode`` declares in its
    ``metadata["render_modes"]``: ``["human", "rgb_array"]`` where a display exists, else
    ``["rgb_array"]``, and always its own mode (a ``"human"`` environment made on a headless
    machine declares it, so Gymnasium's checks of its own mode pass)."""
    if display_problem() is None or render_mode == "human":
        return list(ALL_RENDER_MODES)
    return [mode for mode in ALL_RENDER_MODES if mode != "human"]
