"""The certified comparison: learned and analytic triggers on updates, deviation and breaches, with intervals.

Every trigger runs from the same starts at the plant's check period and horizon, through
:func:`etc_gym.evaluation.certificate.evaluate_certified` (the certificate of
:mod:`etc_gym.baselines.certified` with ``rho``, breaches counted strictly).  Per trigger: updates
per episode, the deviation ``D = int |x - x_cont|^2 / int |x_cont|^2`` from the continuous
controller's trajectory, ``J / J_always`` (means over the starts with seeded 95 % bootstrap
intervals, :func:`etc_gym.evaluation.statistics.mean_ci`), the breaches (avoidable, at updates,
unavoidable; summed over the starts), the smallest certificate margin, failures, the trigger's
wall time per update (its ``predict`` over the evaluation, batched, over its updates) and per
decision of its own (``ms/dec``: a hold trigger's choice of a hold, any other trigger's check
instant; :func:`etc_gym.evaluation.cost.counting_decisions`), and the
**robustness column** (:func:`etc_gym.evaluation.robustness.check_robustness`: the same trigger
from 8 perturbed copies of every start at ``eps = 1e-6`` and with twice the substeps; updates and
avoidable breaches; a row that breaches or fails there is flagged with ``!``).  A trigger
"beats" another only where their intervals separate (:func:`etc_gym.evaluation.statistics.beats`);
the table marks it.

The analytic frontier (:func:`analytic_frontier`): **the limit** (:data:`LIMIT`), the robust
receding-horizon planner (:class:`~etc_gym.baselines.planner.RobustPlanner`: a feedback trigger
whose count survives perturbed starts and a finer integrator, the best-known certified feedback
trigger), the certified planner (beam search), the greedy certified rule (the shield around
"never update": the sparsest choice at each check instant, not over an episode), dynamic event
triggering on the paper's threshold, the paper's rule at its sigma, time-triggered control at the
longest period with no avoidable breach from these starts, and, as a labelled diagnostic, the
open-loop schedule searched on the exact model (:data:`OPEN_LOOP`,
:func:`etc_gym.evaluation.search_certified_schedules`): a list of update instants that is only as
good as the model's 16th digit (its robustness column shows it).  Every row gives its updates per
start over the limit's from the same start (``upd/limit``, mean and interval over the starts).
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
from etc_gym.envs.rollouts import Ensemble
from etc_gym.evaluation.certificate import evaluate_certified, longest_certified_period
from etc_gym.evaluation.cost import counting_decisions
from etc_gym.evaluation.results import EvaluationResult, jsonable
from etc_gym.evaluation.robustness import Perturbation, RobustnessCheck, check_robustness
from etc_gym.evaluation.schedule import DEFAULT_CANDIDATES, DEFAULT_WIDTH, search_certified_schedules
from etc_gym.evaluation.statistics import Interval, beats, mean_ci, paired_difference_ci
from etc_gym.experiments.plots import log_ticks
from etc_gym.interrupts import check_interrupt, immediate_interrupts
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = [
    "LIMIT",
    "OPEN_LOOP",
    "ROBUST_OPEN_LOOP",
    "MAIN_JOB_BUDGET",
    "ROBUSTNESS",
    "CertifiedRow",
    "CertifiedComparison",
    "analytic_frontier",
    "certified_comparison",
]

LIMIT = "robust_planner (limit)"
"""Name of the limit row: the robust planner, the best-known certified feedback trigger."""
OPEN_LOOP = "open-loop schedule (exact model)"
"""Name prefix of the open-loop schedule's row, a diagnostic (not a limit: it breaks under a 1e-15
perturbation of its start)."""
ROBUST_OPEN_LOOP = "open-loop schedule (robust)"
"""Name prefix of the open-loop schedule searched on an ensemble (``analytic_frontier(robust_schedule=...)``)."""
MAIN_JOB_BUDGET = {"width": 8, "candidates": 64}
"""The open-loop schedule search's budget in the main job and ``etc-gym evaluate`` (the benchmarks
run :data:`~etc_gym.evaluation.schedule.DEFAULT_WIDTH` / ``DEFAULT_CANDIDATES``)."""

ROBUSTNESS = Perturbation()
"""The robustness column's settings: 8 copies of every start at ``eps = 1e-6``, twice the substeps."""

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
    vs_limit: Interval | None = None
    """Updates per start over the limit's from that start (None without that row)."""
    breaches_at_updates: int = 0
    """Check periods that began with an update and broke the certificate."""
    margin_min: float = math.nan
    """The smallest relative certificate margin over the held check periods (negative: a breach)."""
    seconds_per_update: float = math.nan
    """The trigger's wall time (its ``predict``, batched over the starts) per update."""
    seconds_per_decision: float = math.nan
    """The trigger's wall time per decision of its own, batched over the starts
    (:func:`etc_gym.evaluation.cost.counting_decisions`): a hold trigger's per hold chosen (the
    planner's search; a learned event-level trigger's features, network and refinement; its
    shield's test at the check instants between is in ``seconds_per_update``), any other
    trigger's per check instant (its ``predict``: the network and the shield's test)."""
    robustness: dict[str, Any] | None = None
    """:meth:`etc_gym.evaluation.robustness.RobustnessCheck.summary` (None: not checked)."""

    @property
    def flagged(self) -> bool:
        """Breaches or failures under the robustness check."""
        return bool(self.robustness and self.robustness.get("flagged"))


def _row(
    name: str,
    result: EvaluationResult,
    seed: int,
    limit: list[int] | None = None,
    robustness: Any = None,
    seconds_per_decision: float = math.nan,
) -> CertifiedRow:
    eps = result.episodes
    agg = result.aggregate
    vs_limit = None
    if limit is not None and len(limit) == len(eps):
        vs_limit = mean_ci([e.updates / b for e, b in zip(eps, limit)], seed=seed)
    updates = int(agg["updates"])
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
        vs_limit=vs_limit,
        breaches_at_updates=int(agg.get("breaches_at_updates") or 0),
        margin_min=float(agg.get("certificate_margin_min", math.nan)),
        seconds_per_update=float(result.settings.get("trigger_seconds", math.nan)) / updates if updates else math.nan,
        robustness=None if robustness is None else robustness.summary(),
        seconds_per_decision=seconds_per_decision,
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
        robust = next((r.robustness for r in self.rows if r.robustness), None)
        lines = [
            f"{self.plant}: certified comparison, rho = {self.rho:g}, {self.rows[0].episodes} starts, "
            f"dt = {self.dt * 1e3:g} ms, horizon = {self.horizon:g} s (means with 95 % bootstrap intervals; "
            "breaches counted strictly)",
            f"{'trigger':<34} {'updates':>24} {'upd/limit':>20} {'D':>28} {'J/J_always':>25} {'avoid.':>6} "
            f"{'at upd.':>7} {'unavoid.':>8} {'margin':>9} {'fail':>5} {'ms/upd':>8} {'ms/dec':>8}"
            + (f" {'perturbed: upd, avoid.':>23} {'finer: upd, avoid.':>19}" if robust else "")
            + ("  vs " + focus + " (upd/D)" if focus else ""),
        ]
        base = next((r for r in self.rows if r.name == focus), None)
        for row in self.rows:
            mark = ""
            if base is not None and row is not base:
                mark = "  " + "/".join(self.verdict(base.name, row.name, key) for key in ("updates", "deviation"))
            ratio = "-" if row.vs_limit is None else _fmt(row.vs_limit, ".2f")
            line = (
                f"{row.name:<34} {_fmt(row.updates, '.1f'):>24} {ratio:>20} {_fmt(row.deviation, '.3g'):>28} "
                f"{_fmt(row.cost_ratio, '.4f'):>25} {row.breaches_avoidable:>6d} {row.breaches_at_updates:>7d} "
                f"{row.breaches_unavoidable:>8d} {row.margin_min:>9.2g} {row.failures:>2d}/{row.episodes:<2d} "
                f"{row.seconds_per_update * 1e3:>8.3g} {row.seconds_per_decision * 1e3:>8.3g}"
            )
            if robust:
                line += _robustness_cells(row.robustness)
            lines.append(line + mark)
        if robust:
            settings = robust["settings"]
            lines.append(
                f"(robustness: {settings['copies']} copies of every start at eps = {settings['eps']:g}, and "
                f"{settings['finer']}x the substeps; ! marks a row with breaches or failures there)"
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
            data["vs_limit"] = None if row.vs_limit is None else row.vs_limit.to_dict()
            data["flagged"] = row.flagged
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
            marker = "x" if row.breaches_avoidable or row.flagged else ("*" if "ppo" in row.name else "o")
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
        ax.set_title(
            f"{self.plant}: certified comparison (x: breaches, here or under perturbation; bars: 95 % intervals)",
            fontsize=9,
        )
        ax.legend(fontsize=7)
        fig.tight_layout()
        return atomic_savefig(fig, path, dpi=120)


def _robustness_cells(summary: dict[str, Any] | None) -> str:
    if not summary:
        return f" {'-':>23} {'-':>19}"
    cells = []
    for key, width in (("perturbed", 23), ("finer", 19)):
        part = summary[key]
        flag = "!" if part["breaches_avoidable"] or part["failures"] else " "
        cells.append(f"{part['updates_mean']:.1f}, {part['breaches_avoidable']:d}{flag}".rjust(width))
    return " " + " ".join(cells)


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
    robust_schedule: Ensemble | None = None,
    planner: bool = True,
    limit: bool = True,
    progress: bool = False,
) -> dict[str, Trigger]:
    """The certified analytic baselines for ``plant`` from ``initial_states`` (see the module docstring).

    :param schedule: include the open-loop schedule on the exact model (a search from every
        start: the slowest row; a diagnostic, not the limit).
    :param schedule_budget: ``width`` / ``candidates`` / ``lookahead`` of that search (the
        defaults of :func:`~etc_gym.evaluation.search_certified_schedules` where missing).
    :param robust_schedule: also the open-loop schedule searched on this ensemble (the row
        :data:`ROBUST_OPEN_LOOP`; about ``robust_schedule.size`` times the exact search's cost);
        None: not searched.
    :param planner: include the certified planner (its defaults).
    :param limit: include the limit, the robust planner (its defaults).
    :param progress: progress bars.
    """
    lam, theta = dynamic
    frontier: dict[str, Trigger] = {}
    if limit:
        frontier[LIMIT] = make_rule("robust_planner", plant, rho=rho)
    budget = dict(schedule_budget or {})
    if schedule:
        width = int(budget.pop("width", DEFAULT_WIDTH))
        candidates = int(budget.pop("candidates", DEFAULT_CANDIDATES))
        with immediate_interrupts():  # a search of minutes without safe points, that writes nothing
            for name, ensemble in ((OPEN_LOOP, None), (ROBUST_OPEN_LOOP, robust_schedule)):
                if name == ROBUST_OPEN_LOOP and ensemble is None:
                    continue
                found = search_certified_schedules(
                    plant,
                    initial_states,
                    rho=rho,
                    width=width,
                    candidates=candidates,
                    progress=progress,
                    robust=ensemble,
                    validation=None,  # the comparison's robustness column replays every row perturbed
                    **budget,
                )
                label = (
                    f"{name} (w {width}, c {candidates}"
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
    robustness: Perturbation | None = ROBUSTNESS,
    limit_updates: list[int] | None = None,
) -> CertifiedComparison:
    """Evaluate every trigger from the same starts with the certificate ``rho``; one row each, with
    ``upd/limit`` where the :data:`LIMIT` row is among them (or ``limit_updates``, its per-start
    updates, are given) and the robustness column (``robustness``: its settings; None: skipped)."""
    results: dict[str, EvaluationResult] = {}
    checks: dict[str, RobustnessCheck] = {}
    per_decision: dict[str, float] = {}
    for name, trigger in tqdm(triggers.items(), desc=f"certified ({plant.name})", disable=not progress, leave=False):
        check_interrupt()  # a safe point between rows (SIGTERM, Ctrl-C)
        with counting_decisions(trigger) as clock:
            results[name] = evaluate_certified(trigger, initial_states, rho=rho, plant=plant, seed=seed)
        per_decision[name] = clock.cost(0).seconds_per_decision
        if robustness is not None:
            check_interrupt()
            checks[name] = check_robustness(
                trigger,
                plant,
                initial_states,
                rho=rho,
                perturbation=robustness,
                seed=seed,
                updates=results[name].aggregate["updates_mean"],
            )
    first = next(iter(results.values()))
    if LIMIT in results:
        limit_updates = [e.updates for e in results[LIMIT].episodes]
    rows = [
        _row(name, result, seed, limit_updates, checks.get(name), per_decision[name])
        for name, result in results.items()
    ]
    return CertifiedComparison(plant.name, float(rho), first.dt, first.horizon, rows, results)
