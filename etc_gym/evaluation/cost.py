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
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from etc_gym.baselines.planner import HoldTrigger
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation.runner import evaluate
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = ["DecisionCost", "DecisionClock", "counting_decisions", "decision_cost"]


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


class DecisionClock:
    """Counters :func:`counting_decisions` fills: rows and seconds in ``predict`` and (a hold
    trigger) in ``choose_holds``."""

    def __init__(self, hold: bool) -> None:
        self.hold = hold
        self.predict_seconds = 0.0
        self.predict_rows = 0
        self.choose_seconds = 0.0
        self.choose_rows = 0

    def cost(self, updates: int) -> DecisionCost:
        """The counts as a :class:`DecisionCost` (``updates``: the episodes' control updates)."""
        if self.hold:
            return DecisionCost(self.choose_rows, self.choose_seconds, self.predict_rows, self.predict_seconds, updates)
        return DecisionCost(self.predict_rows, self.predict_seconds, self.predict_rows, self.predict_seconds, updates)


def _rows(observation: Any) -> int:
    arr = np.asarray(observation)
    return 1 if arr.ndim == 1 else int(arr.shape[0])


@contextmanager
def counting_decisions(trigger: Trigger) -> Iterator[DecisionClock]:
    """Time ``trigger``'s ``predict`` (and, a hold trigger, ``choose_holds``) while the block runs:
    the methods are wrapped on the instance and restored after (see the module docstring)."""
    clock = DecisionClock(isinstance(trigger, HoldTrigger))
    saved = {name: trigger.__dict__.get(name) for name in ("predict", "choose_holds")}
    predict, choose = trigger.predict, getattr(trigger, "choose_holds", None)

    def timed_predict(observation: Any, *args: Any, **kwargs: Any) -> Any:
        began = time.perf_counter()
        try:
            return predict(observation, *args, **kwargs)
        finally:
            clock.predict_seconds += time.perf_counter() - began
            clock.predict_rows += _rows(observation)

    def timed_choose(observation: Any, *args: Any, **kwargs: Any) -> Any:
        began = time.perf_counter()
        try:
            return choose(observation, *args, **kwargs)  # type: ignore[misc]
        finally:
            clock.choose_seconds += time.perf_counter() - began
            clock.choose_rows += _rows(observation)

    trigger.predict = timed_predict  # type: ignore[method-assign]
    if clock.hold:
        trigger.choose_holds = timed_choose  # type: ignore[attr-defined]
    try:
        yield clock
    finally:
        for name, value in saved.items():
            if value is None:
                trigger.__dict__.pop(name, None)
            else:
                trigger.__dict__[name] = value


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
    updates = 0
    with counting_decisions(trigger) as clock:
        batches = [states[i : i + 1] for i in range(len(states))] if one_at_a_time else [states]
        for batch in batches:
            result = evaluate(trigger, batch, plant=plant, config=config, reference=False, deviation=False)
            updates += int(sum(e.updates for e in result.episodes))
    return clock.cost(updates)
