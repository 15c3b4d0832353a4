"""Rendering of the event-triggered environments: a cheap episode history and a frame renderer.

:class:`~etc_gym.envs.etc_env.EventTriggeredEnv` and
:class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv` import this module only when a render
mode is set, so unrendered environments never load matplotlib.  Numpy and matplotlib only.  ``rgb_array`` frames come from a private Agg canvas
(no pyplot, so the global matplotlib backend is never touched); ``human`` shows those frames in a
pyplot window and is only imported when asked for.

    history = EpisodeHistory(n_states=plant.n, dt=env.dt, window=2.0)   # in the env's __init__
    history.append(t, x, error_v_norm, threshold, updated)              # in reset/step, if render_mode
    renderer = Renderer(plant.state_labels, env.dt, plant_kind="mip")    # lazily, on the first render()
    frame = renderer.render_rgb(history)                                 # (H, W, 3) uint8, fixed shape
    renderer.render_human(history); renderer.close()

A frame shows the state trajectories over the last ``window`` seconds, ``|e_v|`` against the
paper's threshold ``sigma (|w| + |y|^(p+1))`` on a log scale, the update instants as ticks along
the bottom of every time axis and, for the Mobile Inverted Pendulum (``plant_kind="mip"``), a
side view of the robot (wheel at the longitudinal position ``atanh(x2)``, pendulum tilted by the
pitch ``x3``) and a top view of the robot-frame position trail ``(atanh(x1), atanh(x2))``.
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle
from matplotlib.ticker import LogLocator, MaxNLocator, NullFormatter, NullLocator
from matplotlib.transforms import Bbox

from etc_gym.errors import EtcGymError

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant

__all__ = [
    "EpisodeHistory",
    "Renderer",
    "NoDisplayError",
    "PLANT_KINDS",
    "RENDER_MODES",
    "check_render_mode",
    "warn_no_render_mode",
]

RENDER_MODES = ["human", "rgb_array"]
"""The render modes of every etc-gym environment."""

PLANT_KINDS = ("generic", "mip")

# Drawing constants for the MIP side view.  The wheel radius is the model's r (MIP_CONSTANTS);
# the body length is illustrative (the model only fixes Mb*l = b5).
_MIP_WHEEL_RADIUS = 0.25
_MIP_BODY_LENGTH = 0.8
_ATANH_CLIP = 1.0 - 1e-9


def check_render_mode(render_mode: str | None, modes: Sequence[str]) -> None:
    """Raise the error of Gymnasium's environment checker for a render mode not in ``modes``.

    Gymnasium's own environments (e.g. CartPole) store any ``render_mode``; ``gymnasium.make``
    warns and the ``PassiveEnvChecker`` then fails the first ``render()`` with this
    ``AssertionError``.  etc-gym raises it at construction (explicitly, so ``python -O`` keeps it).
    """
    if render_mode is not None and render_mode not in modes:
        raise AssertionError(
            "The environment was initialized successfully however with an unsupported render mode. "
            f"Render mode: {render_mode}, modes: {list(modes)}"
        )


def warn_no_render_mode(env_id: str | None, maker: str = "make") -> None:
    """The warning of Gymnasium's classic-control envs for ``render()`` without a render mode."""
    import gymnasium as gym  # noqa: PLC0415

    gym.logger.warn(
        "You are calling render method without specifying any render mode. "
        "You can specify the render_mode at initialization, "
        f'e.g. gym.{maker}("{env_id or "etc_gym:etc_gym/CenterManifoldExample1-v0"}", render_mode="rgb_array")'
    )


class NoDisplayError(EtcGymError, RuntimeError):
    """``render_human`` was asked for on a machine without a usable interactive display."""


class EpisodeHistory:
    """Ring buffer of the last ``window`` seconds (or ``window_steps`` check instants) of an episode.

    Each sample is ``(time, x (n,), |e_v|, threshold, updated)``.  :meth:`append` only writes into
    preallocated arrays (about 1 us per call); nothing is allocated until a frame is drawn.

    :param n_states: plant dimension ``n``.
    :param dt: check period in seconds (sets the capacity from ``window``).
    :param window: seconds kept (default 2 s); ignored if ``window_steps`` is given.
    :param window_steps: number of check instants kept.
    """

    __slots__ = ("n", "dt", "capacity", "_t", "_x", "_ev", "_thr", "_upd", "_i", "_count")

    def __init__(self, n_states: int, dt: float, window: float = 2.0, window_steps: int | None = None) -> None:
        if n_states < 1:
            raise ValueError(f"n_states must be >= 1, got {n_states}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if window_steps is None:
            if not window > 0:
                raise ValueError(f"window must be > 0 seconds, got {window}")
            window_steps = int(round(window / dt)) + 1
        if window_steps < 2:
            raise ValueError(f"the history must hold at least 2 samples, got {window_steps}")
        self.n = int(n_states)
        self.dt = float(dt)
        self.capacity = int(window_steps)
        self._t = np.zeros(self.capacity)
        self._x = np.zeros((self.capacity, self.n))
        self._ev = np.zeros(self.capacity)
        self._thr = np.zeros(self.capacity)
        self._upd = np.zeros(self.capacity, dtype=bool)
        self._i = 0
        self._count = 0

    @property
    def window(self) -> float:
        """Time span covered by a full buffer, seconds."""
        return (self.capacity - 1) * self.dt

    def __len__(self) -> int:
        return self._count

    def clear(self) -> None:
        """Forget every sample (call on reset)."""
        self._i = 0
        self._count = 0

    def append(self, time: float, state, error_v: float, threshold: float, updated: bool) -> None:
        """Record one check instant (``state`` is copied)."""
        i = self._i
        self._t[i] = time
        self._x[i] = state
        self._ev[i] = error_v
        self._thr[i] = threshold
        self._upd[i] = updated
        i += 1
        self._i = 0 if i == self.capacity else i
        if self._count < self.capacity:
            self._count += 1

    def _ordered(self, a: np.ndarray) -> np.ndarray:
        if self._count < self.capacity:
            return a[: self._count]
        return np.concatenate((a[self._i :], a[: self._i]))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(t, x, e_v, threshold, updated)`` in time order (copies for a full buffer, views otherwise)."""
        return (
            self._ordered(self._t),
            self._ordered(self._x),
            self._ordered(self._ev),
            self._ordered(self._thr),
            self._ordered(self._upd),
        )

    def latest(self) -> tuple[float, np.ndarray] | None:
        """``(time, state)`` of the newest sample, or None if empty."""
        if self._count == 0:
            return None
        j = self._i - 1
        return float(self._t[j]), self._x[j].copy()


def _even(v: int) -> int:
    v = int(v)
    return v if v % 2 == 0 else v + 1


def _ticks_xy(times: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """NaN-separated vertical segments at ``times`` from 0 to ``height`` (axes fraction)."""
    m = times.size
    xs = np.empty(3 * m)
    ys = np.empty(3 * m)
    xs[0::3] = times
    xs[1::3] = times
    xs[2::3] = np.nan
    ys[0::3] = 0.0
    ys[1::3] = height
    ys[2::3] = np.nan
    return xs, ys


def _split(parts: Sequence[tuple[str, bool]]) -> tuple[str, list[tuple[int, str]]]:
    """``(text, is_value)`` parts -> (static template with the values blanked, [(column, value)])."""
    static, values, col = [], [], 0
    for text, is_value in parts:
        if is_value:
            static.append(" " * len(text))
            values.append((col, text))
        else:
            static.append(text)
        col += len(text)
    return "".join(static), values


def _status_parts(t_end: float, n_upd: int, window: float, iet_ms: float | None, since_ms: float | None):
    return [
        ("t =", False),
        (f"{t_end:8.3f}", True),
        (" s |", False),
        (f"{n_upd:4d}", True),
        (f" updates in last {window:.3g} s | mean inter-event", False),
        (f"{iet_ms:7.1f}" if iet_ms is not None else "      -", True),
        (" ms | last update", False),
        (f"{since_ms:7.1f}" if since_ms is not None else "      -", True),
        (" ms ago", False),
    ]


def _side_lines(alpha_deg: float, s: float, lateral: float, v: float):
    return [
        [("pitch", False), (f"{alpha_deg:+9.2f}", True), (" deg", False)],
        [("long.", False), (f"{s:+9.3f}", True), (" m", False)],
        [("lat. ", False), (f"{lateral:+9.3f}", True), (" m", False)],
        [("v    ", False), (f"{v:+9.3f}", True), (" m/s", False)],
    ]


class _GlyphFont:
    """Pre-rendered monospace glyphs composited with numpy onto a frame.

    matplotlib spends ~0.1 ms per character on every text draw; the numbers that change every
    frame are instead stamped from these cached antialiased masks (a few us per character), into
    the blank columns of a static monospace template drawn by matplotlib with the background.
    """

    CHARS = "0123456789+-.e"

    def __init__(self, fontsize: float, dpi: int, family: str = "monospace") -> None:
        from matplotlib.font_manager import FontProperties

        prop = FontProperties(family=family, size=fontsize)
        px = fontsize * dpi / 72.0
        self.pad = 3
        cell_w = int(math.ceil(px)) + 2 * self.pad
        cell_h = int(math.ceil(2.0 * px)) + 2 * self.pad
        self.baseline = int(math.ceil(1.3 * px)) + self.pad  # row of the baseline in a mask
        n = len(self.CHARS)
        fig = Figure(figsize=(n * cell_w / dpi, cell_h / dpi), dpi=dpi, facecolor="white")
        canvas = FigureCanvasAgg(fig)
        for i, ch in enumerate(self.CHARS):
            fig.text(
                (i * cell_w + self.pad) / (n * cell_w),
                1.0 - self.baseline / cell_h,
                ch,
                ha="left",
                va="baseline",
                fontproperties=prop,
                color="black",
            )
        canvas.draw()
        gray = np.asarray(canvas.buffer_rgba())[:, :, 0].astype(np.float32)
        alpha = (255.0 - gray) / 255.0
        self.masks = {ch: alpha[:, i * cell_w : (i + 1) * cell_w, None].copy() for i, ch in enumerate(self.CHARS)}
        w, _, _ = canvas.get_renderer().get_text_width_height_descent("0" * 40, prop, ismath=False)
        self.advance = w / 40.0
        self.prop = prop

    def stamp(self, frame: np.ndarray, x0: float, baseline: float, col: int, text: str) -> None:
        """Draw ``text`` at character column ``col`` of a left/baseline-anchored template whose
        anchor is at pixel ``x0`` (from the left) and row ``baseline`` (from the top)."""
        H, W = frame.shape[:2]
        r0 = int(round(baseline)) - self.baseline
        for j, ch in enumerate(text):
            mask = self.masks.get(ch)
            if mask is None:
                continue
            c0 = int(round(x0 + (col + j) * self.advance)) - self.pad
            h, w = mask.shape[:2]
            if r0 < 0 or c0 < 0 or r0 + h > H or c0 + w > W:
                continue
            region = frame[r0 : r0 + h, c0 : c0 + w]
            region[...] = (region * (1.0 - mask)).astype(np.uint8)  # black text


def _sticky_limits(cur: tuple[float, float] | None, values: np.ndarray, headroom: float = 0.35) -> tuple[float, float]:
    """Keep ``cur`` while the data fit in it and fill at least a quarter of it, else new padded limits.

    ``headroom`` (fraction of the data span) is left free at the top for the legend.
    """
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return cur if cur is not None else (-1.0, 1.0)
    lo, hi = float(finite.min()), float(finite.max())
    if cur is not None:
        c0, c1 = cur
        if c0 <= lo and hi <= c1 and (hi - lo) >= 0.25 * (c1 - c0):
            return cur
    span = hi - lo
    if span <= 1e-12 * max(1.0, abs(lo), abs(hi)):
        span = max(abs(hi) * 0.2, 1e-9)
        lo, hi = lo - 0.5 * span, hi + 0.5 * span
    return lo - 0.2 * span, hi + (0.1 + headroom) * span


def _sticky_decades(cur: tuple[int, int] | None, values: np.ndarray) -> tuple[int, int]:
    """Log-axis limits in whole decades (exponents), changed only when the data leave them or
    use much less than them; one decade of headroom on top for the legend."""
    pos = values[np.isfinite(values) & (values > 0)]
    if pos.size == 0:
        return cur if cur is not None else (-8, 0)
    lo = math.floor(math.log10(float(pos.min())))
    hi = math.ceil(math.log10(float(pos.max())) + 1e-9) + 1
    if cur is not None and cur[0] <= lo and hi <= cur[1] and (cur[1] - cur[0]) <= (hi - lo) + 2:
        return cur
    return lo, max(hi, lo + 2)


_NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}


def _display_problem() -> str | None:
    """Why no interactive window can be opened here, or None if one probably can."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    import matplotlib.pyplot as plt  # noqa: PLC0415 - only for human rendering

    backend = str(plt.get_backend()).lower()
    if backend in _NON_INTERACTIVE or "inline" in backend:
        return f"matplotlib's backend {backend!r} is not interactive"
    return None


class Renderer:
    """Draws :class:`EpisodeHistory` frames of one plant into a reused matplotlib figure.

    :param state_labels: one label per state (``plant.state_labels``).
    :param dt: check period in seconds (only for the inter-event statistics).
    :param plant_kind: ``"generic"`` (states + error panels) or ``"mip"`` (adds the robot drawing).
    :param width, height: frame size in pixels (rounded up to even numbers for video codecs);
        default 800 x 500 (generic) and 1000 x 620 (mip).
    :param title: text at the top left (e.g. the env id).
    :param human_fallback: on a machine without a display, ``render_human`` warns once and returns
        (``"warn"``, the default, so ``check_env`` and headless CI pass) or raises
        :class:`NoDisplayError` (``"raise"``).
    :param fps: frame rate of the human window (pause between frames).
    """

    def __init__(
        self,
        state_labels: Sequence[str],
        dt: float,
        plant_kind: str = "generic",
        width: int | None = None,
        height: int | None = None,
        title: str | None = None,
        dpi: int = 100,
        human_fallback: str = "warn",
        fps: float = 30.0,
    ) -> None:
        if plant_kind not in PLANT_KINDS:
            raise ValueError(f"plant_kind must be one of {PLANT_KINDS}, got {plant_kind!r}")
        if human_fallback not in ("warn", "raise"):
            raise ValueError(f"human_fallback must be 'warn' or 'raise', got {human_fallback!r}")
        self.state_labels = tuple(str(s) for s in state_labels)
        self.n = len(self.state_labels)
        if plant_kind == "mip" and self.n != 6:
            raise ValueError(f"plant_kind 'mip' needs the 6 MIP states, got {self.n} labels")
        self.dt = float(dt)
        self.plant_kind = plant_kind
        default = (800, 500) if plant_kind == "generic" else (1000, 620)
        self.width = _even(width or default[0])
        self.height = _even(height or default[1])
        self.dpi = dpi
        self.title = title or ""
        self.human_fallback = human_fallback
        self.fps = float(fps)
        self._human_fig: Any = None
        self._human_img: Any = None
        self._warned = False

        fig = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi, facecolor="white")
        self.fig = fig
        self.canvas = FigureCanvasAgg(fig)
        self._colors = [f"C{i}" for i in range(10)]
        if plant_kind == "generic":
            self._build_generic()
        else:
            self._build_mip()
        self._header = fig.text(0.01, 0.985, self.title, ha="left", va="top", fontsize=10, fontweight="bold")
        self._font9 = _GlyphFont(9, dpi)
        self._status_static = fig.text(
            0.01, 0.94 - 11.0 / self.height, "", ha="left", va="baseline", fontproperties=self._font9.prop
        )
        self._readouts: list[tuple[object, _GlyphFont, list[tuple[int, str]]]] = []  # (static text, font, values)
        self._boxes: dict = {}
        self._tight: dict = {}
        self._dynamic = self._dynamic_artists()
        for art in self._dynamic:
            art.set_animated(True)
        self._lim: dict = {}
        self._bg: Any = None
        self._bg_window: float | None = None
        self.full_draws = 0  #: how often the whole static background was redrawn (diagnostics)
        self.partial_draws = 0  #: how often only the axes whose limits changed were redrawn

    @classmethod
    def for_plant(cls, plant: Plant, dt: float, env_id: str | None = None, fps: float = 30.0) -> Renderer:
        """The renderer of an env of ``plant``: the robot drawing for the MIP, the generic layout otherwise."""
        return cls(
            plant.state_labels,
            dt,
            plant_kind="mip" if plant.name == "mip" and plant.n == 6 else "generic",
            title=env_id or f"etc-gym {plant.name}",
            fps=fps,
        )

    # -- figure construction -------------------------------------------------------------------
    def _time_axis(self, ax, tick_height: float = 0.07) -> Line2D:
        ax.grid(True, alpha=0.3, lw=0.6)
        ax.tick_params(labelsize=8)
        ax.yaxis.set_major_locator(MaxNLocator(5))
        (ticks,) = ax.plot([], [], color="crimson", lw=1.0, transform=ax.get_xaxis_transform(), zorder=3)
        self._tick_lines.append((ticks, tick_height))
        return ticks

    def _state_lines(self, ax, indices: Sequence[int], labels: Sequence[str]) -> None:
        for i, lab in zip(indices, labels):
            (line,) = ax.plot([], [], color=self._colors[i % 10], lw=1.3, label=lab)
            self._state_line.append((ax, i, line))

    def _error_axis(self, ax) -> None:
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(base=10.0, numticks=6))
        ax.yaxis.set_minor_locator(NullLocator())
        ax.yaxis.set_minor_formatter(NullFormatter())
        (self._ev_line,) = ax.plot([], [], color="C0", lw=1.3, label=r"$|e_v|$")
        (self._thr_line,) = ax.plot([], [], color="k", lw=1.2, ls="--", label=r"$\sigma(|w|+|y|^{p+1})$")
        (self._tick_legend,) = ax.plot([], [], color="crimson", lw=1.0, label="update")
        ax.legend(loc="upper left", fontsize=8, ncol=3, framealpha=0.85, handlelength=1.8)
        ax.set_ylabel("error vs threshold", fontsize=9)
        ax.set_xlabel("time relative to now [s]  (now = t above)", fontsize=9)

    def _build_generic(self) -> None:
        fig = self.fig
        self._tick_lines: list[tuple[Line2D, float]] = []
        self._state_line: list[tuple[object, int, Line2D]] = []
        gs = fig.add_gridspec(2, 1, left=0.1, right=0.975, top=0.875, bottom=0.1, hspace=0.12, height_ratios=[1, 1])
        self.ax_x = fig.add_subplot(gs[0])
        self.ax_e = fig.add_subplot(gs[1], sharex=self.ax_x)
        self._time_axes = [self.ax_x, self.ax_e]
        self._state_axes = [(self.ax_x, list(range(self.n)))]
        self._state_lines(self.ax_x, range(self.n), self.state_labels)
        self._time_axis(self.ax_x)
        self.ax_x.set_ylabel("state x", fontsize=9)
        self.ax_x.legend(loc="upper left", fontsize=8, ncol=min(self.n, 6), framealpha=0.85)
        self.ax_x.tick_params(labelbottom=False)
        self._time_axis(self.ax_e, 0.08)
        self._error_axis(self.ax_e)

    def _build_mip(self) -> None:
        fig = self.fig
        self._tick_lines = []
        self._state_line = []
        outer = fig.add_gridspec(
            1, 2, left=0.055, right=0.98, top=0.85, bottom=0.085, wspace=0.2, width_ratios=[1.0, 1.45]
        )
        left = outer[0].subgridspec(2, 1, height_ratios=[1.0, 1.0], hspace=0.4)
        right = outer[1].subgridspec(3, 1, hspace=0.14)
        # side view
        ax_s = fig.add_subplot(left[0])
        self.ax_side = ax_s
        ax_s.set_title("side view (pitch x3, longitudinal atanh(x2))", fontsize=9)
        ax_s.set_xlabel("longitudinal position [m]", fontsize=8)
        ax_s.tick_params(labelsize=8, left=False, labelleft=False)
        ax_s.grid(True, axis="x", alpha=0.3, lw=0.6)
        ax_s.axhline(0.0, color="0.3", lw=1.5)
        ax_s.axvline(0.0, color="green", lw=1.0, ls=":")
        ax_s.text(
            0.0,
            0.015,
            " x2 = 0",
            color="green",
            fontsize=8,
            ha="left",
            va="bottom",
            transform=ax_s.get_xaxis_transform(),
            clip_on=True,
        )
        r = _MIP_WHEEL_RADIUS
        self._wheel = Circle((0.0, r), r, facecolor="0.85", edgecolor="0.15", lw=1.5, zorder=3)
        ax_s.add_patch(self._wheel)
        (self._spoke,) = ax_s.plot([], [], color="0.15", lw=1.2, zorder=4)
        (self._body,) = ax_s.plot([], [], color="C3", lw=5, solid_capstyle="round", zorder=5)
        self._head = Circle((0.0, r + _MIP_BODY_LENGTH), 0.09, facecolor="C3", edgecolor="0.15", zorder=6)
        ax_s.add_patch(self._head)
        (self._upright,) = ax_s.plot([], [], color="0.5", lw=0.8, ls="--", zorder=2)
        self._font8 = _GlyphFont(8, self.dpi)
        line_h = 1.3 * 8 * self.dpi / 72.0 / (ax_s.get_position().height * self.height)  # axes fraction
        self._side_static = [
            ax_s.text(
                0.02,
                0.96 - (k + 0.8) * line_h,
                _split(parts)[0],
                transform=ax_s.transAxes,
                va="baseline",
                ha="left",
                fontproperties=self._font8.prop,
                bbox={"facecolor": "white", "alpha": 0.85, "lw": 0, "pad": 1.5},
            )
            for k, parts in enumerate(_side_lines(0.0, 0.0, 0.0, 0.0))
        ]
        # Equal aspect with fixed limits: the y span follows from the axes' pixel box.
        pos = ax_s.get_position()
        self._side_half = 1.3
        w_px, h_px = pos.width * self.width, pos.height * self.height
        y_span = 2 * self._side_half * h_px / w_px
        self._side_ylim = (-0.12 * y_span, 0.88 * y_span)
        ax_s.set_ylim(*self._side_ylim)
        # top view
        ax_t = fig.add_subplot(left[1])
        self.ax_top = ax_t
        ax_t.set_title("top view: robot-frame position, last %.1f s" % 0.0, fontsize=9)
        self._top_title = ax_t.title
        ax_t.set_xlabel("lateral atanh(x1) [m]", fontsize=8)
        ax_t.set_ylabel("longitudinal atanh(x2) [m]", fontsize=8)
        ax_t.tick_params(labelsize=8)
        ax_t.grid(True, alpha=0.3, lw=0.6)
        ax_t.set_aspect("equal", adjustable="box")
        ax_t.plot([0.0], [0.0], marker="*", color="green", ms=10, ls="none", label="origin")
        (self._trail,) = ax_t.plot([], [], color="C1", lw=1.2, label="trail")
        (self._trail_upd,) = ax_t.plot([], [], color="crimson", marker=".", ms=3, ls="none", label="at update")
        (self._robot_dot,) = ax_t.plot([], [], marker="o", color="C0", ms=6, ls="none", label="robot")
        ax_t.legend(
            loc="upper left",
            bbox_to_anchor=(1.03, 1.0),
            fontsize=7,
            framealpha=0.85,
            handlelength=1.0,
            borderpad=0.3,
            borderaxespad=0.0,
        )
        ax_t.xaxis.set_major_locator(MaxNLocator(4))
        ax_t.yaxis.set_major_locator(MaxNLocator(4))
        # time panels
        a1 = fig.add_subplot(right[0])
        a2 = fig.add_subplot(right[1], sharex=a1)
        a3 = fig.add_subplot(right[2], sharex=a1)
        self.ax_x, self.ax_rates, self.ax_e = a1, a2, a3
        self._time_axes = [a1, a2, a3]
        self._state_axes = [(a1, [0, 1, 2]), (a2, [3, 4, 5])]
        short = ["x1 tanh(lat)", "x2 tanh(long)", "x3 pitch [rad]", "x4 pitch rate", "x5 velocity", "x6 yaw rate"]
        self._state_lines(a1, [0, 1, 2], short[:3])
        self._state_lines(a2, [3, 4, 5], short[3:])
        for ax, ylabel in ((a1, "position, pitch"), (a2, "rates")):
            self._time_axis(ax)
            ax.set_ylabel(ylabel, fontsize=9)
            ax.legend(loc="upper left", fontsize=8, ncol=3, framealpha=0.85)
            ax.tick_params(labelbottom=False)
        self._time_axis(a3, 0.08)
        self._error_axis(a3)

    # -- drawing --------------------------------------------------------------------------------
    def _dynamic_artists(self) -> list[Any]:
        arts: list[Any] = [line for _, _, line in self._state_line]
        arts += [self._ev_line, self._thr_line] + [line for line, _ in self._tick_lines]
        if self.plant_kind == "mip":
            arts += [
                self._upright,
                self._wheel,
                self._spoke,
                self._body,
                self._head,
                self._trail,
                self._trail_upd,
                self._robot_dot,
            ]
        return arts

    def _limits(self, t: np.ndarray, x: np.ndarray, ev: np.ndarray, thr: np.ndarray, window: float):
        """Axis limits for this frame; they change in jumps so most frames reuse the background."""
        lim = self._lim
        xlim = (-window, 0.0)  # time relative to now: fixed, so the background is reused
        new: dict[str, Any] = {"t": xlim}
        for j, (_, idx) in enumerate(self._state_axes):
            new[f"x{j}"] = _sticky_limits(lim.get(f"x{j}"), x[:, idx]) if t.size else lim.get(f"x{j}", (-1.0, 1.0))
        new["e"] = _sticky_decades(lim.get("e"), np.concatenate((ev, thr)))
        if self.plant_kind == "mip" and t.size:
            s = float(np.arctanh(np.clip(x[-1, 1], -_ATANH_CLIP, _ATANH_CLIP)))
            c = lim.get("side")
            if c is None or abs(s - c) > 0.6 * self._side_half:
                c = round(s / 0.25) * 0.25
            new["side"] = c
            lat = np.arctanh(np.clip(x[:, 0], -_ATANH_CLIP, _ATANH_CLIP))
            lon = np.arctanh(np.clip(x[:, 1], -_ATANH_CLIP, _ATANH_CLIP))
            new["top"] = self._top_limits(lim.get("top"), lat, lon)
        return new

    @staticmethod
    def _top_limits(cur, lat: np.ndarray, lon: np.ndarray):
        """Square view containing the trail and the origin; kept while everything fits and fills it."""
        px0, px1 = min(float(lat.min()), 0.0), max(float(lat.max()), 0.0)
        py0, py1 = min(float(lon.min()), 0.0), max(float(lon.max()), 0.0)
        size = max(px1 - px0, py1 - py0, 0.2)
        if cur is not None:
            (a0, a1), (b0, b1) = cur
            if a0 <= px0 and px1 <= a1 and b0 <= py0 and py1 <= b1 and size >= 0.4 * (a1 - a0):
                return cur
        half = 0.6 * size
        cx, cy = 0.5 * (px0 + px1), 0.5 * (py0 + py1)
        return (cx - half, cx + half), (cy - half, cy + half)

    def _axes_of(self, key: str) -> list[Any]:
        if key.startswith("x"):
            return [self._state_axes[int(key[1:])][0]]
        by_key: dict[str, list[Any]] = {
            "e": [self.ax_e],
            "side": [getattr(self, "ax_side", None)],
            "top": [getattr(self, "ax_top", None)],
        }
        return by_key.get(key, [])

    def _apply_limits(self, lim: dict, window: float) -> None:
        self._status_static.set_text(_split(_status_parts(0.0, 0, window, None, None))[0])
        for ax in self._time_axes:
            ax.set_xlim(*lim["t"])
        for j, (ax, _) in enumerate(self._state_axes):
            if f"x{j}" in lim:
                ax.set_ylim(*lim[f"x{j}"])
        lo, hi = lim["e"]
        self.ax_e.set_ylim(10.0**lo, 10.0**hi)
        if self.plant_kind == "mip":
            c = lim.get("side", 0.0)
            self.ax_side.set_xlim(c - self._side_half, c + self._side_half)
            if "top" in lim:
                self.ax_top.set_xlim(*lim["top"][0])
                self.ax_top.set_ylim(*lim["top"][1])
            self._top_title.set_text(f"top view: robot-frame position, last {window:.2g} s")

    def _update_data(self, t, x, ev, thr, upd, window: float) -> None:
        t_end = float(t[-1]) if t.size else 0.0
        t = t - t_end
        for _, i, line in self._state_line:
            line.set_data(t, x[:, i])
        self._ev_line.set_data(t, np.where(ev > 0, ev, np.nan))  # log scale: zeros are gaps
        self._thr_line.set_data(t, np.where(thr > 0, thr, np.nan))
        t_upd = t[upd]
        for line, h in self._tick_lines:
            line.set_data(*_ticks_xy(t_upd, h))
        n_upd = int(t_upd.size)
        iet = 1e3 * float(np.mean(np.diff(t_upd))) if n_upd >= 2 else None
        since = abs(1e3 * float(t_upd[-1])) if n_upd else None
        self._readouts = [
            (self._status_static, self._font9, _split(_status_parts(t_end, n_upd, window, iet, since))[1])
        ]
        if self.plant_kind == "mip":
            self._update_mip(t, x, upd)

    def _update_mip(self, t: np.ndarray, x: np.ndarray, upd: np.ndarray) -> None:
        if t.size == 0:
            xs = np.zeros(6)
            lat = lon = np.zeros(0)
        else:
            xs = x[-1]
            lat = np.arctanh(np.clip(x[:, 0], -_ATANH_CLIP, _ATANH_CLIP))
            lon = np.arctanh(np.clip(x[:, 1], -_ATANH_CLIP, _ATANH_CLIP))
        s = float(lon[-1]) if lon.size else 0.0
        lateral = float(lat[-1]) if lat.size else 0.0
        alpha = float(xs[2])
        r, length = _MIP_WHEEL_RADIUS, _MIP_BODY_LENGTH
        self._wheel.center = (s, r)
        phi = -s / r  # rolling without slip
        c, d = r * math.cos(phi), r * math.sin(phi)
        self._spoke.set_data([s - c, s + c], [r - d, r + d])
        tip = (s + length * math.sin(alpha), r + length * math.cos(alpha))
        self._body.set_data([s, tip[0]], [r, tip[1]])
        self._head.center = tip
        self._upright.set_data([s, s], [r, r + 1.15 * length])
        for text, parts in zip(self._side_static, _side_lines(math.degrees(alpha), s, lateral, float(xs[4]))):
            self._readouts.append((text, self._font8, _split(parts)[1]))
        self._trail.set_data(lat, lon)
        self._trail_upd.set_data(lat[upd], lon[upd])
        self._robot_dot.set_data([lateral], [s])

    def _full_redraw(self, lim: dict, window: float) -> None:
        canvas = self.canvas
        self._lim = lim
        self._bg_window = window
        self._apply_limits(lim, window)
        canvas.draw()  # animated artists are skipped
        self._bg = canvas.copy_from_bbox(self.fig.bbox)
        rend = canvas.get_renderer()
        texts = [self._status_static] + (self._side_static if self.plant_kind == "mip" else [])
        for text in texts:  # anchor pixel of each template: x from the left, baseline row from the top
            ax, ay = text.get_transform().transform(text.get_unitless_position())
            self._boxes[id(text)] = (float(ax), self.height - float(ay))
        self._tight = {id(a): a.get_tightbbox(rend) for a in self.fig.axes}
        self.full_draws += 1

    def _partial_redraw(self, changed: set, lim: dict, window: float) -> bool:
        """Redraw only the axes whose limits changed onto the cached background.

        Falls back to a full redraw (and returns False) when a cleared box would touch another
        axes, so the result is always the same picture as a full redraw."""
        canvas = self.canvas
        rend = canvas.get_renderer()
        axes = [a for a in {id(a): a for k in changed for a in self._axes_of(k)}.values() if a is not None]
        old = {id(a): self._tight.get(id(a)) or a.get_tightbbox(rend) for a in axes}
        self._lim = lim
        self._apply_limits(lim, window)
        boxes = []
        for a in axes:
            new_bb = a.get_tightbbox(rend)
            bb = Bbox.union([old[id(a)], new_bb])
            x0, x1 = max(0, int(math.floor(bb.x0)) - 3), min(self.width, int(math.ceil(bb.x1)) + 3)
            r0 = max(0, self.height - int(math.ceil(bb.y1)) - 3)
            r1 = min(self.height, self.height - int(math.floor(bb.y0)) + 3)
            clip = Bbox.from_extents(x0, self.height - r1, x1, self.height - r0)
            others = [b for k, b in self._tight.items() if k not in {id(c) for c in axes}]
            if any(clip.overlaps(b) for b in others):
                self._full_redraw(lim, window)
                return False
            boxes.append((a, new_bb, clip, (r0, r1, x0, x1)))
        canvas.restore_region(self._bg)
        buf = np.asarray(canvas.buffer_rgba())
        for a, new_bb, clip, (r0, r1, x0, x1) in boxes:
            buf[r0:r1, x0:x1] = 255  # figure facecolor (white)
            a.draw(rend)
            for text in self.fig.texts:  # header / status template reaching into the cleared box
                if text.get_window_extent(rend).overlaps(clip):
                    text.set_clip_box(clip)
                    text.draw(rend)
                    text.set_clip_box(None)
            self._tight[id(a)] = new_bb
        self._bg = canvas.copy_from_bbox(self.fig.bbox)
        return True

    def render_rgb(self, history: EpisodeHistory) -> np.ndarray:
        """The frame for ``history`` as a new ``(height, width, 3)`` uint8 array.

        The static part (axes, ticks, labels, legends) is cached: time is plotted relative to now
        on a fixed axis and the y limits are sticky, so most frames restore the background and
        draw only the data artists; when limits do change only the affected axes are redrawn.
        """
        t, x, ev, thr, upd = history.arrays()
        window = history.window
        lim = self._limits(t, x, ev, thr, window)
        canvas = self.canvas
        changed = {k for k in lim if lim[k] != self._lim.get(k)} | {k for k in self._lim if k not in lim}
        if self._bg is None or window != self._bg_window or "t" in changed:
            self._full_redraw(lim, window)
        elif changed and self.plant_kind == "mip":
            # The MIP layout's partial redraws differed from a full redraw by a few pixels in
            # randomized checks (issue 13), so its rare limit changes redraw everything.
            self._full_redraw(lim, window)
        elif changed:
            if self._partial_redraw(changed, lim, window):
                self.partial_draws += 1
        else:
            canvas.restore_region(self._bg)
        self._update_data(t, x, ev, thr, upd, window)
        renderer = canvas.get_renderer()
        for art in self._dynamic:
            art.draw(renderer)
        frame = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
        for text, font, values in self._readouts:
            x0, top = self._boxes[id(text)]
            for col, value in values:
                font.stamp(frame, x0, top, col, value)
        return frame

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, 3)

    def render_human(self, history: EpisodeHistory) -> None:
        """Show the frame in a matplotlib window (created on the first call).

        Without a display this warns once and returns (``human_fallback="warn"``) or raises
        :class:`NoDisplayError` (``"raise"``).
        """
        if self._human_fig is None:
            problem = _display_problem()
            if problem is not None:
                msg = (
                    f"render_mode='human' cannot open a window: {problem}. "
                    "Use render_mode='rgb_array' (e.g. with gymnasium.wrappers.RecordVideo), "
                    "or set DISPLAY / an interactive matplotlib backend (MPLBACKEND=TkAgg or QtAgg)."
                )
                if self.human_fallback == "raise":
                    raise NoDisplayError(msg)
                if not self._warned:
                    warnings.warn(msg + " Frames are not shown.", RuntimeWarning, stacklevel=2)
                    self._warned = True
                return
        frame = self.render_rgb(history)
        import matplotlib.pyplot as plt  # noqa: PLC0415

        if self._human_fig is None or not plt.fignum_exists(self._human_fig.number):
            plt.ion()
            fig = plt.figure(figsize=(self.width / self.dpi, self.height / self.dpi), dpi=self.dpi)
            ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
            ax.set_axis_off()
            self._human_img = ax.imshow(frame, interpolation="nearest")
            self._human_fig = fig
            plt.show(block=False)
        else:
            self._human_img.set_data(frame)
        self._human_fig.canvas.draw_idle()
        self._human_fig.canvas.flush_events()
        plt.pause(max(1e-3, 1.0 / self.fps))

    def close(self) -> None:
        """Close the human window, if any (the Agg figure is released with the renderer)."""
        if self._human_fig is not None:
            import matplotlib.pyplot as plt  # noqa: PLC0415

            plt.close(self._human_fig)
            self._human_fig = None
            self._human_img = None
