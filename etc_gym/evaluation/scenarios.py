"""Evaluation by scenario: one trigger under a list of scenarios, its degradation against nominal.

:func:`evaluate_scenarios` runs :func:`etc_gym.evaluation.runner.evaluate` once per scenario (an
:class:`~etc_gym.envs.scenario.Scenario` or the name of a named one) from the same starts and with
the same seed, so every trigger evaluated with that seed meets the same disturbance and noise
realisation.  Per scenario: updates, ``D`` (against the continuous controller under the same
disturbance, on the integrated plant), ``J``, avoidable and unavoidable breaches of the
certificate (``rho``), failures and the empirical ultimate bound (largest ``|x|`` over the last
quarter of the horizon); means with 95 % bootstrap intervals over the starts, and the ratio of
each mean to the nominal scenario's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.scenario import Scenario, as_scenario
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.evaluation.runner import evaluate, policy_plant, reset_policy_counters
from etc_gym.evaluation.statistics import Interval, mean_ci
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = ["ScenarioRow", "evaluate_scenarios", "format_scenario_table"]


@dataclass
class ScenarioRow:
    """One trigger under one scenario (means and 95 % intervals over the starts)."""

    scenario: str
    updates: Interval
    deviation: Interval
    cost: Interval
    ultimate_bound: Interval
    breaches_avoidable: int
    breaches_unavoidable: int
    failures: int
    episodes: int
    result: EvaluationResult


def _interval(values: Sequence[float], seed: int) -> Interval:
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return Interval(math.nan, math.nan, math.nan, 0)
    return mean_ci(finite, seed=seed)


def evaluate_scenarios(
    policy: Trigger,
    scenarios: Sequence[Scenario | str],
    initial_states: np.ndarray | str | int = "reference",
    *,
    plant: Plant | None = None,
    config: EnvConfig | None = None,
    seed: int = 0,
    rho: float = 0.0,
) -> list[ScenarioRow]:
    """``policy`` under each scenario (the first should be the nominal one, the reference of the ratios).

    :raises ValueError: for an unknown scenario name or a bad scenario.
    """
    plant = policy_plant(policy, plant)
    config = EnvConfig() if config is None else config
    rows = []
    for item in scenarios:
        scenario = as_scenario(item, plant)
        reset_policy_counters(policy)
        result = evaluate(
            policy,
            initial_states,
            plant=plant,
            config=replace(config, scenario=scenario),
            seed=seed,
            reference=False,
            deviation=True,
            certificate_rho=rho,
        )
        eps = result.episodes
        agg = result.aggregate
        rows.append(
            ScenarioRow(
                scenario=scenario.name,
                updates=_interval([e.updates for e in eps], seed),
                deviation=_interval([e.deviation for e in eps], seed),
                cost=_interval([e.cost for e in eps], seed),
                ultimate_bound=_interval([e.ultimate_bound for e in eps], seed),
                breaches_avoidable=int(agg.get("breaches_avoidable") or 0),
                breaches_unavoidable=int(agg.get("breaches_unavoidable") or 0),
                failures=int(agg["failures"]),
                episodes=len(eps),
                result=result,
            )
        )
    return rows


def _cell(interval: Interval, nominal: Interval, spec: str) -> str:
    if not math.isfinite(interval.mean):
        return "-"
    text = f"{interval.mean:{spec}} [{interval.low:{spec}}, {interval.high:{spec}}]"
    if nominal is not interval and math.isfinite(nominal.mean) and nominal.mean > 0:
        text += f" x{interval.mean / nominal.mean:.2g}"
    return text


def format_scenario_table(trigger: str, rows: Sequence[ScenarioRow]) -> list[str]:
    """Lines of a table for one trigger: each scenario, with ``xR`` the ratio to the first row's mean."""
    base = rows[0]
    out = []
    for row in rows:
        cells: list[Any] = [
            trigger,
            row.scenario,
            _cell(row.updates, base.updates, ".1f"),
            _cell(row.deviation, base.deviation, ".2g"),
            _cell(row.cost, base.cost, ".3g"),
            _cell(row.ultimate_bound, base.ultimate_bound, ".2g"),
            f"{row.breaches_avoidable} / {row.breaches_unavoidable}",
            f"{row.failures}/{row.episodes}",
        ]
        out.append("| " + " | ".join(str(c) for c in cells) + " |")
    return out
