"""What a trigger's decisions cost: seconds per decision, measured in an evaluation.

:func:`decision_cost` runs a trigger from given starts through :func:`etc_gym.evaluation.evaluate`
and times its calls.  A *decision* is what the trigger decides on its own:

* a hold trigger (:class:`~etc_gym.baselines.planner.HoldTrigger`: the planners, the learned
  event-level trigger) decides once per update, in ``choose_holds``: the planner's search, or the
  learned trigger's features and network (and its refinement).  Its shield also runs at every
  check instant (the certificate's test on the observed state); that is timed apart, per check.
* any other trigger decides at every check instant (``predict``).

Triggers compared side by side should be measured in one run (the machine's load changes): the
figures are wall-clock seconds on the machine at hand, meant as ratios.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from etc_gym.baselines.planner import HoldTrigger
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation.runner import evaluate
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = ["DecisionCost", "decision_cost"]


@dataclass(frozen=True)
class DecisionCost:
    """Seconds a trigger spent deciding in one evaluation.

    :param decisions: its own decisions (a hold trigger: holds chosen; else: check instants per episode, summed).
    :param decision_seconds: seconds in them (``choose_holds``; else ``predict``).
    :param checks: check instants of all episodes; :param trigger_seconds: all seconds in ``predict``
        (a hold trigger's shield at every check and its decisions).
    :param updates: control updates of all episodes.
    """

    decisions: int
    decision_seconds: float
    checks: int
    trigger_seconds: float
    updates: int

    @property
    def seconds_per_decision(self) -> float:
        """The mean seconds of one decision (NaN without decisions)."""
        return self.decision_seconds / self.decisions if self.decisions else float("nan")

    @property
    def shield_seconds_per_check(self) -> float:
        """A hold trigger's seconds per check instant outside its decisions (the shield's test), else 0."""
        return max(0.0, self.trigger_seconds - self.decision_seconds) / self.checks if self.checks else float("nan")

    @property
    def seconds_per_update(self) -> float:
        """All of the trigger's seconds over the episodes' updates (what one update costs in all)."""
        return self.trigger_seconds / self.updates if self.updates else float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {
            **asdict(self),
            "seconds_per_decision": self.seconds_per_decision,
            "shield_seconds_per_check": self.shield_seconds_per_check,
            "seconds_per_update": self.seconds_per_update,
        }


def _timed(function: Callable[..., Any], clock: list[float], count: list[int], rows_of: Callable[..., int]) -> Any:
    def timed(*args: Any, **kwargs: Any) -> Any:
        began = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            clock[0] += time.perf_counter() - began
            count[0] += rows_of(*args, **kwargs)

    return timed


def _rows(observation: Any, *_: Any, **__: Any) -> int:
    arr = np.asarray(observation)
    return 1 if arr.ndim == 1 else int(arr.shape[0])


def decision_cost(
    trigger: Trigger,
    initial_states: np.ndarray,
    *,
    plant: Plant | None = None,
    config: EnvConfig | None = None,
    one_at_a_time: bool = True,
) -> DecisionCost:
    """Time ``trigger``'s decisions over episodes from ``initial_states`` (see the module docstring).

    :param one_at_a_time: run the episodes one by one (a decision for one episode at a time, as a
        deployed trigger makes it); False runs them in lockstep (batched decisions).
    """
    states = np.atleast_2d(np.asarray(initial_states, dtype=float))
    hold = isinstance(trigger, HoldTrigger)
    predict_clock, predict_rows = [0.0], [0]
    choose_clock, choose_rows = [0.0], [0]
    saved = {name: trigger.__dict__.get(name) for name in ("predict", "choose_holds")}
    trigger.predict = _timed(trigger.predict, predict_clock, predict_rows, _rows)  # type: ignore[method-assign]
    if hold:
        trigger.choose_holds = _timed(trigger.choose_holds, choose_clock, choose_rows, _rows)  # type: ignore[attr-defined]
    updates = 0
    try:
        batches = [states[i : i + 1] for i in range(len(states))] if one_at_a_time else [states]
        for batch in batches:
            result = evaluate(trigger, batch, plant=plant, config=config, reference=False, deviation=False)
            updates += int(sum(e.updates for e in result.episodes))
    finally:
        for name, value in saved.items():
            if value is None:
                trigger.__dict__.pop(name, None)
            else:
                trigger.__dict__[name] = value
    if hold:
        return DecisionCost(choose_rows[0], choose_clock[0], predict_rows[0], predict_clock[0], updates)
    return DecisionCost(predict_rows[0], predict_clock[0], predict_rows[0], predict_clock[0], updates)
