"""The certified comparison: learned and analytic triggers on updates, deviation and breaches, with intervals.

Every trigger runs from the same starts at the plant's check period and horizon, through
:func:`etc_gym.evaluation.certificate.evaluate_certified` (the certificate of
:mod:`etc_gym.baselines.certified` with ``rho``).  Per trigger: updates per episode, the
deviation ``D = int |x - x_cont|^2 / int |x_cont|^2`` from the continuous controller's trajectory,
``J / J_always`` (means over the starts with seeded 95 % bootstrap intervals,
:func:`etc_gym.evaluation.statistics.mean_ci`), avoidable and unavoidable breaches (summed over
the starts) and failures.  A trigger "beats" another only where their intervals separate
(:func:`etc_gym.evaluation.statistics.beats`); the table marks it.

The analytic frontier (:func:`analytic_frontier`): the best-known certified schedule from each
start (:func:`etc_gym.evaluation.search_certified_schedules`: the limit row, a schedule found by
search on the nominal model and replayed), the certified planner (receding horizon), the greedy
certified rule (the shield around "never update": the sparsest choice at each check instant, not
over an episode), dynamic event triggering on the paper's threshold, the paper's rule at its
sigma, and time-triggered control at the longest period with no avoidable breach from these
starts.  Every row also gives its updates per start over the best-known schedule's (``updates /
best known``, mean and interval over the starts).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from tqdm.auto import tqdm

from etc_gym.atomic import atomic_savefig, atomic_write_text
from etc_gym.baselines import make_rule
from etc_gym.evaluation.certificate import evaluate_certified, longest_certified_period
from etc_gym.evaluation.results import EvaluationResult, jsonable
from etc_gym.evaluation.schedule import DEFAULT_CANDIDATES, DEFAULT_WIDTH, search_certified_schedules
from etc_gym.evaluation.statistics import Interval, beats, mean_ci, paired_difference_ci
from etc_gym.experiments.plots import log_ticks
from etc_gym.interrupts import check_interrupt, immediate_interrupts
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = [
    "BEST_KNOWN",
    "MAIN_JOB_BUDGET",
    "CertifiedRow",
    "CertifiedComparison",
    "analytic_frontier",
    "certified_comparison",
]

BEST_KNOWN = "best-known schedule"
"""Name prefix of the limit row (the best-known certified schedule from each start)."""
MAIN_JOB_BUDGET = {"width": 8, "candidates": 64}
"""The schedule search's budget in the main job and ``etc-gym evaluate`` (the benchmarks run
:data:`~etc_gym.evaluation.schedule.DEFAULT_WIDTH` / ``DEFAULT_CANDIDATES``)."""

DYNAMIC_DEFAULT = (0.01, 1.0)
"""``(lam, theta)`` of the dynamic rule in the frontier (the sparsest of those measured on Examples 1 and 2)."""


@dataclass
class CertifiedRow:
    """One trigger of a certified comparison (means and 95 % intervals over the starts)."""

    name: str
    policy: dict[str, Any]
    updates: Interval
    deviation: Interval
    cost_ratio: Interval
    breaches_avoidable: int
    breaches_unavoidable: int
    failures: int
    episodes: int
    vs_best: Interval | None = None
    """Updates per start over the best-known schedule's from that start (None without that row)."""


def _row(name: str, result: EvaluationResult, seed: int, best: list[int] | None = None) -> CertifiedRow:
    eps = result.episodes
    agg = result.aggregate
    vs_best = None
    if best is not None and len(best) == len(eps):
        vs_best = mean_ci([e.updates / b for e, b in zip(eps, best)], seed=seed)
    return CertifiedRow(
        name=name,
        policy=result.policy,
        updates=mean_ci([e.updates for e in eps], seed=seed),
        deviation=mean_ci([e.deviation for e in eps], seed=seed),
        cost_ratio=mean_ci([e.cost_ratio for e in eps], seed=seed),
        breaches_avoidable=int(agg["breaches_avoidable"]),
        breaches_unavoidable=int(agg["breaches_unavoidable"]),
        failures=int(agg["failures"]),
        episodes=len(eps),
        vs_best=vs_best,
    )


@dataclass
class CertifiedComparison:
    """Rows of a certified comparison and the evaluations behind them."""

    plant: str
    rho: float
    dt: float
    horizon: float
    rows: list[CertifiedRow]
    results: dict[str, EvaluationResult]

    def verdict(self, first: str, second: str, key: str) -> str:
        """``+`` where trigger ``first`` is lower than ``second`` on ``key`` (``updates`` or
        ``deviation``), ``-`` where higher, ``=`` where undecided: paired on the same starts (the
        95 % interval of the mean per-start difference excludes 0) where both evaluations are
        here, else by separated intervals over the starts."""
        a, b = self.results.get(first), self.results.get(second)
        if a is not None and b is not None and len(a.episodes) == len(b.episodes):
            diff = paired_difference_ci(
                [getattr(e, key) for e in a.episodes], [getattr(e, key) for e in b.episodes], seed=0
            )
            return "+" if diff.high < 0 else ("-" if diff.low > 0 else "=")
        rows = {row.name: row for row in self.rows}
        return _verdict(rows[first], rows[second], key)

    def table(self, focus: str | None = None) -> str:
        """A printable table; with ``focus``, a column says where that trigger beats (+) or loses
        to (-) each other trigger on updates / D (:meth:`verdict`: paired on the same starts)."""
        lines = [
            f"{self.plant}: certified comparison, rho = {self.rho:g}, {self.rows[0].episodes} starts, "
            f"dt = {self.dt * 1e3:g} ms, horizon = {self.horizon:g} s (means with 95 % bootstrap intervals)",
            f"{'trigger':<34} {'updates':>26} {'upd/best known':>22} {'D':>30} {'J/J_always':>26} {'avoid.':>7} "
            f"{'unavoid.':>8} {'fail':>5}" + ("  vs " + focus + " (upd/D)" if focus else ""),
        ]
        base = next((r for r in self.rows if r.name == focus), None)
        for row in self.rows:
            mark = ""
            if base is not None and row is not base:
                mark = "  " + "/".join(self.verdict(base.name, row.name, key) for key in ("updates", "deviation"))
            ratio = "-" if row.vs_best is None else _fmt(row.vs_best, ".2f")
            lines.append(
                f"{row.name:<34} {_fmt(row.updates, '.1f'):>26} {ratio:>22} {_fmt(row.deviation, '.3g'):>30} "
                f"{_fmt(row.cost_ratio, '.4f'):>26} {row.breaches_avoidable:>7d} {row.breaches_unavoidable:>8d} "
                f"{row.failures:>2d}/{row.episodes}{mark}"
            )
        if base is not None:
            lines.append(
                f"(+: {focus} is lower, paired on the same starts: the 95 % interval of the mean per-start "
                "difference lies below 0; -: above; =: it contains 0)"
            )
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Plain data: settings and rows (intervals as mean, low, high)."""
        rows = []
        for row in self.rows:
            data = asdict(row)
            for key in ("updates", "deviation", "cost_ratio"):
                data[key] = getattr(row, key).to_dict()
            data["vs_best"] = None if row.vs_best is None else row.vs_best.to_dict()
            rows.append(data)
        return jsonable({"plant": self.plant, "rho": self.rho, "dt": self.dt, "horizon": self.horizon, "rows": rows})

    def write(self, out_dir: Path | str, stem: str = "certified") -> Path:
        """Write ``<stem>.json`` atomically; returns its path."""
        return atomic_write_text(Path(out_dir) / f"{stem}.json", json.dumps(self.to_dict(), indent=1))

    def plot(self, path: Path | str) -> Path:
        """Updates per episode against ``D`` (both log scale), with 95 % intervals; triggers with
        avoidable breaches drawn as crosses."""
        fig = Figure(figsize=(7, 4.8))
        ax = fig.subplots()
        for row in self.rows:
            u, d = row.updates, row.deviation
            if not (math.isfinite(u.mean) and math.isfinite(d.mean)) or d.mean <= 0:
                continue
            marker = "x" if row.breaches_avoidable else ("*" if row.name.startswith("ppo") else "o")
            ax.errorbar(
                [u.mean],
                [d.mean],
                xerr=[[u.mean - u.low], [u.high - u.mean]],
                yerr=[[d.mean - d.low], [d.high - d.mean]],
                fmt=marker,
                ms=9 if marker == "*" else 6,
                capsize=2,
                label=row.name,
            )
        ax.set(xscale="log", yscale="log", xlabel="updates per episode", ylabel="D (deviation from continuous control)")
        log_ticks(ax.xaxis, ax.yaxis)
        ax.set_title(f"{self.plant}: certified comparison (x: avoidable breaches; bars: 95 % intervals)", fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        return atomic_savefig(fig, path, dpi=120)


def _fmt(interval: Interval, spec: str) -> str:
    if not math.isfinite(interval.mean):
        return "-"
    return f"{interval.mean:{spec}} [{interval.low:{spec}}, {interval.high:{spec}}]"


def _verdict(base: CertifiedRow, other: CertifiedRow, key: str) -> str:
    a, b = getattr(base, key), getattr(other, key)
    if beats(a, b):
        return "+"
    if beats(b, a):
        return "-"
    return "="


def analytic_frontier(
    plant: Plant,
    initial_states: np.ndarray,
    rho: float = 0.0,
    dynamic: tuple[float, float] = DYNAMIC_DEFAULT,
    period_search: bool = True,
    schedule: bool = True,
    schedule_budget: dict[str, Any] | None = None,
    planner: bool = True,
    progress: bool = False,
) -> dict[str, Trigger]:
    """The certified analytic baselines for ``plant`` from ``initial_states`` (see the module docstring).

    :param schedule: include the best-known schedule (a search from every start: the slowest row).
    :param schedule_budget: ``width`` / ``candidates`` / ``lookahead`` of that search (the
        defaults of :func:`~etc_gym.evaluation.search_certified_schedules` where missing).
    :param planner: include the certified planner (its defaults).
    :param progress: progress bars.
    """
    lam, theta = dynamic
    frontier: dict[str, Trigger] = {}
    budget = dict(schedule_budget or {})
    if schedule:
        width = int(budget.pop("width", DEFAULT_WIDTH))
        candidates = int(budget.pop("candidates", DEFAULT_CANDIDATES))
        with immediate_interrupts():  # a search of minutes without safe points, that writes nothing
            found = search_certified_schedules(
                plant, initial_states, rho=rho, width=width, candidates=candidates, progress=progress, **budget
            )
        label = (
            f"{BEST_KNOWN} (w {width}, c {candidates}"
            + (f", {budget['lookahead']:g} s" if budget.get("lookahead") else "")
            + ")"
        )
        frontier[label] = found.trigger(plant)
    if planner:
        frontier["certified_planner"] = make_rule("certified_planner", plant, rho=rho)
    frontier[f"greedy_certified (rho={rho:g})"] = make_rule("greedy_certified", plant, rho=rho)
    frontier[f"dynamic_sigma_sf ({lam:g}, {theta:g})"] = make_rule("dynamic_sigma_sf", plant, lam=lam, theta=theta)
    frontier["sigma_sf (paper's sigma)"] = make_rule("sigma_sf", plant)
    if period_search:
        check_interrupt()
        found_period = longest_certified_period(plant, initial_states, rho=rho)
        if found_period.k > 0:
            frontier[f"time_triggered @ {found_period.period * 1e3:g} ms (certified)"] = make_rule(
                "time_triggered", plant, period=found_period.period
            )
    return frontier


def certified_comparison(
    triggers: dict[str, Trigger],
    plant: Plant,
    initial_states: np.ndarray,
    rho: float = 0.0,
    seed: int = 0,
    progress: bool = False,
) -> CertifiedComparison:
    """Evaluate every trigger from the same starts with the certificate ``rho``; one row each (with
    ``updates / best known`` where a row named :data:`BEST_KNOWN` is among them)."""
    results: dict[str, EvaluationResult] = {}
    for name, trigger in tqdm(triggers.items(), desc=f"certified ({plant.name})", disable=not progress, leave=False):
        check_interrupt()  # a safe point between rows (SIGTERM, Ctrl-C)
        results[name] = evaluate_certified(trigger, initial_states, rho=rho, plant=plant, seed=seed)
    first = next(iter(results.values()))
    best_name = next((name for name in results if name.startswith(BEST_KNOWN)), None)
    best = None if best_name is None else [e.updates for e in results[best_name].episodes]
    rows = [_row(name, result, seed, best) for name, result in results.items()]
    return CertifiedComparison(plant.name, float(rho), first.dt, first.horizon, rows, results)
