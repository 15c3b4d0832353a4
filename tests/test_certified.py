"""Certified triggers: the shield, the greedy certified rule, the dynamic rule, D, statistics."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from etc_gym.agents.train_settings import QUIET, TrainSettings
from etc_gym.baselines import DynamicSigmaSF, GreedyCertified, Shield, ShieldError, certificate, make_rule
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.integrator import integrate_held
from etc_gym.evaluation import (
    beats,
    beats_paired,
    evaluate,
    evaluate_certified,
    evaluate_exact,
    longest_certified_period,
    mean_ci,
    monitoring_kind,
    paired_difference_ci,
    separated,
)
from etc_gym.plants import get_plant
from etc_gym.plants.registry import BUILTIN_PLANTS

EX1 = get_plant("example1")
EX2 = get_plant("example2")


class RandomPolicy:
    """Update with probability ``p`` at each check, from its own seeded generator (SB3 signature)."""

    def __init__(self, p: float, seed: int) -> None:
        self.p, self.rng = p, np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        obs = np.atleast_2d(obs)
        return (self.rng.random(obs.shape[0]) < self.p).astype(np.int64), state


def _starts(plant, seed: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([plant.initial_state(rng) for _ in range(count)])


def _rk4_closed_loop(plant, x, h):
    """An RK4 step on plant.vector_field(x, plant.control(x)), written out here."""

    def field(s):
        return plant.vector_field(s, plant.control(s))

    k1 = field(x)
    k2 = field(x + 0.5 * h * k1)
    k3 = field(x + 0.5 * h * k2)
    k4 = field(x + h * k3)
    return x + h / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)


# -- the certificate's target ------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(BUILTIN_PLANTS))
def test_the_target_uses_one_rk4_step_of_the_closed_loop(name):
    """``target = V - rho (V - V(x_cont(t + dt)))`` with one RK4 step of the continuous
    controller's closed loop (written out here, numpy's functions: equal to 1e-12)."""
    plant = get_plant(name)
    x = _starts(plant, 3, 16)
    h = plant.task.dt
    cert = certificate(plant, x, x, rho=0.4)
    v = plant.lyapunov(x)
    expected = v - 0.4 * (v - plant.lyapunov(_rk4_closed_loop(plant, x, h)))
    np.testing.assert_allclose(cert["target"], expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(certificate(plant, x, x)["target"], cert["V"])  # rho = 0: V itself


# -- bad input -------------------------------------------------------------------------------------
@pytest.mark.parametrize("rho", [-0.1, 1.0, 1.5, float("nan"), "0.5", True, None])
def test_rho_outside_unit_interval(rho):
    with pytest.raises(ShieldError, match="rho"):
        Shield(make_rule("never", EX1), EX1, rho=rho)
    with pytest.raises(ValueError, match="rho"):
        make_rule("greedy_certified", EX1, rho=rho)
    with pytest.raises(ValueError, match="rho"):
        evaluate_certified(make_rule("never", EX1), "paper", rho=rho)


def test_policy_without_predict():
    with pytest.raises(ShieldError, match="predict"):
        Shield(object(), EX1)


def test_shield_for_another_plant():
    with pytest.raises(ShieldError, match="plant"):
        Shield(make_rule("never", EX2), EX1)  # a rule made for another plant
    env = gym.make("etc_gym/CenterManifoldExample2-v0")
    shield = Shield(RandomPolicy(0.5, 0), EX1)
    with pytest.raises(ShieldError, match="example2"):
        shield.check_env(env)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ShieldError, match="another plant"):
        shield.predict(obs)
    with pytest.raises(ShieldError, match="dt"):
        Shield(RandomPolicy(0.5, 0), EX2, config=EnvConfig(dt=0.003)).check_env(env)
    assert Shield(RandomPolicy(0.5, 0), EX2).check_env(env) is not None
    with pytest.raises(ValueError, match="plant"):  # the evaluator refuses a shield of another plant
        evaluate(Shield(RandomPolicy(0.5, 0), EX1), "reference", plant=EX2)


def test_check_instant_rules_refuse_continuous_monitoring():
    for rule in (
        make_rule("greedy_certified", EX1),
        make_rule("dynamic_sigma_sf", EX1),
        Shield(RandomPolicy(0, 0), EX1),
    ):
        assert rule.monitoring == "check_instants"
        with pytest.raises(TypeError, match="check instants"):
            monitoring_kind(rule)
        with pytest.raises(TypeError, match="check instants"):
            evaluate_exact(rule, "paper")


# -- the shield --------------------------------------------------------------------------------------
def _independent_avoidable_growth(plant, result, rho: float) -> int:
    """From the recorded trajectories: check periods where the control was held, V broke the
    certificate, and updating (simulated here with integrate_held) would have kept it."""
    dt = result.dt
    bad = 0
    for rec in result.records:
        traj = rec.trajectory
        x = traj["state"]
        steps = rec.steps
        events = set(np.round(np.asarray(rec.event_times[1:]) / dt).astype(int).tolist())
        x_k, x_next = x[:steps], x[1 : steps + 1]
        v_k, v_next = plant.lyapunov(x_k), plant.lyapunov(x_next)
        v_cont = plant.lyapunov(_rk4_closed_loop(plant, x_k, dt))
        v_upd = plant.lyapunov(integrate_held(plant, x_k, plant.control(x_k), dt, 1).state)
        target = v_k - rho * (v_k - v_cont)
        tol = 1e-9 * np.abs(v_k)
        held = np.array([k not in events and k > 0 for k in range(steps)])
        if rec.failed:
            held[-1] = False
        bad += int(np.count_nonzero(held & (v_next > target + tol) & (v_upd <= target - tol)))
    return bad


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    plant_name=st.sampled_from(["example1", "example2"]),
    p=st.floats(0.0, 0.3),
    seed=st.integers(0, 2**16),
    rho=st.sampled_from([0.0, 0.3, 0.9]),
    time_triggered=st.integers(0, 40),
)
@pytest.mark.slow
def test_shield_never_lets_v_grow_where_updating_keeps_it(plant_name, p, seed, rho, time_triggered):
    plant = get_plant(plant_name)
    inner = (
        make_rule("time_triggered", plant, period=time_triggered * plant.task.dt)
        if time_triggered
        else RandomPolicy(p, seed)
    )
    shield = Shield(inner, plant, rho=rho)
    config = EnvConfig(horizon=0.5)
    res = evaluate_certified(
        shield, _starts(plant, seed, 4), rho=rho, config=config, reference=False, record_trajectory=True
    )
    assert res.aggregate["breaches_avoidable"] == 0
    assert _independent_avoidable_growth(plant, res, rho) == 0
    assert res.settings["shield"]["checks"] == res.aggregate["steps"]


@pytest.mark.parametrize("plant_name", list(BUILTIN_PLANTS))
@pytest.mark.parametrize(
    ("rho", "margin", "on_unavoidable"), [(0.0, 0.0, "update"), (0.3, 0.0, "policy"), (0.1, 0.001, "update")]
)
def test_shield_decides_as_the_full_certificate_says(plant_name, rho, margin, on_unavoidable):
    """The shield's actions, masks and counters follow the certificate of the numpy oracle
    (``tests/oracle.py``) on the observations' float32 states, one observation or a batch."""
    from oracle import certificate as oracle_certificate

    plant = get_plant(plant_name)
    rng = np.random.default_rng(7)
    scale = np.abs(plant.initial_set("reference")).max(axis=0) + 1e-3
    x = rng.uniform(-1, 1, size=(400, plant.n)) * scale
    x_held = x + rng.normal(size=x.shape) * scale * rng.choice([0.0, 0.05, 0.5], size=(400, 1))
    x = x[plant.in_domain(x)]
    x_held = x_held[: len(x)]
    obs = np.concatenate([x, x_held - x, np.zeros((len(x), 4))], axis=1).astype(np.float32)
    seen = obs[:, : plant.n].astype(np.float64)
    held = seen + obs[:, plant.n : 2 * plant.n].astype(np.float64)
    proposed = rng.integers(0, 2, size=len(x))
    cert = oracle_certificate(plant, EnvConfig(), seen, held, rho, margin)
    hold_ok, update_ok = cert["hold_ok"], cert["update_ok"]
    unavoidable = ~hold_ok & ~update_ok
    need = ~hold_ok if on_unavoidable == "update" else ~hold_ok & update_ok
    expected = np.where((proposed == 0) & need, 1, proposed)
    assert 0 < np.count_nonzero(~hold_ok) < len(x)  # both branches are exercised
    batched = Shield(make_rule("never", plant), plant, rho=rho, margin=margin, on_unavoidable=on_unavoidable)
    actions, masks = batched.decide(obs, proposed)
    np.testing.assert_array_equal(actions, expected)
    np.testing.assert_array_equal(masks["unavoidable"], unavoidable)
    assert batched.forced == np.count_nonzero((proposed == 0) & need)
    assert batched.unavoidable == np.count_nonzero(unavoidable)
    # predict: one observation at a time as in a batch
    policy = make_rule("time_triggered", plant, period=3 * plant.task.dt)
    batch_actions, _ = Shield(policy, plant, rho=rho, margin=margin).predict(obs)
    one = Shield(policy, plant, rho=rho, margin=margin)
    assert [int(one.predict(o)[0]) for o in obs] == batch_actions.tolist()


def test_unshielded_never_breaks_the_certificate_avoidably():
    """The measurement can fail: "never update" breaks it where the greedy rule updated."""
    starts = EX1.initial_set("paper")[:3]
    bare = evaluate_certified(make_rule("never", EX1), starts, config=EnvConfig(horizon=2.0), reference=False)
    assert bare.aggregate["breaches_avoidable"] > 0


def test_shield_in_gym_env():
    env = gym.make("etc_gym/CenterManifoldExample1-v0", horizon=1.0)
    shield = Shield(make_rule("never", EX1), EX1).check_env(env)
    obs, _ = env.reset(options={"initial_set": "paper", "index": 3})
    done, grew = False, 0
    while not done:
        action, _ = shield.predict(obs)
        assert action.shape == ()
        obs, _, term, trunc, info = env.step(int(action))
        grew += bool(info["stability_violation"])
        done = term or trunc
    assert grew == 0 and shield.forced > 0


# -- the greedy certified rule -------------------------------------------------------------------------
def _direct_greedy_updates(y0: float, v0: float, dt: float = 0.003, horizon: float = 25.0) -> int:
    """Example 1 written out in plain floats: y' = -y v, v' = v + u + y^2 - 2 v^2, u = -2 v_held,
    V = |y| + |v - y^2|; update only where holding would make V grow over the next check period
    (decided on the float32 observation, as any policy); updates include the one at t_0."""

    def f(y, v, u):
        return -y * v, v + u + y * y - 2.0 * v * v

    def rk4(y, v, u, h):
        a1, b1 = f(y, v, u)
        a2, b2 = f(y + 0.5 * h * a1, v + 0.5 * h * b1, u)
        a3, b3 = f(y + 0.5 * h * a2, v + 0.5 * h * b2, u)
        a4, b4 = f(y + h * a3, v + h * b3, u)
        return y + h / 6.0 * (a1 + 2.0 * (a2 + a3) + a4), v + h / 6.0 * (b1 + 2.0 * (b2 + b3) + b4)

    def lyap(y, v):
        return abs(y) + abs(v - y * y)

    y, v = float(y0), float(v0)
    vh = v  # Example 1's input depends on v only
    updates = 1
    for k in range(int(math.ceil(horizon / dt - 1e-9))):
        oy, ov = float(np.float32(y)), float(np.float32(v))
        hv = ov + float(np.float32(vh - v))  # the held state as decoded: state + error
        yn, vn = rk4(oy, ov, -2.0 * hv, dt)
        if k > 0 and lyap(yn, vn) > lyap(oy, ov):
            vh = v
            updates += 1
        y, v = rk4(y, v, -2.0 * vh, dt)
    return updates


def test_greedy_update_count_example1_equals_direct_computation():
    x0 = EX1.initial_set("paper")[:5]
    direct = [_direct_greedy_updates(*s) for s in x0]
    res = evaluate(make_rule("greedy_certified", EX1), x0, reference=False, deviation=False)
    assert [ep.updates for ep in res.episodes] == direct
    assert direct == [23, 20, 19, 19, 20]  # all ten paper starts: 202 updates, 20.2 per episode
    assert res.aggregate["violations"] == 0
    assert isinstance(make_rule("greedy_certified", EX1, rho=0.5), GreedyCertified)


# -- the dynamic rule ------------------------------------------------------------------------------------
class _Recorder:
    """Pass-through policy that keeps the dynamic rule's eta at every check instant."""

    def __init__(self, rule):
        self.rule, self.plant, self.etas = rule, rule.plant, []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        actions, state = self.rule.predict(obs, state, episode_start, deterministic)
        self.etas.append(state[:, 0].copy())
        return actions, state


def _dynamic_w(plant, starts, lam, theta, horizon):
    rule = DynamicSigmaSF(plant, lam=lam, theta=theta)
    rec = _Recorder(rule)
    res = evaluate(rec, starts, config=EnvConfig(horizon=horizon), reference=False, record_trajectory=True)
    assert res.aggregate["failures"] == 0
    eta = np.array(rec.etas)  # (K, B)
    v = np.array([plant.lyapunov(r.trajectory["state"][: eta.shape[0]]) for r in res.records]).T
    return rule, res, v, eta


@settings(max_examples=6, deadline=None)
@given(log_lam=st.floats(-2, 1), log_theta=st.floats(-2.5, 0))
def test_dynamic_rule_certificate_example1(log_lam, log_theta):
    """W = V + c eta (c = m_p2 = 2) does not increase between check instants on Example 1; eta >= 0
    when theta >= theta_min."""
    rule, _, v, eta = _dynamic_w(EX1, EX1.initial_set("paper"), 10**log_lam, 10**log_theta, horizon=2.0)
    assert rule.gain == pytest.approx(2.0, rel=1e-9)
    w = v + rule.gain * eta
    dw = np.diff(w, axis=0)
    assert np.all(dw <= 1e-9 * w[:-1]), float((dw / w[:-1]).max())
    if rule.theta >= rule.theta_min:
        assert np.all(eta >= 0.0)


def test_dynamic_rule_fewer_updates_than_static_same_certificate():
    starts = EX1.initial_set("paper")[:4]
    rule, res, v, eta = _dynamic_w(EX1, starts, 0.1, 0.1, horizon=6.0)
    w = v + rule.gain * eta
    assert np.all(np.diff(w, axis=0) <= 1e-9 * w[:-1])
    static = evaluate(make_rule("sigma_sf", EX1), starts, config=EnvConfig(horizon=6.0), reference=False)
    assert res.aggregate["updates"] < static.aggregate["updates"]


def test_dynamic_rule_bad_parameters():
    for kw in ({"lam": 0.0}, {"theta": -1.0}, {"eta0": -0.1}, {"lam": float("nan")}):
        with pytest.raises(ValueError):
            make_rule("dynamic_sigma_sf", EX1, **kw)


# -- the deviation D ---------------------------------------------------------------------------------------
def test_deviation_vanishes_for_continuous_control_and_is_positive_when_holding():
    starts = EX1.initial_set("paper")[:3]
    always = make_rule("always", EX1)
    d = [
        evaluate(always, starts, config=EnvConfig(dt=dt, horizon=1.0), reference=False).aggregate["deviation_mean"]
        for dt in (3e-3, 3e-4)
    ]
    assert 0 < d[1] < d[0] / 50 and d[1] < 1e-8  # D = O(dt^2) -> 0
    never = evaluate(make_rule("never", EX1), starts, config=EnvConfig(horizon=1.0), reference=False)
    assert never.aggregate["deviation_mean"] > 1e-2
    ep = never.episodes[0]
    assert ep.breaches_avoidable is None and math.isfinite(ep.deviation)
    greedy = evaluate_certified(make_rule("greedy_certified", EX1), starts, config=EnvConfig(horizon=1.0))
    assert 0 < greedy.aggregate["deviation_mean"] < never.aggregate["deviation_mean"]
    assert greedy.aggregate["breaches_avoidable"] == 0 and greedy.aggregate["breaches_unavoidable"] == 0
    csv_keys = set(greedy.to_dict()["episodes"][0])
    assert {"deviation", "breaches_avoidable", "breaches_unavoidable"} <= csv_keys


def test_longest_certified_period_small_search():
    starts = EX1.initial_set("paper")[:2]
    found = longest_certified_period(EX1, starts, config=EnvConfig(horizon=1.0), k_max=64)
    assert found.k >= 1 and found.result is not None
    assert found.result.aggregate["breaches_avoidable"] == 0
    assert found.next_fails == (found.k < 64)
    assert all((v == 0) == (k <= found.k) for k, v in found.probes.items())


# -- statistics ----------------------------------------------------------------------------------------
def test_bootstrap_intervals_on_known_samples():
    rng = np.random.default_rng(1)
    a = rng.normal(10.0, 1.0, 40)
    ci = mean_ci(a, seed=0)
    assert ci.low < 10.0 < ci.high and ci.low < ci.mean < ci.high and ci.n == 40
    assert 0.3 < ci.high - ci.low < 1.3  # about 2 * 1.96 / sqrt(40) = 0.62
    assert mean_ci(a, seed=0) == ci  # seeded: reproducible
    assert mean_ci([3.0, 3.0, 3.0]).low == mean_ci([3.0]).high == 3.0
    assert math.isnan(mean_ci([]).mean)
    b = rng.normal(12.0, 1.0, 40)
    cb = mean_ci(b, seed=0)
    assert separated(ci, cb) and beats(ci, cb) and not beats(cb, ci)
    assert beats(cb, ci, lower_is_better=False)
    c = mean_ci(rng.normal(10.1, 1.0, 40), seed=0)
    assert not separated(ci, c) and not beats(ci, c) and not beats(c, ci)
    with pytest.raises(ValueError, match="confidence"):
        mean_ci(a, confidence=1.0)
    # paired: a shift of 0.05 on the same samples is invisible to separated() but not to the paired test
    shifted = a + 0.05 + rng.normal(0, 0.01, 40)
    assert not separated(ci, mean_ci(shifted, seed=0))
    assert beats_paired(a, shifted) and not beats_paired(shifted, a)
    d = paired_difference_ci(shifted, a)
    assert d.low < 0.05 < d.high
    with pytest.raises(ValueError, match="same length"):
        paired_difference_ci(a, a[:3])


# -- shielded training -----------------------------------------------------------------------------------
def test_shielded_vec_env_forces_updates_and_charges_them():
    from etc_gym.agents import ShieldedVecEnv
    from etc_gym.envs.sb3_adapter import make_sb3_vec_env

    update_cost = 0.5
    venv = ShieldedVecEnv(make_sb3_vec_env(EX1, 4, seed=0, update_cost=update_cost, horizon=3.0), rho=0.0)
    venv.reset()
    forced = 0
    for _ in range(300):
        obs, rewards, dones, infos = venv.step(np.zeros(4, dtype=np.int64))  # the agent never updates
        for r, info in zip(rewards, infos):
            if info["shield_forced"]:
                forced += 1
                assert r <= -update_cost  # a forced update is charged like the agent's own
    assert forced > 0 and venv.shield.forced == forced
    with pytest.raises(ShieldError, match="rho"):
        ShieldedVecEnv(make_sb3_vec_env(EX1, 2, seed=0), rho=1.0)
    with pytest.raises(ShieldError, match="etc-gym"):
        ShieldedVecEnv(_NotAnEtcEnv(), rho=0.0)


class _NotAnEtcEnv:
    num_envs = 1
    observation_space = gym.spaces.Box(-1, 1, (3,))
    action_space = gym.spaces.Discrete(2)
    render_mode = None


@pytest.mark.slow
def test_shield_rho_trains_shielded_and_loads_shielded(tmp_path):
    import torch

    from etc_gym.agents import LearnedTrigger, ShieldedTrigger, get_hyperparams, load_trigger, train_trigger

    torch.set_num_threads(1)
    with pytest.raises(ValueError, match="rho"):
        get_hyperparams("example1").with_overrides(shield_rho=1.0)
    hp = get_hyperparams("example1").with_overrides(
        total_timesteps=1024,
        n_envs=4,
        n_steps=128,
        batch_size=256,
        eval_freq=1024,
        checkpoint_freq=512,
        eval_horizon=1.0,
        n_validation_states=2,
    )
    result = train_trigger(
        EX1, out_dir=tmp_path, seed=0, settings=TrainSettings(hyperparams=hp, shield_rho=0.0), report=QUIET
    )
    assert result.hyperparams is not None and result.hyperparams.shield_rho == 0.0
    trigger = result.trigger()
    assert isinstance(trigger, ShieldedTrigger) and trigger.rho == 0.0
    assert isinstance(load_trigger(result.best_path, shield=False), LearnedTrigger)
    res = evaluate_certified(trigger, EX1.initial_set("paper")[:3], config=EnvConfig(horizon=1.0), reference=False)
    assert res.aggregate["breaches_avoidable"] == 0
