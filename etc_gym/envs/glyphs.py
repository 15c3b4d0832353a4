"""Text in the rendered frames: the status line's parts and monospace glyphs stamped with numpy.

The numbers that change every frame are stamped from cached glyph masks into the blank columns
of a static template that matplotlib draws with the background (:class:`GlyphFont`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["GlyphFont", "split_template", "status_parts"]


def split_template(parts: Sequence[tuple[str, bool]]) -> tuple[str, list[tuple[int, str]]]:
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


def status_parts(
    t_end: float, n_upd: int, window: float, iet_ms: float | None, since_ms: float | None
) -> list[tuple[str, bool]]:
    """The status line's parts: ``(text, is_value)``, the values stamped on every frame."""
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


class GlyphFont:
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
