"""Plots: the labels of a log axis never overlap (the Pareto plots' updates axis spans one to three
decades, where every minor tick would get a label)."""

from __future__ import annotations

import itertools

import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from etc_gym.experiments.plots import log_ticks


def _labels(fig, axis):
    renderer = fig.canvas.get_renderer()
    low, high = sorted(axis.get_view_interval())
    shown = []
    for tick in [*axis.get_major_ticks(), *axis.get_minor_ticks()]:
        label = tick.label1
        if label.get_visible() and label.get_text() and low <= tick.get_loc() <= high:
            shown.append((label.get_text(), label.get_window_extent(renderer)))
    return shown


@pytest.mark.parametrize(("low", "high"), [(28.0, 900.0), (6.0, 900.0), (7.0, 25.0), (1e-4, 0.3), (5.0, 5e6)])
def test_log_axis_labels_do_not_overlap_and_name_plain_numbers(low, high):
    fig = Figure(figsize=(8, 5.2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot([low, high], [low, high], "o")
    ax.set(xscale="log", yscale="log")
    log_ticks(ax.xaxis, ax.yaxis)
    fig.tight_layout()
    fig.canvas.draw()
    for axis in (ax.xaxis, ax.yaxis):
        shown = _labels(fig, axis)
        assert len(shown) >= 2, [text for text, _ in shown]  # enough labels to read the scale
        assert all("times" not in text and "^" not in text for text, _ in shown)
        for (a, box_a), (b, box_b) in itertools.combinations(shown, 2):
            assert not box_a.overlaps(box_b), f"{a!r} and {b!r} overlap on [{low}, {high}]"
