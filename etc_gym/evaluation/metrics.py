"""Episode records and their metrics: pure functions of a record, so they can be checked by hand.

Definitions (per episode in :class:`EpisodeMetrics`; pooled by :func:`aggregate_metrics`):

* ``updates``: control updates *including the initial one at t_0* (the environment always
  computes ``u = K(x_0)``; an action 1 at ``t_0`` is that same update, not a second one);
  ``updates_per_second`` = ``updates / duration``.
* inter-event times: differences of consecutive update instants (the open interval after the last
  update is not counted); ``inter_event_min/mean/median/max``, and a histogram
  (``aggregate["histogram"]``: common edges, pooled and per-episode counts).
* Zeno-like behaviour: ``zeno_run`` is the longest run of consecutive inter-event times at the
  *floor period*: the check period ``dt`` (the smallest interval possible at check instants,
  equality within ``1e-6 dt``), or in continuous monitoring at or below the ``zeno_floor`` of
  :mod:`etc_gym.evaluation.continuous`; ``zeno_like`` is ``zeno_run >= zeno_min_run`` (default 10).
* stability: ``violations`` counts the check periods over which ``V = |y| + sqrt(w'Pw)`` grew
  (the environment's ``stability_violation``, relative tolerance ``EnvConfig.violation_tolerance``),
  ``violation_rate = violations / steps``; ``failed`` is True when the state left the domain.
* ``cost`` ``J = int_0^T |x|^2 dt``; ``cost_ratio = J / J_always`` with ``J_always`` from an
  always-update run from the same initial state (NaN without a reference; a failed episode's
  ``J`` covers only its shorter duration).
* ``final_norm`` = ``|x(T)|`` (at the failure instant for a failed episode).
* ``ultimate_bound``: the empirical ultimate bound, the largest ``|x|`` at the check instants of
  the last quarter of the horizon (NaN for an episode that ended before it; check instants only).
* ``deviation`` ``D = int |x - x_cont|^2 dt / int |x_cont|^2 dt``: the distance from the
  continuous-control trajectory ``x_cont`` from the same start (``x' = f(x, K(x))``, integrated
  on the same check grid with the same RK4 substeps, :attr:`PlantKernels.closed_loop_substep`;
  both integrals by the trapezoidal rule on the check instants, over the episode's duration).
  Holding prices here, where ``J`` can fall when the control is updated less.  NaN where not
  measured (continuous monitoring).
* ``breaches_avoidable`` / ``breaches_unavoidable`` / ``breaches_at_updates`` (only where a
  certificate with ``rho`` is evaluated, :mod:`etc_gym.evaluation.certificate`; else None): held
  check periods where ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))`` broke on the exact
  states while updating would have kept it; check instants where holding and updating both break
  it (whatever the trigger did); check periods that began with an update and broke it.  Counted
  strictly by default (``V(t + dt) > target``, no tolerance).
* ``certificate_margin``: the smallest ``(target - V(t + dt)) / V(t)`` over the held check periods
  of the episode (negative: a breach; NaN where not measured or never held).  Aggregates: totals,
  the smallest margin, and ``deviation_mean`` over episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "ZENO_MIN_RUN",
    "EpisodeRecord",
    "EpisodeMetrics",
    "episode_metrics",
    "aggregate_metrics",
    "inter_event_stats",
]

ZENO_MIN_RUN = 10
"""Default run length of floor-period inter-event times from which an episode is Zeno-like."""
_FLOOR_RTOL = 1e-6
_HIST_BINS = 30


@dataclass
class EpisodeRecord:
    """The raw outcome of one episode, from which :func:`episode_metrics` computes the metrics.

    :param initial_state: ``x_0``.
    :param event_times: instants of control updates, starting with ``t_0 = 0``.
    :param floor_period: the smallest possible inter-event time (check period ``dt``, or the
        dwell floor of continuous monitoring); inter-event times equal to it count as Zeno-like.
    :param duration: simulated time (horizon, or the failure instant).
    :param steps: number of check periods (intervals over which ``V`` was compared).
    :param violations: number of those intervals over which ``V`` grew.
    :param failed: the state left the domain.
    :param cost: ``int |x|^2 dt``.
    :param final_state: ``x`` at the end.
    :param hold_error: ``sum_k |x(t_i) - x(t_k+dt)|^2 dt`` over the check periods (``t_i`` the last
        update): the holding error the env's ``error_cost`` prices (NaN where not measured).
    :param trajectory: optional arrays for plots: ``time`` ``(K,)``, ``state`` ``(K, n)``,
        ``held_state`` ``(K, n)`` (before the decision at that instant).
    """

    initial_state: np.ndarray
    event_times: np.ndarray
    floor_period: float
    duration: float
    steps: int
    violations: int
    failed: bool
    cost: float
    final_state: np.ndarray
    trajectory: dict[str, np.ndarray] | None = None
    truncated_by_max_events: bool = False
    deviation: float = math.nan
    breaches_avoidable: int | None = None
    breaches_unavoidable: int | None = None
    breaches_at_updates: int | None = None
    certificate_margin: float = math.nan
    ultimate_bound: float = math.nan
    hold_error: float = math.nan

    @property
    def inter_event_times(self) -> np.ndarray:
        """Differences of consecutive update instants."""
        return np.diff(np.asarray(self.event_times, dtype=float))


@dataclass
class EpisodeMetrics:
    """Metrics of one episode (see the module docstring for definitions)."""

    index: int
    initial_state: list[float]
    duration: float
    steps: int
    updates: int
    updates_per_second: float
    inter_event_count: int
    inter_event_min: float
    inter_event_mean: float
    inter_event_median: float
    inter_event_max: float
    zeno_run: int
    zeno_like: bool
    violations: int
    violation_rate: float
    failed: bool
    cost: float
    cost_ratio: float
    final_norm: float
    deviation: float = math.nan
    breaches_avoidable: int | None = None
    breaches_unavoidable: int | None = None
    breaches_at_updates: int | None = None
    certificate_margin: float = math.nan
    ultimate_bound: float = math.nan
    hold_error: float = math.nan


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for flag in np.asarray(mask, dtype=bool):
        run = run + 1 if flag else 0
        best = max(best, run)
    return best


def inter_event_stats(intervals: np.ndarray) -> dict[str, float]:
    """``count, min, mean, median, max`` of inter-event times (NaN when there are none)."""
    arr = np.asarray(intervals, dtype=float)
    if arr.size == 0:
        return {"count": 0, "min": math.nan, "mean": math.nan, "median": math.nan, "max": math.nan}
    return {
        "count": int(arr.size),
        "min": float(arr.min()),
        "mean": float(arr.mean()),
        "median": float(np.median(arr)),
        "max": float(arr.max()),
    }


def episode_metrics(
    record: EpisodeRecord, index: int = 0, reference_cost: float | None = None, zeno_min_run: int = ZENO_MIN_RUN
) -> EpisodeMetrics:
    """Metrics of one :class:`EpisodeRecord`.

    :param record: the raw episode.
    :param index: its position in the evaluation.
    :param reference_cost: ``J`` of the always-update run from the same state (None: ratio NaN).
    :param zeno_min_run: run length of floor-period inter-event times that makes the episode Zeno-like.
    """
    intervals = record.inter_event_times
    stats = inter_event_stats(intervals)
    # At check instants no interval is shorter than dt, so "<= floor" is "== dt".
    at_floor = intervals <= record.floor_period * (1.0 + _FLOOR_RTOL) + 1e-12
    zeno_run = _longest_run(at_floor)
    updates = int(len(record.event_times))
    ratio = math.nan
    if reference_cost is not None and reference_cost > 0:
        ratio = float(record.cost / reference_cost)
    return EpisodeMetrics(
        index=index,
        initial_state=[float(v) for v in record.initial_state],
        duration=float(record.duration),
        steps=int(record.steps),
        updates=updates,
        updates_per_second=updates / record.duration if record.duration > 0 else math.nan,
        inter_event_count=int(stats["count"]),
        inter_event_min=stats["min"],
        inter_event_mean=stats["mean"],
        inter_event_median=stats["median"],
        inter_event_max=stats["max"],
        zeno_run=zeno_run,
        zeno_like=bool(zeno_run >= zeno_min_run),
        violations=int(record.violations),
        violation_rate=record.violations / record.steps if record.steps else math.nan,
        failed=bool(record.failed),
        cost=float(record.cost),
        cost_ratio=ratio,
        final_norm=float(np.linalg.norm(record.final_state)),
        ultimate_bound=float(record.ultimate_bound),
        deviation=float(record.deviation),
        hold_error=float(record.hold_error),
        breaches_avoidable=None if record.breaches_avoidable is None else int(record.breaches_avoidable),
        breaches_unavoidable=None if record.breaches_unavoidable is None else int(record.breaches_unavoidable),
        breaches_at_updates=None if record.breaches_at_updates is None else int(record.breaches_at_updates),
        certificate_margin=float(record.certificate_margin),
    )


def aggregate_metrics(
    records: list[EpisodeRecord], episodes: list[EpisodeMetrics], bins: int = _HIST_BINS
) -> dict[str, Any]:
    """Pooled metrics over episodes: totals, pooled inter-event statistics and a common histogram."""
    intervals = [r.inter_event_times for r in records]
    pooled = np.concatenate(intervals) if intervals else np.zeros(0)
    stats = inter_event_stats(pooled)
    duration = float(sum(e.duration for e in episodes))
    steps = int(sum(e.steps for e in episodes))
    updates = int(sum(e.updates for e in episodes))
    violations = int(sum(e.violations for e in episodes))
    if pooled.size:
        hi = float(pooled.max())
        lo = float(pooled.min())
        edges = np.linspace(lo, hi, bins + 1) if hi > lo else np.array([lo * (1 - 1e-9), hi * (1 + 1e-9) + 1e-15])
    else:
        edges = np.array([0.0, 1.0])
    ratios = np.array([e.cost_ratio for e in episodes], dtype=float)
    deviations = np.array([e.deviation for e in episodes], dtype=float)
    measured = [e for e in episodes if e.breaches_avoidable is not None]
    bounds = np.array([e.ultimate_bound for e in episodes], dtype=float)
    hold_errors = np.array([e.hold_error for e in episodes], dtype=float)
    margins = np.array([e.certificate_margin for e in episodes], dtype=float)
    return {
        "episodes": len(episodes),
        "failures": int(sum(e.failed for e in episodes)),
        "failure_rate": float(np.mean([e.failed for e in episodes])) if episodes else math.nan,
        "duration": duration,
        "steps": steps,
        "updates": updates,
        "updates_mean": updates / len(episodes) if episodes else math.nan,
        "updates_per_second": updates / duration if duration > 0 else math.nan,
        "inter_event_count": stats["count"],
        "inter_event_min": stats["min"],
        "inter_event_mean": stats["mean"],
        "inter_event_median": stats["median"],
        "inter_event_max": stats["max"],
        "zeno_episodes": int(sum(e.zeno_like for e in episodes)),
        "zeno_run_max": int(max((e.zeno_run for e in episodes), default=0)),
        "violations": violations,
        "violation_rate": violations / steps if steps else math.nan,
        "cost_mean": float(np.mean([e.cost for e in episodes])) if episodes else math.nan,
        "cost_ratio_mean": float(np.nanmean(ratios)) if np.isfinite(ratios).any() else math.nan,
        "final_norm_max": float(max((e.final_norm for e in episodes), default=math.nan)),
        "ultimate_bound_max": float(np.nanmax(bounds)) if np.isfinite(bounds).any() else math.nan,
        "deviation_mean": float(np.nanmean(deviations)) if np.isfinite(deviations).any() else math.nan,
        "hold_error_mean": float(np.nanmean(hold_errors)) if np.isfinite(hold_errors).any() else math.nan,
        "breaches_avoidable": int(sum(e.breaches_avoidable or 0 for e in measured)) if measured else None,
        "breaches_unavoidable": int(sum(e.breaches_unavoidable or 0 for e in measured)) if measured else None,
        "breaches_at_updates": int(sum(e.breaches_at_updates or 0 for e in measured)) if measured else None,
        "certificate_margin_min": float(np.nanmin(margins)) if np.isfinite(margins).any() else math.nan,
        "histogram": {
            "edges": edges.tolist(),
            "counts": np.histogram(pooled, bins=edges)[0].tolist(),
            "per_episode": [np.histogram(iv, bins=edges)[0].tolist() for iv in intervals],
        },
    }
