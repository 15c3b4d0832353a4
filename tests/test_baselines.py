"""The paper's triggering rules as policies: thresholds derived by hand, the SB3 interface,
bad parameters, the threshold invariant at check instants, and Zeno-like behaviour of
Remark remark_prop_3 with a large p_e."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from etc_gym.baselines import RULES, make_rule
from etc_gym.baselines.planner import HoldTrigger
from etc_gym.baselines.rules import Imp2, SigmaSF, TimeTriggered, Trig4Simple
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.evaluation import evaluate
from etc_gym.plants import get_plant

warnings.filterwarnings("ignore", message=".*not polynomial.*")


@pytest.fixture(scope="module")
def ex1():
    return get_plant("example1")


@pytest.fixture(scope="module")
def ex2():
    return get_plant("example2")


def _random_pairs(rng, count, scale):
    x = rng.uniform(-scale, scale, size=(count, 2))
    xh = x + rng.uniform(-scale / 10, scale / 10, size=(count, 2))
    return x, xh


def test_registry_lists_every_rule_of_the_issue():
    assert set(RULES) >= {  # and any rule added since (a module of baselines/ registers itself)
        "trig_4_simple",
        "sigma_sf",
        "remark_prop_3",
        "imp2",
        "trig_4",
        "time_triggered",
        "always",
        "never",
        "greedy_certified",  # the certified frontier (tests/test_certified.py)
        "dynamic_sigma_sf",
        "certified_planner",  # schedules and the planners (tests/test_schedules.py)
        "robust_planner",
        "scheduled",
    }


def test_example1_thresholds_match_hand_derivation(ex1):
    """Example 1 has M = I, h(y) = y^2, p = 3: every rule's function written out by hand."""
    rng = np.random.default_rng(0)
    x, xh = _random_pairs(rng, 200, 0.1)
    y, v = x[:, 0], x[:, 1]
    e_y, e_v = xh[:, 0] - y, xh[:, 1] - v
    w = v - y**2
    s = 1 / 16
    tau = np.zeros(200)
    expected = {
        ("sigma_sf", ()): np.abs(e_v) - s * (np.abs(w) + np.abs(y) ** 4),
        ("remark_prop_3", (("p_e", 3),)): np.abs(e_v) - s * (np.abs(w) + np.abs(y) ** 6),
        ("trig_4_simple", ()): np.hypot(e_y, e_v) - s * np.hypot(y, w),
        ("trig_4_simple", (("manifold", "v"),)): np.hypot(e_y, e_v) - s * (np.abs(y) + np.abs(v)),
    }
    for (name, params), value in expected.items():
        rule = make_rule(name, ex1, **dict(params))
        assert rule.sigma == s  # the paper's sigma by default
        np.testing.assert_allclose(rule.trigger_function(x, xh, tau), value, rtol=1e-12, atol=1e-15)


def test_sigma_bounds_on_request(ex1):
    # Example 1: P = 1, Q = 2, B2 K1 = [0, -2]: ||P B K1|| = 2.
    # trig_4_simple: lmin(Q) / (4 ||PBK1||) = 1/4; sigma_sf with s_f = 3/4: (1/4) * 2 / (2 * 2) = 1/8.
    assert make_rule("trig_4_simple", ex1, sigma="bound").sigma == pytest.approx(0.25)
    assert make_rule("sigma_sf", ex1, sigma="bound").sigma == pytest.approx(0.125)
    assert make_rule("sigma_sf", ex1, sigma=0.01).sigma == 0.01


def test_imp2_ball_radius_from_alpha1_alpha2(ex1, ex2):
    # Example 1: P = 1 -> alpha_1(r) = r, alpha_2(r) = sqrt(2) r, so r_1 = r_s / sqrt(2).
    assert make_rule("imp2", ex1, r_s=0.01).ball_radius == pytest.approx(0.01 / math.sqrt(2))
    # Example 2: independent P from A_K = [[0, 1], [-1, -1]], Q = I.
    a_k = np.array([[0.0, 1.0], [-1.0, -1.0]])
    # A^T P + P A = -I, P symmetric: solve the 3 linear equations by hand.
    p11, p12, p22 = np.linalg.solve(np.array([[0, -2, 0], [1, -1, -1], [0, 2, -2]]), np.array([-1, 0, -1]))
    p = np.array([[p11, p12], [p12, p22]])
    np.testing.assert_allclose(a_k.T @ p + p @ a_k, -np.eye(2), atol=1e-12)
    eig = np.linalg.eigvalsh(p)
    expected = min(1, math.sqrt(eig[0])) * 0.02 / (math.sqrt(2) * max(1, math.sqrt(eig[1])))
    assert make_rule("imp2", ex2, r_s=0.02).ball_radius == pytest.approx(expected)


def test_imp2_never_triggers_inside_its_ball(ex1):
    rule = make_rule("imp2", ex1, r_s=0.1)
    x = np.array([[0.01, 0.0]])
    assert rule.trigger_function(x, x + 0.05, np.zeros(1))[0] < 0  # big error, but inside S_2
    x = np.array([[0.1, 0.01]])
    assert rule.trigger_function(x, x + 0.05, np.zeros(1))[0] >= 0


def test_sigma_sf_v_variant_dead_zone(ex1):
    rule = make_rule("sigma_sf", ex1, manifold="v", dead_zone_radius=0.05)
    x = np.array([[0.04, 0.01], [0.08, 0.01]])
    g = rule.trigger_function(x, x + np.array([0.0, 0.05]), np.zeros(2))
    assert g[0] < 0 <= g[1]
    with pytest.warns(RuntimeWarning, match="S_4"):
        computed = make_rule("sigma_sf", ex1, manifold="v")
    assert computed.dead_zone_radius > 0


@pytest.mark.parametrize(
    "name, params, match",
    [
        ("nope", {}, "unknown triggering rule"),
        ("sigma_sf", {"sigma": -0.1}, "sigma must be a positive"),
        ("sigma_sf", {"sigma": "biggest"}, "sigma must be"),
        ("sigma_sf", {"manifold": "approximate", "order": 1}, r"order \(of h\^a\) must be an integer of at least 2"),
        ("sigma_sf", {"manifold": "guess"}, "manifold must be one of"),
        ("remark_prop_3", {"p_e": 0.5}, r"p_e \(Remark remark_prop_3\) must be a finite number of at least 1"),
        ("imp2", {"r_s": 0.0}, r"r_s \(radius of the ultimate bound\) must be a positive finite number"),
        ("time_triggered", {"period": -1.0}, r"period \[s\] must be a positive finite number"),
        ("time_triggered", {}, "bad parameters"),
        ("always", {"sigma": 0.1}, "bad parameters"),
        ("trig_4", {"sigma": 1.5}, r"\(0, 1\)"),
        ("trig_4", {"sigma": "bound"}, "no computed sigma bound"),
    ],
)
def test_bad_parameters_raise_clear_errors(ex1, name, params, match):
    with pytest.raises(ValueError, match=match):
        make_rule(name, ex1, **params)


def test_exact_manifold_unavailable_for_example2(ex2):
    with pytest.raises(ValueError, match="no known exact center manifold"):
        make_rule("sigma_sf", ex2, manifold="exact")
    assert make_rule("sigma_sf", ex2).manifold_knowledge == "approximate"


@pytest.mark.slow
def test_predict_single_and_batch_agree_and_reject_bad_shapes(ex1):
    core = EventTriggeredCore(ex1)
    rng = np.random.default_rng(1)
    x, xh = _random_pairs(rng, 64, 0.1)
    obs = core.codec.encode(x, xh, rng.uniform(0, 0.1, 64))
    params = {"time_triggered": {"period": 0.05}, "scheduled": {"schedules": [[0, 3]] * 64}}
    for name in RULES:
        rule = make_rule(name, ex1, **params.get(name, {}))
        batch, state = rule.predict(obs)
        # eta, the hold's countdown, the schedule's step
        stateful = name in ("dynamic_sigma_sf", "scheduled") or isinstance(rule, HoldTrigger)
        assert batch.shape == (64,) and (state is None) == (not stateful)
        assert set(np.unique(batch)) <= {0, 1}
        singles = [rule.predict(o)[0] for o in obs]
        assert all(np.shape(a) == () for a in singles)
        np.testing.assert_array_equal(batch, singles)
    rule = make_rule("sigma_sf", ex1)
    for bad in (np.zeros(5), np.zeros((2, 3, 8)), np.zeros((4, 7))):
        with pytest.raises(ValueError, match="observation .* must have shape"):
            rule.predict(bad)


def test_predict_uses_trigger_function_on_decoded_observation(ex1):
    core = EventTriggeredCore(ex1)
    rng = np.random.default_rng(2)
    x, xh = _random_pairs(rng, 500, 0.1)
    rule = make_rule("sigma_sf", ex1)
    obs = core.codec.encode(x, xh, np.zeros(500))
    g = rule.trigger_function(x, xh, np.zeros(500))
    clear = np.abs(g) > 1e-6  # away from float32 rounding of the observation
    np.testing.assert_array_equal(rule.predict(obs)[0][clear], (g >= 0)[clear])


def test_sb3_evaluate_policy_accepts_a_rule():
    from stable_baselines3.common.evaluation import evaluate_policy

    from etc_gym.envs.etc_env import EventTriggeredEnv

    env = EventTriggeredEnv(plant="example1", horizon=0.3)
    rule = make_rule("sigma_sf", get_plant("example1"))
    rewards, lengths = evaluate_policy(rule, env, n_eval_episodes=2, warn=False, return_episode_rewards=True)
    assert lengths == [100, 100]  # 0.3 s at 3 ms, no failure
    assert all(np.isfinite(rewards))


@pytest.mark.parametrize(
    "name, params",
    [("sigma_sf", {}), ("trig_4_simple", {}), ("remark_prop_3", {"p_e": 2}), ("imp2", {"r_s": 1e-3})],
)
def test_threshold_rules_keep_error_within_threshold_plus_one_step_drift(ex1, name, params):
    """At every check instant k: |e|_k <= sigma thr_{k-1} + |c(x_k) - c(x_{k-1})| with c the rule's error
    coordinates (v for e_v, (y; v) for e): the rule resets e when it reaches the threshold."""
    rule = make_rule(name, ex1, **params)
    starts = ex1.initial_set("paper")[:4]
    result = evaluate(rule, starts, plant=ex1, config=EnvConfig(horizon=1.5), reference=False, record_trajectory=True)
    uses_full_error = isinstance(rule, (Trig4Simple, Imp2))
    for rec in result.records:
        tr = rec.trajectory
        x, xh = tr["state"][:-1], tr["held_state"][:-1]
        m = rule.error_measure(x, xh)
        thr = rule.threshold(x)
        coords = x if uses_full_error else x[:, 1:]  # M = I for Example 1
        drift = np.linalg.norm(np.diff(coords, axis=0), axis=-1)
        assert np.all(m[1:] <= np.maximum(thr[:-1], 0) * (1 + 1e-5) + drift + 1e-9)
        # and the rule did hold between events: most instants are below threshold
        assert np.mean(m < thr) > 0.5


def test_remark_prop_3_with_large_p_e_is_zeno_like_but_sigma_sf_is_not(ex1):
    """As p_e grows the rule tends to |e_v| >= sigma |w|.  Once the trajectory is near the manifold
    (after about 6 s from (0.1, 0)), |w| decays faster than e_v, whose drift along the manifold
    does not vanish, so events come at every check instant; with p_e = 1 the |y|^4 term keeps the
    inter-event times near sigma / 2 (docs/paper_notes.md)."""
    start = get_plant("example1").initial_set("paper")[:1]
    zeno = evaluate(
        make_rule("remark_prop_3", ex1, p_e=40), start, plant=ex1, config=EnvConfig(horizon=10.0), reference=False
    )
    paper = evaluate(make_rule("sigma_sf", ex1), start, plant=ex1, config=EnvConfig(horizon=10.0), reference=False)
    assert zeno.aggregate["zeno_episodes"] == 1
    assert zeno.aggregate["zeno_run_max"] >= 100
    assert zeno.aggregate["inter_event_min"] == pytest.approx(zeno.dt)
    assert paper.aggregate["zeno_episodes"] == 0
    assert paper.aggregate["inter_event_min"] > 5 * paper.dt


def test_time_triggered_rule_has_exact_period_in_env(ex1):
    period = 0.012  # 4 check periods of 3 ms
    rule = TimeTriggered(ex1, period)
    result = evaluate(rule, "paper", plant=ex1, config=EnvConfig(horizon=0.6), reference=False)
    for rec in result.records:
        np.testing.assert_allclose(rec.inter_event_times, period, rtol=0, atol=1e-12)


def test_sigma_sf_class_default_is_paper_rule(ex1):
    rule = SigmaSF(ex1)
    assert rule.exponent == ex1.reduced_exponent + 1 == 4
