"""Certified schedules: the search, its replay, the planner.

* The search's simulation is the environment's: a schedule replayed through
  :func:`evaluate_certified` meets the states the search predicted (same updates, no avoidable
  breach).
* The beam search against an exhaustive search of every schedule with up to three updates on a
  short horizon (where the optimum is known by enumeration).
* The certified planner never holds through an avoidable breach (hypothesis over starts).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from etc_gym.baselines import make_rule
from etc_gym.baselines.schedules import ScheduledTrigger, check_schedule, search_schedules
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.rollouts import CertifiedModel, certified_hold_limits
from etc_gym.evaluation import evaluate_certified, search_certified_schedules
from etc_gym.plants import get_plant

EX1 = get_plant("example1")
SHORT = EnvConfig(horizon=4.0, dt=0.02)  # 200 check periods: small enough to enumerate


def _replay_counts(plant, schedules, starts, config):
    result = evaluate_certified(
        ScheduledTrigger(plant, schedules, config), starts, plant=plant, config=config, reference=False
    )
    return [e.updates for e in result.episodes], result


def test_replayed_schedules_reproduce_the_search_with_no_breach():
    starts = EX1.initial_set("paper")[:3]
    config = EnvConfig(horizon=8.0)
    found = search_certified_schedules(EX1, starts, config=config, width=4, candidates=16, progress=False)
    assert found.verified
    counts, result = _replay_counts(EX1, [s.update_steps for s in found.schedules], starts, config)
    assert counts == found.updates.tolist()
    assert result.aggregate["breaches_avoidable"] == 0 and result.aggregate["failures"] == 0
    assert np.all(found.updates <= found.greedy_updates)  # greedy's schedule is the first completion
    assert found.replay.aggregate["breaches_avoidable"] == 0


def test_the_greedy_schedule_of_the_search_is_certified_and_each_hold_is_maximal():
    """The search's greedy schedule holds each time until holding would break the certificate:
    replayed, it has no avoidable breach, and delaying any of its updates by one check period
    makes one (at that check instant holding breaks V)."""
    model = CertifiedModel(EX1, SHORT)
    x0 = EX1.initial_set("paper")[1:2]
    (found,) = search_schedules(model, x0, [SHORT.resolved(EX1).max_steps], width=1, candidates=2)
    greedy = found.greedy_steps
    assert greedy.size >= 3
    counts, result = _replay_counts(EX1, [greedy], x0, SHORT)
    assert counts == [greedy.size] and result.aggregate["breaches_avoidable"] == 0
    for i in range(1, greedy.size):
        late = greedy.copy()
        late[i] += 1
        if i + 1 < greedy.size and late[i] >= late[i + 1]:
            continue
        _, delayed = _replay_counts(EX1, [late], x0, SHORT)
        assert delayed.aggregate["breaches_avoidable"] >= 1, f"update {i} of {greedy.tolist()} could wait"


@pytest.mark.parametrize("start", [0, 6, 9])
def test_beam_search_finds_the_optimum_an_exhaustive_search_finds(start):
    """Every schedule with up to two updates after t_0 (150 check periods at 20 ms), simulated
    with the model and checked with the certificate, against the beam search: the same fewest
    updates (2 or 3), below the greedy rule's (4)."""
    config = EnvConfig(horizon=3.0, dt=0.02)
    model = CertifiedModel(EX1, config)
    steps = config.resolved(EX1).max_steps
    x0 = EX1.initial_set("paper")[start : start + 1] * SCALE
    optimum = None
    for k in range(0, 3):
        schedules = [(0, *later) for later in itertools.combinations(range(1, steps), k)]
        if _certified(model, x0, schedules, steps).any():
            optimum = k + 1
            break
    assert optimum is not None, "no schedule of up to 3 updates is certified: choose another start"
    (found,) = search_schedules(model, x0, [steps], width=64, candidates=256)
    assert _certified(model, x0, [tuple(found.update_steps.tolist())], steps)[0]
    assert found.updates == optimum < found.greedy_updates


SCALE = 2.0  # farther out than the paper's starts: holds are short and the greedy rule updates often


def _certified(model, x0, schedules, steps):
    """Per schedule, whether holding between its updates keeps V from growing at every check and
    the state in the domain (all schedules simulated side by side)."""
    count = len(schedules)
    updates = np.zeros((count, steps), dtype=bool)
    for i, schedule in enumerate(schedules):
        updates[i, list(schedule)] = True
    x = np.repeat(np.asarray(x0, dtype=float), count, axis=0)
    u = model.control(x)
    ok = np.ones(count, dtype=bool)
    for k in range(steps):
        v = model.lyapunov(x)
        u = np.where(updates[:, k, None], model.control(x), u)
        x, failed = model.step(x, u)
        held = ~updates[:, k]
        ok &= ~failed & (~held | (model.lyapunov(x) <= v))
    return ok


def test_certified_hold_limit_is_the_greedy_schedule_s_first_hold():
    model = CertifiedModel(EX1)
    x0 = EX1.initial_set("paper")
    limits = certified_hold_limits(model, x0, 10_000)
    found = search_schedules(model, x0, [EnvConfig().resolved(EX1).max_steps] * len(x0), width=1, candidates=2)
    assert limits.tolist() == [int(f.greedy_steps[1]) for f in found]


@pytest.mark.parametrize(
    ("schedule", "match"),
    [
        ([0, 10, 9000], "past the horizon"),
        ([1, 10], "must start with the update at step 0"),
        ([0, 10, 10], "strictly increasing"),
        ([0.0, 1.5], "integer check instants"),
        ([], "non-empty"),
    ],
)
def test_bad_schedules_are_refused(schedule, match):
    with pytest.raises(ValueError, match=match):
        ScheduledTrigger(EX1, [schedule])
    with pytest.raises(ValueError, match=match):
        check_schedule(schedule, EnvConfig().resolved(EX1).max_steps)


@pytest.mark.parametrize(("kwargs", "match"), [({"width": 0}, "width"), ({"candidates": 1}, "candidates")])
def test_bad_search_budgets_are_refused(kwargs, match):
    model = CertifiedModel(EX1, SHORT)
    with pytest.raises(ValueError, match=match):
        search_schedules(model, EX1.initial_set("paper")[:1], [10], **kwargs)


def test_a_scheduled_trigger_needs_one_schedule_per_episode():
    trigger = ScheduledTrigger(EX1, [[0, 5]])
    with pytest.raises(ValueError, match="one schedule per episode"):
        evaluate_certified(trigger, EX1.initial_set("paper")[:2], reference=False)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    radius=st.floats(0.02, 0.3),
    angle=st.floats(0.0, 2 * np.pi),
)
def test_the_planner_never_holds_through_an_avoidable_breach(radius, angle):
    """At every check instant where updating would keep V from growing, the planner's V does not
    grow (the evaluation's count on the exact states), from starts all over Example 1's domain."""
    x0 = np.array([[radius * np.cos(angle), radius * np.sin(angle)]])
    assume(bool(EX1.in_domain(x0)[0]))
    config = EnvConfig(horizon=2.0)
    planner = make_rule("certified_planner", EX1, width=2, candidates=8, lookahead=1.0)
    result = evaluate_certified(planner, x0, config=config, reference=False, deviation=False)
    assert result.aggregate["breaches_avoidable"] == 0
    assert result.aggregate["failures"] == 0
    assert planner.planning_cost["decisions"] >= 1


def test_the_planner_needs_fewer_updates_than_the_greedy_rule_from_the_paper_s_starts():
    starts = EX1.initial_set("paper")[:2]
    config = EnvConfig(horizon=10.0)
    planner = make_rule("certified_planner", EX1)
    greedy = make_rule("greedy_certified", EX1)
    planned = evaluate_certified(planner, starts, config=config, reference=False, deviation=False)
    greedy_run = evaluate_certified(greedy, starts, config=config, reference=False, deviation=False)
    assert planned.aggregate["breaches_avoidable"] == 0
    assert planned.aggregate["updates"] < greedy_run.aggregate["updates"]


@pytest.mark.parametrize(("kwargs", "match"), [({"lookahead": 0}, "lookahead"), ({"width": 0}, "width")])
def test_bad_planner_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_rule("certified_planner", EX1, **kwargs)
