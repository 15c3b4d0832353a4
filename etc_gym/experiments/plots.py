"""Plots of a comparison (matplotlib, Agg backend): Pareto view, trajectories, learning curve.

Every function writes one PNG atomically and returns its path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from etc_gym.atomic import atomic_savefig

__all__ = ["plot_pareto", "plot_trajectories", "plot_learning_curve", "ParetoSeries", "log_ticks"]

ParetoSeries = dict[str, Any]
"""``{"label": str, "updates": [...], "cost_ratio": [...], "params": [...]}``: one line of a Pareto plot."""


def _figure(
    nrows: int = 1, ncols: int = 1, figsize: tuple[float, float] = (6.4, 4.8), **kwargs: Any
) -> tuple[Any, Any]:
    """A figure drawn with the Agg canvas (no pyplot state, no backend switch)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def _tick_text(value: float, _position: Any = None) -> str:
    """A log axis's tick label in plain numbers: 30, 0.002, 1e+04 (``%g``)."""
    return f"{value:g}"


def _minor_tick_text(value: float, _position: Any = None) -> str:
    """A minor tick's label on a log axis: only at 2 and 5 times a power of ten (30 and 40 would
    collide over a narrow range, where matplotlib's default labels every minor tick)."""
    if not (value > 0 and math.isfinite(value)):
        return ""
    mantissa = value / 10.0 ** math.floor(math.log10(value) + 1e-9)
    return _tick_text(value) if round(mantissa, 6) in (2.0, 5.0) else ""


def log_ticks(*axes: Any) -> None:
    """Readable labels on log-scaled matplotlib axes (``ax.xaxis``, ``ax.yaxis``): every power of
    ten and, within a range of a few decades, its 2x and 5x, in plain numbers; no label at the
    other minor ticks.  Call after ``set_xscale("log")`` / ``set_yscale("log")``."""
    from matplotlib.ticker import FuncFormatter, LogLocator

    for axis in axes:
        axis.set_major_formatter(FuncFormatter(_tick_text))
        axis.set_minor_locator(LogLocator(base=10.0, subs=(2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0), numticks=12))
        low, high = sorted(axis.get_view_interval())
        decades = math.log10(high / low) if low > 0 and high > 0 else math.inf
        axis.set_minor_formatter(FuncFormatter(_minor_tick_text if decades <= 3 else lambda *_: ""))


def _save(fig: Any, path: Path | str) -> Path:
    fig.tight_layout()
    return atomic_savefig(fig, path, dpi=120)


def plot_pareto(
    path: Path | str,
    plant: str,
    points: dict[str, tuple[float, float]],
    series: Sequence[ParetoSeries] = (),
    failed: Sequence[str] = (),
) -> Path:
    """Updates per episode (log scale) against the cost ratio ``J / J_always``.

    :param path: PNG file.
    :param plant: plant name (title).
    :param points: trigger name -> ``(updates, cost_ratio)``.
    :param series: lines, e.g. the paper's rule over sigma, PPO over update costs.
    :param failed: names of triggers with failures (drawn as crosses).
    """
    fig, ax = _figure(figsize=(7, 4.8))
    top = 1.3  # J / J_always above this is off the chart (drawn at the edge with its value)
    all_ratios: list[float] = []
    for line in series:
        updates = np.asarray(line["updates"], dtype=float)
        ratio = np.asarray(line["cost_ratio"], dtype=float)
        shown = np.minimum(ratio, top)
        order = np.argsort(updates)
        drawn = ax.plot(updates[order], shown[order], "o-", ms=4, alpha=0.8, label=line["label"])[0]
        bad = np.asarray(line.get("failures", [0] * len(updates))) > 0
        if bad.any():
            ax.scatter(updates[bad], shown[bad], marker="x", s=60, color="red", zorder=6)
        for u, r, shown_r, p in zip(updates, ratio, shown, line.get("params", [])):
            text = str(p) if r <= top else f"{p} (J/J_al={r:.3g})"
            ax.annotate(
                text,
                (u, shown_r),
                fontsize=6,
                alpha=0.8,
                xytext=(2, 2),
                textcoords="offset points",
                color=drawn.get_color(),
            )
        all_ratios += list(ratio)
    for name, (point_updates, point_ratio) in points.items():
        if not (math.isfinite(point_updates) and math.isfinite(point_ratio)) or point_updates <= 0:
            continue
        marker = "x" if name in failed else ("*" if name.startswith("ppo") else "s")
        ax.scatter(
            [point_updates], [min(point_ratio, top)], marker=marker, s=90 if marker == "*" else 40, zorder=5, label=name
        )
        all_ratios.append(point_ratio)
    finite = [r for r in all_ratios if math.isfinite(r)]
    if finite:
        ax.set_ylim(min(min(finite), 0.95) - 0.02, min(max(max(finite), 1.12), top) + 0.02)
    ax.set_xscale("log")
    log_ticks(ax.xaxis)
    ax.axhline(1.1, color="grey", ls=":", lw=1, label="J = 1.1 J_always")
    ax.set_xlabel("updates per episode (log)")
    ax.set_ylabel("J / J_always")
    ax.set_title(f"{plant}: updates against cost (held-out initial states; red x: failures)")
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def plot_trajectories(
    path: Path | str, plant: Any, results: dict[str, Any], names: Sequence[str], episode: int = 0
) -> Path:
    """States and inter-event times of one episode under each named trigger (side by side).

    :param path: PNG file.
    :param plant: the numeric plant (state labels).
    :param results: trigger name -> ``EvaluationResult`` with trajectories recorded.
    :param names: which triggers to draw.
    :param episode: which episode.
    """
    names = [n for n in names if n in results]
    fig, axes = _figure(2, len(names), figsize=(5.5 * len(names), 6), squeeze=False)
    for col, name in enumerate(names):
        record = results[name].records[episode]
        top, bottom = axes[0, col], axes[1, col]
        if record.trajectory is not None:
            time = record.trajectory["time"]
            for i, label in enumerate(plant.state_labels):
                top.plot(time, record.trajectory["state"][:, i], lw=1, label=label)
        top.set_title(f"{name}: {len(record.event_times)} updates")
        top.set_xlabel("t [s]")
        top.legend(fontsize=7)
        times = np.asarray(record.event_times)
        if times.size > 1:
            bottom.plot(times[1:], np.diff(times) * 1e3, ".", ms=3)
            bottom.set_yscale("log")
        bottom.set_xlabel("t [s]")
        bottom.set_ylabel("inter-event time [ms]")
    fig.suptitle(
        f"{plant.name}: initial state {np.round(results[names[0]].records[episode].initial_state, 4).tolist()}"
    )
    return _save(fig, path)


def plot_learning_curve(path: Path | str, curve: Sequence[dict[str, Any]], plant: str) -> Path:
    """Updates per validation episode and failures against training steps."""
    fig, ax = _figure(figsize=(6.5, 4))
    steps = [p["timesteps"] for p in curve]
    ax.plot(steps, [p["updates_mean"] for p in curve], "o-", label="updates per episode")
    ax.set_yscale("log")
    ax.set_xlabel("training steps")
    ax.set_ylabel("updates per validation episode")
    twin = ax.twinx()
    twin.plot(steps, [p["failures"] for p in curve], "r^--", label="failures")
    twin.set_ylabel("failed validation episodes", color="r")
    ax.set_title(f"{plant}: learning curve")
    return _save(fig, path)
