"""The learned trigger beside the analytic rules: one table, JSON, CSV and plots.

Every policy is run by :func:`etc_gym.evaluation.evaluate` from the same held-out initial states
at the plant's default check period and horizon; this module only assembles the results.  The
always-update run is evaluated once and is the reference of every cost ratio.

Usage::

    from etc_gym.experiments.compare import analytic_baselines, compare

    policies = {"ppo": trigger, **analytic_baselines(plant, ppo_updates_per_second=2.0)}
    comparison = compare(policies, plant, states)
    print(comparison.table()); comparison.write("runs/x")
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from etc_gym import baselines
from etc_gym.atomic import atomic_write_bytes
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation.runner import evaluate
from etc_gym.interrupts import check_interrupt
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = [
    "ComparisonRow",
    "Comparison",
    "analytic_baselines",
    "compare",
    "pareto_series",
    "PAPER_RULE",
    "TABLE_COLUMNS",
]

PAPER_RULE = "sigma_sf"
"""The paper's main rule (eq. ``sigma_sf``, Proposition ``second_new_proposition``) at the paper's sigma."""

TABLE_COLUMNS = (
    ("name", "trigger", "{:<24}"),
    ("updates_mean", "updates", "{:>9.1f}"),
    ("inter_event_mean_ms", "IET mean [ms]", "{:>13.1f}"),
    ("inter_event_min_ms", "IET min [ms]", "{:>12.1f}"),
    ("violations", "V grew", "{:>7d}"),
    ("failures", "failures", "{:>8}"),
    ("cost_ratio_mean", "J/J_always", "{:>10.4f}"),
    ("cost_ratio_max", "max", "{:>8.4f}"),
)


@dataclass
class ComparisonRow:
    """Aggregate metrics of one trigger on the comparison states (inter-event times in ms)."""

    name: str
    policy: dict[str, Any]
    episodes: int
    updates_mean: float
    updates_per_second: float
    inter_event_mean_ms: float
    inter_event_min_ms: float
    violations: int
    violation_rate: float
    failures: int
    cost_mean: float
    cost_ratio_mean: float
    cost_ratio_max: float


def _nan(value: Any) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return math.nan
    return value


@dataclass
class Comparison:
    """Rows of a comparison plus the underlying evaluation results (by trigger name)."""

    plant: str
    dt: float
    horizon: float
    initial_states: np.ndarray
    rows: list[ComparisonRow]
    results: dict[str, Any] = field(default_factory=dict, repr=False)
    reference_costs: np.ndarray | None = None

    def row(self, name: str) -> ComparisonRow:
        """The row called ``name``."""
        for row in self.rows:
            if row.name == name:
                return row
        raise KeyError(f"no trigger {name!r} in this comparison; have {[r.name for r in self.rows]}")

    def table(self) -> str:
        """A printable table, one line per trigger."""
        widths = [len(fmt.format(0.0 if "f" in fmt else ("" if "<" in fmt else 0))) for _, _, fmt in TABLE_COLUMNS]
        header = " ".join(
            title.ljust(w) if i == 0 else title.rjust(w)
            for i, ((_, title, _), w) in enumerate(zip(TABLE_COLUMNS, widths))
        )
        lines = [
            f"{self.plant}: {len(self.initial_states)} held-out initial states, dt = {self.dt * 1e3:g} ms, "
            f"horizon = {self.horizon:g} s",
            header,
        ]
        for row in self.rows:
            values = asdict(row)
            values["failures"] = f"{row.failures}/{row.episodes}"
            cells = []
            for (key, _, fmt), width in zip(TABLE_COLUMNS, widths):
                value = values[key]
                if isinstance(value, float) and not math.isfinite(value):
                    cells.append("-".rjust(width))
                else:
                    cells.append(fmt.format(value))
            lines.append(" ".join(cells))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Plain data: settings, rows, and each trigger's per-episode metrics."""

        def clean(value: Any) -> Any:
            if isinstance(value, dict):
                return {str(k): clean(v) for k, v in value.items()}
            if isinstance(value, (list, tuple)):
                return [clean(v) for v in value]
            if isinstance(value, (float, np.floating)):
                return float(value) if math.isfinite(value) else None
            if isinstance(value, np.integer):
                return int(value)
            if isinstance(value, np.ndarray):
                return clean(value.tolist())
            return value

        return clean(
            {
                "plant": self.plant,
                "dt": self.dt,
                "horizon": self.horizon,
                "initial_states": self.initial_states,
                "rows": [asdict(r) for r in self.rows],
                "episodes": {name: [asdict(e) for e in res.episodes] for name, res in self.results.items()},
            }
        )

    def write(self, out_dir: Path | str, stem: str = "comparison") -> dict[str, Path]:
        """Write ``<stem>.json`` and ``<stem>.csv`` (atomically); returns the paths."""
        out_dir = Path(out_dir)
        paths = {
            "json": atomic_write_bytes(out_dir / f"{stem}.json", json.dumps(self.to_dict(), indent=1).encode()),
        }
        buffer = io.StringIO()
        keys = [k for k in asdict(self.rows[0]) if k != "policy"] if self.rows else []
        writer = csv.writer(buffer)
        writer.writerow(["plant", *keys, "policy"])
        for row in self.rows:
            d = asdict(row)
            writer.writerow([self.plant, *[d[k] for k in keys], json.dumps(row.policy)])
        paths["csv"] = atomic_write_bytes(out_dir / f"{stem}.csv", buffer.getvalue().encode())
        return paths


def analytic_baselines(plant: Plant, ppo_updates_per_second: float | None = None) -> dict[str, Trigger]:
    """Every analytic rule of :mod:`etc_gym.baselines` at its default (the paper's) parameters.

    Time-triggered control runs at the same average rate as the learned trigger when
    ``ppo_updates_per_second`` is given (label ``time_triggered@ppo_rate``), else it is left out.
    """
    policies: dict[str, Trigger] = {}
    for name in baselines.RULES:
        if name == "scheduled":  # replays given schedules: not a rule with defaults
            continue
        if name == "time_triggered":
            if ppo_updates_per_second and ppo_updates_per_second > 0:
                policies["time_triggered@ppo_rate"] = baselines.make_rule(
                    name, plant, period=1.0 / ppo_updates_per_second
                )
            continue
        policies[name] = baselines.make_rule(name, plant)
    return policies


def compare(
    policies: dict[str, Trigger],
    plant: Plant,
    initial_states: np.ndarray,
    horizon: float | None = None,
    record: tuple[str, ...] = (),
    progress: bool = False,
    known_results: dict[str, Any] | None = None,
) -> Comparison:
    """Evaluate each policy from the same initial states; the always-update run is the cost reference.

    :param policies: trigger name -> policy with the SB3 ``predict`` signature.
    :param plant: the plant.
    :param initial_states: ``(N, n)`` held-out initial states.
    :param horizon: episode length (plant default if None).
    :param record: names whose trajectories are kept (for plots).
    :param progress: a tqdm bar over the policies.
    :param known_results: evaluation results already computed (same states and horizon), by name.
    """
    states = np.asarray(initial_states, dtype=float)
    config = EnvConfig(horizon=horizon)
    reference = policies.get("always") or baselines.make_rule("always", plant)
    ref = evaluate(reference, states, plant=plant, config=config, reference=False)
    ref_costs = np.array([e.cost for e in ref.episodes])
    results: dict[str, Any] = {}
    rows = []
    for name, policy in tqdm(policies.items(), desc=f"evaluate ({plant.name})", disable=not progress, leave=False):
        check_interrupt()  # a safe point between rows (SIGTERM, Ctrl-C)
        result = (known_results or {}).get(name)
        if result is None and policy is reference and name not in record:
            result = ref
        if result is None:
            result = evaluate(
                policy, states, plant=plant, config=config, reference=False, record_trajectory=name in record
            )
        for episode, ref_cost in zip(result.episodes, ref_costs):
            episode.cost_ratio = float(episode.cost / ref_cost) if ref_cost > 0 else math.nan
        ratios = np.array([e.cost_ratio for e in result.episodes])
        agg = result.aggregate
        results[name] = result
        rows.append(
            ComparisonRow(
                name=name,
                policy=result.policy,
                episodes=int(agg["episodes"]),
                updates_mean=float(agg["updates_mean"]),
                updates_per_second=float(agg["updates_per_second"]),
                inter_event_mean_ms=_nan(agg["inter_event_mean"]) * 1e3,
                inter_event_min_ms=_nan(agg["inter_event_min"]) * 1e3,
                violations=int(agg["violations"]),
                violation_rate=_nan(agg["violation_rate"]),
                failures=int(agg["failures"]),
                cost_mean=_nan(agg["cost_mean"]),
                cost_ratio_mean=float(np.mean(ratios)),
                cost_ratio_max=float(np.max(ratios)),
            )
        )
    return Comparison(
        plant=plant.name,
        dt=ref.dt,
        horizon=ref.horizon,
        initial_states=states,
        rows=rows,
        results=results,
        reference_costs=ref_costs,
    )


def pareto_series(
    label: str,
    policies: dict[Any, Trigger],
    plant: Plant,
    initial_states: np.ndarray,
    reference_costs: np.ndarray,
    horizon: float | None = None,
) -> dict[str, Any]:
    """One line of a Pareto plot: each policy (keyed by its parameter) evaluated from the same states.

    :returns: ``{"label", "params", "updates", "cost_ratio", "failures"}`` (means over episodes).
    """
    config = EnvConfig(horizon=horizon)
    line: dict[str, Any] = {"label": label, "params": [], "updates": [], "cost_ratio": [], "failures": []}
    for param, policy in policies.items():
        check_interrupt()  # a safe point between points
        result = evaluate(policy, initial_states, plant=plant, config=config, reference=False)
        costs = np.array([e.cost for e in result.episodes])
        line["params"].append(param)
        line["updates"].append(float(result.aggregate["updates_mean"]))
        line["cost_ratio"].append(float(np.mean(costs / reference_costs)))
        line["failures"].append(int(result.aggregate["failures"]))
    return line
