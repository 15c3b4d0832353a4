"""The evaluator: metrics on a hand-built record, exact periods through the env, batched against
single evaluation, initial-state forms, files, and errors."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from etc_gym.baselines import make_rule
from etc_gym.baselines.rules import AlwaysUpdate, NeverUpdate, TimeTriggered
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation import EpisodeRecord, aggregate_metrics, episode_metrics, evaluate, resolve_initial_states
from etc_gym.plants import get_plant


@pytest.fixture(scope="module")
def ex1():
    return get_plant("example1")


def _hand_record() -> EpisodeRecord:
    # updates at 0, 10, 20, 30, 60, 70, 80, 90, 100 ms; check period 10 ms; 20 steps of 10 ms.
    return EpisodeRecord(
        initial_state=np.array([0.1, 0.0]),
        event_times=np.array([0.0, 0.01, 0.02, 0.03, 0.06, 0.07, 0.08, 0.09, 0.10]),
        floor_period=0.01,
        duration=0.2,
        steps=20,
        violations=3,
        failed=False,
        cost=0.5,
        final_state=np.array([0.3, 0.4]),
    )


def test_metrics_on_a_hand_built_record():
    m = episode_metrics(_hand_record(), index=7, reference_cost=0.25, zeno_min_run=4)
    # intervals: 10, 10, 10, 30, 10, 10, 10, 10 ms
    assert m.index == 7
    assert m.updates == 9
    assert m.updates_per_second == pytest.approx(9 / 0.2)
    assert m.inter_event_count == 8
    assert m.inter_event_min == pytest.approx(0.01)
    assert m.inter_event_mean == pytest.approx(0.10 / 8)
    assert m.inter_event_median == pytest.approx(0.01)
    assert m.inter_event_max == pytest.approx(0.03)
    assert m.zeno_run == 4  # the last four intervals are at the check period
    assert m.zeno_like
    assert not episode_metrics(_hand_record(), zeno_min_run=5).zeno_like
    assert m.violations == 3 and m.violation_rate == pytest.approx(3 / 20)
    assert m.cost_ratio == pytest.approx(2.0)
    assert m.final_norm == pytest.approx(0.5)
    assert math.isnan(episode_metrics(_hand_record()).cost_ratio)


def test_aggregate_pools_intervals_and_counts():
    a, b = _hand_record(), _hand_record()
    b.event_times = np.array([0.0, 0.05])
    b.failed = True
    b.violations = 1
    eps = [episode_metrics(a, 0), episode_metrics(b, 1)]
    agg = aggregate_metrics([a, b], eps)
    assert agg["episodes"] == 2 and agg["failures"] == 1 and agg["failure_rate"] == 0.5
    assert agg["updates"] == 11
    assert agg["inter_event_count"] == 9
    assert agg["inter_event_mean"] == pytest.approx((0.10 + 0.05) / 9)
    assert agg["violations"] == 4 and agg["violation_rate"] == pytest.approx(4 / 40)
    hist = agg["histogram"]
    assert sum(hist["counts"]) == 9
    assert [sum(c) for c in hist["per_episode"]] == [8, 1]


def test_time_triggered_run_through_env_counts_by_hand(ex1):
    """dt = 3 ms, period 12 ms, horizon 0.3 s: 100 check instants, updates at steps 4, 8, ..., 96
    plus the initial one = 25 updates, every interval exactly 12 ms."""
    result = evaluate(TimeTriggered(ex1, 0.012), "paper", plant=ex1, config=EnvConfig(horizon=0.3, dt=0.003))
    for ep, rec in zip(result.episodes, result.records):
        assert ep.steps == 100
        assert ep.updates == 25
        np.testing.assert_allclose(rec.inter_event_times, 0.012, rtol=0, atol=1e-12)
        assert ep.zeno_run == 0 and not ep.failed
    assert result.aggregate["updates"] == 250


def test_always_and_never(ex1):
    always = evaluate(AlwaysUpdate(ex1), "paper", plant=ex1, config=EnvConfig(horizon=0.3))
    for ep in always.episodes:
        assert ep.updates == 100  # one per check instant (the one at t_0 is the initial update)
        assert ep.cost_ratio == pytest.approx(1.0)
        assert ep.inter_event_min == pytest.approx(0.003) and ep.zeno_run == 99
    never = evaluate(NeverUpdate(ex1), "paper", plant=ex1, config=EnvConfig(horizon=0.3))
    assert all(ep.updates == 1 and ep.inter_event_count == 0 for ep in never.episodes)


def test_batched_and_single_evaluation_agree(ex1):
    rule = make_rule("sigma_sf", ex1)
    starts = ex1.initial_set("paper")[:3]
    batched = evaluate(rule, starts, plant=ex1, config=EnvConfig(horizon=1.0))
    for i, x0 in enumerate(starts):
        single = evaluate(rule, x0[None, :], plant=ex1, config=EnvConfig(horizon=1.0))
        np.testing.assert_allclose(single.records[0].event_times, batched.records[i].event_times, atol=1e-12)
        a, b = single.episodes[0], batched.episodes[i]
        assert a.updates == b.updates and a.violations == b.violations and a.failed == b.failed
        assert a.cost == pytest.approx(b.cost, rel=1e-9)
        assert a.cost_ratio == pytest.approx(b.cost_ratio, rel=1e-9)
        assert a.final_norm == pytest.approx(b.final_norm, rel=1e-9)


class _LearnedLike:
    """A policy that is not one of ours: SB3-style predict returning (B, 1) actions, with state."""

    def __init__(self):
        self.calls = []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls.append((observation.shape, None if episode_start is None else episode_start.copy()))
        b = observation.shape[0]
        state = np.zeros((1, b, 4)) if state is None else state
        assert state.shape[1] == b
        return np.ones((b, 1), dtype=np.int64), state


def test_any_sb3_like_policy_and_episodes_ending_at_different_times(ex1):
    policy = _LearnedLike()
    starts = np.array([[0.1, 0.0], [0.05, 0.05]])
    result = evaluate(policy, starts, plant=ex1, config=EnvConfig(horizon=0.06), reference=False)
    assert policy.calls[0][1].all() and not policy.calls[1][1].any()
    assert all(shape == (2, 8) for shape, _ in policy.calls)
    assert result.policy == {"policy": "_LearnedLike"}
    # Never updating: the open-loop v-dynamics (v' = v + u + ...) drive the first two starts out of
    # S_1 at different times, the third lasts the horizon; the batch shrinks as episodes end and
    # each episode matches its own single run.
    starts = np.array([[0.4, 0.16], [0.05, 0.05], [0.1, 0.0]])
    result = evaluate(NeverUpdate(ex1), starts, plant=ex1, config=EnvConfig(horizon=3.0), reference=False)
    durations = [ep.duration for ep in result.episodes]
    assert len(set(durations)) == 3
    assert [ep.failed for ep in result.episodes] == [True, True, False]
    for i, x0 in enumerate(starts):
        single = evaluate(
            NeverUpdate(ex1), x0[None], plant=ex1, config=EnvConfig(horizon=3.0), reference=False
        ).episodes[0]
        assert single.duration == durations[i] and single.cost == pytest.approx(result.episodes[i].cost, rel=1e-12)


def test_initial_state_forms(ex1):
    paper = resolve_initial_states(ex1, "paper")
    assert paper.shape == (10, 2)
    a = resolve_initial_states(ex1, 5, seed=3)
    np.testing.assert_array_equal(a, resolve_initial_states(ex1, 5, seed=3))
    assert not np.array_equal(a, resolve_initial_states(ex1, 5, seed=4))
    with pytest.raises(ValueError, match="unknown initial set"):
        resolve_initial_states(ex1, "nope")
    with pytest.raises(ValueError, match="must be an"):
        resolve_initial_states(ex1, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="must be positive"):
        resolve_initial_states(ex1, 0)
    with pytest.raises(ValueError, match="outside the domain"):
        evaluate(NeverUpdate(ex1), np.array([[0.9, 0.0]]), plant=ex1, config=EnvConfig(horizon=0.1))


def test_bad_actions_and_policy(ex1):
    class Bad:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.full(obs.shape[0], 2), None

    with pytest.raises(ValueError, match="actions must be 0"):
        evaluate(Bad(), "paper", plant=ex1, config=EnvConfig(horizon=0.1))
    with pytest.raises(TypeError, match="predict"):
        evaluate(object(), "paper", plant=ex1, config=EnvConfig(horizon=0.1))
    with pytest.raises(ValueError, match="acts on plant"):  # a rule of Example 1 on Example 2
        evaluate(NeverUpdate(ex1), "paper", plant=get_plant("example2"), config=EnvConfig(horizon=0.1))
    with pytest.raises(ValueError, match="say which plant"):  # a policy with no plant of its own
        evaluate(Bad(), "paper", config=EnvConfig(horizon=0.1))
    with pytest.raises(ValueError, match="unknown environment setting"):
        EnvConfig.from_kwargs({"plant": "example1"})


def test_table_json_csv(ex1, tmp_path):
    result = evaluate(make_rule("sigma_sf", ex1), "paper", plant=ex1, config=EnvConfig(horizon=0.5))
    text = result.table()
    assert "IET min [ms]" in text and text.count("\n") == 12
    path = result.to_json(tmp_path / "sub" / "r.json")
    data = json.loads(path.read_text())
    assert data["aggregate"]["updates"] == result.aggregate["updates"]
    assert len(data["episodes"]) == 10 and len(data["event_times"]) == 10
    rows = list(csv.reader((tmp_path / "r.csv").open() if False else result.to_csv(tmp_path / "r.csv").open()))
    assert len(rows) == 12 and rows[-1][4] == "all"
    assert not [p for p in tmp_path.rglob("*.tmp")]


@pytest.mark.parametrize("rule", ["time_triggered", "sigma_sf", "never"])
def test_hold_error_is_the_sum_of_squared_held_errors_at_check_instants(ex1, rule):
    """``hold_error`` = sum_k |x(t_i) - x(t_k)|^2 dt over the check instants after the first,
    recomputed here from the recorded trajectory (the held state before each decision is the
    state of the last update); it is the quantity the env's ``error_cost`` prices."""
    params = {"period": 0.03} if rule == "time_triggered" else {}
    starts = ex1.initial_set("paper")[:3]
    config = EnvConfig(horizon=1.0)
    result = evaluate(make_rule(rule, ex1, **params), starts, config=config, reference=False, record_trajectory=True)
    dt = config.resolved(ex1).dt
    for record, episode in zip(result.records, result.episodes):
        tr = record.trajectory
        state, held = tr["state"], tr["held_state"].copy()
        # the recorded held state is the one before each decision; after the last decision it is
        # x(t_last) if that decision updated, else the one before it
        last = state.shape[0] - 2
        updated_last = np.any(np.isclose(record.event_times, last * dt, rtol=0, atol=dt / 2))
        held[-1] = state[last] if updated_last else held[last]
        expected = float(np.sum((held[1:] - state[1:]) ** 2)) * dt
        assert episode.hold_error == pytest.approx(expected, rel=1e-9)
        assert expected > 0.0
    assert result.aggregate["hold_error_mean"] == pytest.approx(np.mean([e.hold_error for e in result.episodes]))
