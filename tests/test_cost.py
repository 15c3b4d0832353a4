"""The cost per decision: what is counted as a decision, and that the trigger is left as it was."""

from __future__ import annotations

import numpy as np

from etc_gym.baselines import make_rule
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation import evaluate
from etc_gym.evaluation.cost import counting_decisions, decision_cost
from etc_gym.plants import get_plant

EX1 = get_plant("example1")
CONFIG = EnvConfig(horizon=1.5)
STARTS = EX1.initial_set("paper")[:2]


def test_a_hold_trigger_decides_once_per_update_and_any_other_at_every_check():
    steps = round(1.5 / EX1.task.dt)
    planner = make_rule("certified_planner", EX1, config=CONFIG)
    cost = decision_cost(planner, STARTS, plant=EX1, config=CONFIG)
    own = evaluate(make_rule("certified_planner", EX1, config=CONFIG), STARTS, config=CONFIG, reference=False)
    assert cost.updates == sum(e.updates for e in own.episodes)
    assert cost.decisions == cost.updates  # one hold chosen at every update (none re-planned here)
    assert cost.checks == steps * len(STARTS)
    assert 0 < cost.decision_seconds <= cost.trigger_seconds
    greedy = decision_cost(make_rule("greedy_certified", EX1), STARTS, plant=EX1, config=CONFIG)
    assert greedy.decisions == greedy.checks == steps * len(STARTS)


def test_counting_leaves_the_trigger_as_it_was():
    planner = make_rule("certified_planner", EX1, config=CONFIG)
    before = dict(planner.__dict__)
    with counting_decisions(planner) as clock:
        assert "predict" in planner.__dict__ and "choose_holds" in planner.__dict__
        evaluate(planner, STARTS[:1], config=CONFIG, reference=False, deviation=False)
    assert clock.choose_rows >= 1 and clock.predict_rows == round(1.5 / EX1.task.dt)
    assert set(planner.__dict__) == set(before)
    assert np.isnan(clock.cost(0).seconds_per_update)
