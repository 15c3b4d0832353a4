"""Rendering of the event-triggered environments: a cheap episode history and a frame renderer.

:class:`~etc_gym.envs.etc_env.EventTriggeredEnv` and
:class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv` import this module only when a render
mode is set, so unrendered environments never load matplotlib.  Numpy and matplotlib only.  ``rgb_array`` frames come from a private Agg canvas
(no pyplot, so the global matplotlib backend is never touched); ``human`` shows those frames in a
pyplot window and is only imported when asked for.

    history = EpisodeHistory(n_states=plant.n, dt=env.dt, window=2.0)   # in the env's __init__
    history.append(t, x, error_v_norm, threshold, updated)              # in reset/step, if render_mode
    renderer = Renderer.for_plant(plant, env.dt, env_id)                 # lazily, on the first render()
    frame = renderer.render_rgb(history)                                 # (H, W, 3) uint8, fixed shape
    renderer.render_human(history); renderer.close()

A frame shows the state trajectories over the last ``window`` seconds, ``|e_v|`` against the
paper's threshold ``sigma (|w| + |y|^(p+1))`` on a log scale, the update instants as ticks along
the bottom of every time axis and whatever drawing the plant declares: a built-in plant's module
names a :class:`Renderer` subclass (``renderer=`` of its
:class:`~etc_gym.plants.builtin.BuiltinPlant`), which adds its own axes through the hooks
``_build``, ``_drawing_artists``, ``_drawing_limits``, ``_apply_drawing_limits``,
``_update_drawing``, ``_drawing_texts`` and ``_drawing_axes`` (the Mobile Inverted Pendulum's:
:mod:`etc_gym.envs.rendering_mip`).
"""

from __future__ import annotations

import importlib
import math
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import LogLocator, MaxNLocator, NullFormatter, NullLocator
from matplotlib.transforms import Bbox

from etc_gym.envs.display import ALL_RENDER_MODES, NON_INTERACTIVE_BACKENDS, display_problem
from etc_gym.envs.glyphs import GlyphFont, split_template, status_parts
from etc_gym.envs.history import EpisodeHistory
from etc_gym.errors import EtcGymError, InvalidInputError, InvalidTypeError

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant

__all__ = [
    "Renderer",
    "NoDisplayError",
    "plant_kinds",
    "RENDER_MODES",
    "check_render_mode",
    "warn_no_render_mode",
]

RENDER_MODES = ALL_RENDER_MODES
"""The render modes every etc-gym environment accepts (those it declares: :func:`etc_gym.envs.display.declared_render_modes`)."""


def plant_kinds() -> tuple[str, ...]:
    """The values of ``Renderer(..., plant_kind=...)``: ``"generic"`` and every built-in plant
    that declares a drawing of its own (``"mip"``)."""
    from etc_gym.plants.builtin import builtin_plants

    return ("generic", *(name for name, plant in builtin_plants().items() if plant.renderer))


def renderer_class(plant_kind: str) -> type[Renderer]:
    """The :class:`Renderer` (sub)class of ``plant_kind`` (:func:`plant_kinds`).

    :raises ValueError: an unknown kind.
    """
    if plant_kind == "generic":
        return Renderer
    from etc_gym.plants.builtin import builtin_plants

    plant = builtin_plants().get(plant_kind)
    if plant is None or plant.renderer is None:
        raise InvalidInputError(f"plant_kind must be one of {plant_kinds()}, got {plant_kind!r}")
    module, _, name = plant.renderer.partition(":")
    cls = getattr(importlib.import_module(module), name)
    if not (isinstance(cls, type) and issubclass(cls, Renderer)):
        raise InvalidTypeError(f"{plant.renderer} (the renderer of plant {plant_kind!r}) is not a Renderer subclass")
    return cls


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


def _display_problem() -> str | None:
    """Why no interactive window can be opened here, or None if one probably can (the
    environment variables, :func:`etc_gym.envs.display.display_problem`, then pyplot's backend)."""
    problem = display_problem()
    if problem is not None:
        return problem
    import matplotlib.pyplot as plt  # noqa: PLC0415 - only for human rendering

    backend = str(plt.get_backend()).lower()
    if backend in NON_INTERACTIVE_BACKENDS or "inline" in backend:
        return f"matplotlib's backend {backend!r} is not interactive"
    return None


class Renderer:
    """Draws :class:`EpisodeHistory` frames of one plant into a reused matplotlib figure.

    :param state_labels: one label per state (``plant.state_labels``).
    :param dt: check period in seconds (only for the inter-event statistics).
    :param plant_kind: ``"generic"`` (states + error panels) or a plant with a drawing of its own
        (:func:`plant_kinds`: ``Renderer(..., plant_kind="mip")`` makes the MIP's renderer);
        None: this class's own.
    :param width, height: frame size in pixels (rounded up to even numbers for video codecs);
        default :attr:`default_size` (800 x 500; the MIP's 1000 x 620).
    :param title: text at the top left (e.g. the env id).
    :param human_fallback: on a machine without a display, ``render_human`` warns once and returns
        (``"warn"``, the default, so ``check_env`` and headless CI pass) or raises
        :class:`NoDisplayError` (``"raise"``).
    :param fps: frame rate of the human window (pause between frames).
    """

    kind = "generic"
    """The plant kind this class draws."""
    n_states: int | None = None
    """The number of states the drawing needs (None: any)."""
    default_size = (800, 500)
    """Frame size in pixels when none is given."""
    partial_redraws = True
    """Whether a change of axis limits redraws only the axes concerned (False: the whole figure)."""

    def __new__(cls, state_labels: Sequence[str], dt: float, plant_kind: str | None = None, *args: Any, **kwargs: Any):
        if cls is Renderer and plant_kind not in (None, "generic"):
            cls = renderer_class(plant_kind)
        return super().__new__(cls)

    def __init__(
        self,
        state_labels: Sequence[str],
        dt: float,
        plant_kind: str | None = None,
        width: int | None = None,
        height: int | None = None,
        title: str | None = None,
        dpi: int = 100,
        human_fallback: str = "warn",
        fps: float = 30.0,
    ) -> None:
        plant_kind = self.kind if plant_kind is None else plant_kind
        if plant_kind != self.kind:
            raise InvalidInputError(
                f"plant_kind must be one of {plant_kinds()}, got {plant_kind!r} for {type(self).__name__}"
            )
        if human_fallback not in ("warn", "raise"):
            raise InvalidInputError(f"human_fallback must be 'warn' or 'raise', got {human_fallback!r}")
        self.state_labels = tuple(str(s) for s in state_labels)
        self.n = len(self.state_labels)
        if self.n_states is not None and self.n != self.n_states:
            raise InvalidInputError(
                f"plant_kind {plant_kind!r} needs the {self.n_states} {plant_kind.upper()} states, got {self.n} labels"
            )
        self.dt = float(dt)
        self.plant_kind = plant_kind
        default = self.default_size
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
        self._build()
        self._header = fig.text(0.01, 0.985, self.title, ha="left", va="top", fontsize=10, fontweight="bold")
        self._font9 = GlyphFont(9, dpi)
        self._status_static = fig.text(
            0.01, 0.94 - 11.0 / self.height, "", ha="left", va="baseline", fontproperties=self._font9.prop
        )
        self._readouts: list[tuple[object, GlyphFont, list[tuple[int, str]]]] = []  # (static text, font, values)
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
        """The renderer of an env of ``plant``: the drawing its module declares for a built-in plant
        (the MIP's robot), the generic layout otherwise."""
        from etc_gym.plants.builtin import builtin_plants
        from etc_gym.plants.registry import REGISTRY

        declared = builtin_plants().get(plant.name) if REGISTRY.is_builtin(plant.name) else None
        kind = "generic"
        if declared is not None and declared.renderer is not None:
            needs = renderer_class(plant.name).n_states
            kind = plant.name if needs is None or needs == plant.n else "generic"
        return cls(
            plant.state_labels,
            dt,
            plant_kind=kind,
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

    def _build(self) -> None:
        """Lay out the figure: the states' panel above the error panel (a plant's drawing overrides this)."""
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

    # -- a plant's drawing: hooks (none here) -----------------------------------------------------
    def _drawing_artists(self) -> list[Any]:
        """The drawing's artists redrawn on every frame."""
        return []

    def _drawing_texts(self) -> list[Any]:
        """The drawing's text templates whose values are stamped on every frame."""
        return []

    def _drawing_axes(self) -> dict[str, list[Any]]:
        """The axes of each of the drawing's limit keys."""
        return {}

    def _drawing_limits(self, lim: dict, new: dict, t: np.ndarray, x: np.ndarray) -> None:
        """Add the drawing's limits for this frame to ``new`` (``lim``: the current ones)."""

    def _apply_drawing_limits(self, lim: dict, window: float) -> None:
        """Set the drawing's axes to the limits ``lim``."""

    def _update_drawing(self, t: np.ndarray, x: np.ndarray, upd: np.ndarray) -> None:
        """Move the drawing's artists to the frame's data (times relative to now)."""

    # -- drawing --------------------------------------------------------------------------------
    def _dynamic_artists(self) -> list[Any]:
        arts: list[Any] = [line for _, _, line in self._state_line]
        arts += [self._ev_line, self._thr_line] + [line for line, _ in self._tick_lines]
        return arts + self._drawing_artists()

    def _limits(self, t: np.ndarray, x: np.ndarray, ev: np.ndarray, thr: np.ndarray, window: float):
        """Axis limits for this frame; they change in jumps so most frames reuse the background."""
        lim = self._lim
        xlim = (-window, 0.0)  # time relative to now: fixed, so the background is reused
        new: dict[str, Any] = {"t": xlim}
        for j, (_, idx) in enumerate(self._state_axes):
            new[f"x{j}"] = _sticky_limits(lim.get(f"x{j}"), x[:, idx]) if t.size else lim.get(f"x{j}", (-1.0, 1.0))
        new["e"] = _sticky_decades(lim.get("e"), np.concatenate((ev, thr)))
        self._drawing_limits(lim, new, t, x)
        return new

    def _axes_of(self, key: str) -> list[Any]:
        if key.startswith("x"):
            return [self._state_axes[int(key[1:])][0]]
        by_key: dict[str, list[Any]] = {
            "e": [self.ax_e],
            **self._drawing_axes(),
        }
        return by_key.get(key, [])

    def _apply_limits(self, lim: dict, window: float) -> None:
        self._status_static.set_text(split_template(status_parts(0.0, 0, window, None, None))[0])
        for ax in self._time_axes:
            ax.set_xlim(*lim["t"])
        for j, (ax, _) in enumerate(self._state_axes):
            if f"x{j}" in lim:
                ax.set_ylim(*lim[f"x{j}"])
        lo, hi = lim["e"]
        self.ax_e.set_ylim(10.0**lo, 10.0**hi)
        self._apply_drawing_limits(lim, window)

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
            (self._status_static, self._font9, split_template(status_parts(t_end, n_upd, window, iet, since))[1])
        ]
        self._update_drawing(t, x, upd)

    def _full_redraw(self, lim: dict, window: float) -> None:
        canvas = self.canvas
        self._lim = lim
        self._bg_window = window
        self._apply_limits(lim, window)
        canvas.draw()  # animated artists are skipped
        self._bg = canvas.copy_from_bbox(self.fig.bbox)
        rend = canvas.get_renderer()
        texts = [self._status_static, *self._drawing_texts()]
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
        elif changed and not self.partial_redraws:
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
