"""Continuous monitoring with solve_ivp event functions."""

from __future__ import annotations

import numpy as np
import pytest

from etc_gym.baselines import make_rule
from etc_gym.baselines.rules import AlwaysUpdate, NeverUpdate, TimeTriggered
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.integrator import solve_ivp_held
from etc_gym.evaluation import evaluate
from etc_gym.evaluation.continuous import evaluate_exact, simulate_exact
from etc_gym.plants import get_plant


@pytest.fixture(scope="module")
def ex1():
    return get_plant("example1")


def test_example1_paper_rule_no_failures_no_stability_violations(ex1):
    """Proposition second_new_proposition: under |e_v| >= sigma (|w| + |y|^4), sigma = 1/16, V
    decreases along every trajectory from the paper's ten starts (6 s here; the reproduction runs
    the paper's 25 s)."""
    result = evaluate_exact(make_rule("sigma_sf", ex1), "paper", plant=ex1, horizon=6.0, reference=False)
    agg = result.aggregate
    assert agg["episodes"] == 10
    assert agg["failures"] == 0
    assert agg["violations"] == 0
    assert agg["steps"] > 10 * 1900  # V compared on the 3 ms grid
    assert agg["inter_event_min"] > 0.03  # Zeno-free; the paper's MIETs is 30.3 ms over 25 s


def test_time_triggered_intervals_are_exactly_the_period(ex1):
    rec = simulate_exact(TimeTriggered(ex1, 0.0123), ex1, np.array([0.1, 0.0]), horizon=0.5)
    iv = rec.inter_event_times
    assert len(iv) == 40  # updates at 0.0123 k for k = 1..40 < 0.5 s
    np.testing.assert_allclose(iv, 0.0123, rtol=0, atol=1e-12)


def test_event_times_do_not_depend_on_sampling_grid(ex1):
    rule = make_rule("sigma_sf", ex1)
    x0 = np.array([0.0809017, 0.0587785])
    a = simulate_exact(rule, ex1, x0, horizon=1.0, sample_period=0.003)
    b = simulate_exact(rule, ex1, x0, horizon=1.0, sample_period=0.0007)
    np.testing.assert_allclose(a.event_times, b.event_times, rtol=0, atol=1e-12)
    assert b.steps > 4 * a.steps


def test_exact_events_are_zero_crossings_bracketed_by_check_instants(ex1):
    """At check instants of dt the first event comes at the first check instant at or after the
    exact crossing; with the trigger function zero at the exact event."""
    rule = make_rule("sigma_sf", ex1)
    x0 = np.array([0.1, 0.0])
    exact = simulate_exact(rule, ex1, x0, horizon=0.2)
    t1 = exact.event_times[1]
    u0 = ex1.control(x0[None, :])[0]
    x_event = solve_ivp_held(ex1, x0, u0, t1)
    assert abs(rule.trigger_function(x_event[None], x0[None], np.array([t1]))[0]) < 1e-9
    dt = 1e-4
    sampled = evaluate(rule, x0[None], plant=ex1, config=EnvConfig(horizon=0.2, dt=dt), reference=False)
    ts = sampled.records[0].event_times[1]
    assert t1 - 1e-9 <= ts <= t1 + dt + 1e-9


def test_always_is_continuous_control_and_never_holds(ex1):
    x0 = np.array([0.1, 0.0])
    rec = simulate_exact(AlwaysUpdate(ex1), ex1, x0, horizon=1.0, record_trajectory=True)
    assert list(rec.event_times) == [0.0]
    # continuous control: v' = -v + y^2 - 2 v^2 holds along the trajectory (u = -2 v)
    tr = rec.trajectory
    from scipy.integrate import solve_ivp

    ref = solve_ivp(
        lambda t, s: [-s[0] * s[1], -s[1] + s[0] ** 2 - 2 * s[1] ** 2],
        (0, 1.0),
        x0,
        rtol=1e-11,
        atol=1e-13,
        dense_output=True,
    )
    np.testing.assert_allclose(tr["state"], ref.sol(tr["time"]).T, atol=1e-8)
    never = simulate_exact(NeverUpdate(ex1), ex1, x0, horizon=1.0)
    assert list(never.event_times) == [0.0]
    np.testing.assert_allclose(never.final_state, solve_ivp_held(ex1, x0, ex1.control(x0[None])[0], 1.0), atol=1e-8)


def test_result_structure_and_reference(ex1, tmp_path):
    result = evaluate_exact(make_rule("sigma_sf", ex1), "paper", plant=ex1, horizon=0.5)
    assert result.mode == "continuous"
    assert all(0.9 < ep.cost_ratio < 1.1 for ep in result.episodes)
    result.to_json(tmp_path / "x.json")
    result.to_csv(tmp_path / "x.csv")
    assert "continuous" in result.table()


def test_learned_policy_rejected_for_continuous_monitoring(ex1):
    class Learned:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros(len(obs), dtype=int), None

    with pytest.raises(TypeError, match="declares monitoring"):
        simulate_exact(Learned(), ex1, np.array([0.1, 0.0]), horizon=0.1)
