"""The Mobile Inverted Pendulum's drawing: the robot's side and top views beside the time panels.

The MIP's plant module declares this renderer (``renderer=`` of its
:class:`~etc_gym.plants.builtin.BuiltinPlant`); :meth:`etc_gym.envs.rendering.Renderer.for_plant`
and ``Renderer(..., plant_kind="mip")`` use it.  A frame adds to the generic panels a side view of
the robot (wheel at the longitudinal position ``atanh(x2)``, pendulum tilted by the pitch ``x3``)
and a top view of the robot-frame position trail ``(atanh(x1), atanh(x2))``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from matplotlib.patches import Circle
from matplotlib.ticker import MaxNLocator

from etc_gym.envs.glyphs import GlyphFont, split_template
from etc_gym.envs.rendering import Renderer

__all__ = ["MipRenderer"]

# Drawing constants for the MIP side view.  The wheel radius is the model's r (MIP_CONSTANTS);
# the body length is illustrative (the model only fixes Mb*l = b5).
_MIP_WHEEL_RADIUS = 0.25
_MIP_BODY_LENGTH = 0.8
_ATANH_CLIP = 1.0 - 1e-9


def _side_lines(alpha_deg: float, s: float, lateral: float, v: float):
    return [
        [("pitch", False), (f"{alpha_deg:+9.2f}", True), (" deg", False)],
        [("long.", False), (f"{s:+9.3f}", True), (" m", False)],
        [("lat. ", False), (f"{lateral:+9.3f}", True), (" m", False)],
        [("v    ", False), (f"{v:+9.3f}", True), (" m/s", False)],
    ]


class MipRenderer(Renderer):
    """The MIP's frames: the robot's side and top views, then the states (positions and pitch,
    rates) and the error panel (1000 x 620 pixels by default)."""

    kind = "mip"
    n_states = 6
    default_size = (1000, 620)
    # Partial redraws of this layout differed from a full redraw by a few pixels in randomized
    # checks, so its rare limit changes redraw everything.
    partial_redraws = False

    def _build(self) -> None:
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
        self._font8 = GlyphFont(8, self.dpi)
        line_h = 1.3 * 8 * self.dpi / 72.0 / (ax_s.get_position().height * self.height)  # axes fraction
        self._side_static = [
            ax_s.text(
                0.02,
                0.96 - (k + 0.8) * line_h,
                split_template(parts)[0],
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

    def _drawing_artists(self) -> list[Any]:
        return [
            self._upright,
            self._wheel,
            self._spoke,
            self._body,
            self._head,
            self._trail,
            self._trail_upd,
            self._robot_dot,
        ]

    def _drawing_texts(self) -> list[Any]:
        return list(self._side_static)

    def _drawing_axes(self) -> dict[str, list[Any]]:
        return {"side": [self.ax_side], "top": [self.ax_top]}

    def _drawing_limits(self, lim: dict, new: dict, t: np.ndarray, x: np.ndarray) -> None:
        if t.size:
            s = float(np.arctanh(np.clip(x[-1, 1], -_ATANH_CLIP, _ATANH_CLIP)))
            c = lim.get("side")
            if c is None or abs(s - c) > 0.6 * self._side_half:
                c = round(s / 0.25) * 0.25
            new["side"] = c
            lat = np.arctanh(np.clip(x[:, 0], -_ATANH_CLIP, _ATANH_CLIP))
            lon = np.arctanh(np.clip(x[:, 1], -_ATANH_CLIP, _ATANH_CLIP))
            new["top"] = self._top_limits(lim.get("top"), lat, lon)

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

    def _apply_drawing_limits(self, lim: dict, window: float) -> None:
        c = lim.get("side", 0.0)
        self.ax_side.set_xlim(c - self._side_half, c + self._side_half)
        if "top" in lim:
            self.ax_top.set_xlim(*lim["top"][0])
            self.ax_top.set_ylim(*lim["top"][1])
        self._top_title.set_text(f"top view: robot-frame position, last {window:.2g} s")

    def _update_drawing(self, t: np.ndarray, x: np.ndarray, upd: np.ndarray) -> None:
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
            self._readouts.append((text, self._font8, split_template(parts)[1]))
        self._trail.set_data(lat, lon)
        self._trail_upd.set_data(lat[upd], lon[upd])
        self._robot_dot.set_data([lateral], [s])
