"""Scenarios: disturbances, measurement noise, model mismatch, delays and lost updates."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import etc_gym  # noqa: F401 - registers the ids
from etc_gym.envs import EnvConfig, EventTriggeredCore
from etc_gym.envs.integrator import integrate_held
from etc_gym.envs.registration import ID_FAMILIES
from etc_gym.envs.scenario import Scenario, named_scenario
from etc_gym.plants import get_plant
from etc_gym.plants.registry import BUILTIN_PLANTS

EX1 = "etc_gym/CenterManifoldExample1-v0"
MIP = "etc_gym/MobileInvertedPendulum-v0"

SCENARIOS = {
    "disturbed": dict(disturbance="piecewise_constant", disturbance_amplitude=0.05, disturbance_rate=20.0),
    "band_limited": dict(disturbance="band_limited", disturbance_amplitude=0.05, disturbance_rate=5.0),
    "noisy": dict(noise_std=1e-3),
    "delayed": dict(delay=0.0015, substeps=2),
    "lossy": dict(loss_probability=0.5),
    "everything": dict(
        disturbance="piecewise_constant", disturbance_amplitude=0.02, noise_std=1e-3, loss_probability=0.3
    ),
}


def _rollout(make, steps: int = 120, seed: int = 5):
    """Observations, rewards, flags and infos of ``steps`` random actions (autoreset included)."""
    env = make()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(rng.integers(0, 2, size=3))
        out += [obs, reward, term, trunc, info.get("disturbance"), info.get("lost")]
    return out


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_vector_env_equals_sync_vector_env_bit_for_bit(name):
    kwargs = {**SCENARIOS[name], "horizon": 0.15}
    native = _rollout(lambda: gym.make_vec(EX1, num_envs=3, vectorization_mode="vector_entry_point", **kwargs))
    sync = _rollout(lambda: gym.vector.SyncVectorEnv([lambda: gym.make(EX1, **kwargs) for _ in range(3)]))
    for a, b in zip(native, sync):
        if a is None or b is None:
            continue
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _single(kwargs, seed=2, steps=60, actions=None):
    env = gym.make(EX1, **kwargs)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [obs]
    for k in range(steps):
        action = int(rng.integers(2)) if actions is None else actions[k]
        obs, reward, *_ = env.step(action)
        trace += [obs, reward]
    return np.array([np.atleast_1d(t) for t in trace], dtype=object)


def test_zero_magnitudes_equal_the_nominal_env_exactly():
    nominal = _single({})
    zero = _single(
        dict(disturbance="band_limited", disturbance_amplitude=0.0, noise_std=0.0, loss_probability=0.0, delay=0.0)
    )
    for a, b in zip(nominal, zero):
        np.testing.assert_array_equal(a, b)
    core = EventTriggeredCore(get_plant("example1"), EnvConfig.from_kwargs({"disturbance_amplitude": 0.0}))
    assert core.nominal


def test_the_same_seed_gives_the_same_realisation_and_another_seed_another():
    kwargs = SCENARIOS["everything"]
    a, b, c = _single(kwargs, seed=3), _single(kwargs, seed=3), _single(kwargs, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_mismatch_changes_the_plant_and_not_the_controller():
    mip = get_plant("mip")
    core = EventTriggeredCore(mip, EnvConfig(scenario=Scenario(mismatch={"b1": 1.3, "b5": 0.8})))
    x = mip.initial_set("paper_circle")[:4] + np.array([0, 0, 0.01, 0, 0, 0])  # tilted a little
    u = mip.control(x)
    assert core.plant is mip  # the controller, the rules and the theory: the nominal model
    np.testing.assert_array_equal(core.plant.control(x), core.true_plant.control(x))
    assert not np.allclose(core.true_plant.vector_field(x, u), mip.vector_field(x, u))
    assert core.true_plant.spec.parameters["b1"] == pytest.approx(1.3 * mip.spec.parameters["b1"])
    nominal = EventTriggeredCore(mip, EnvConfig())
    a, b = nominal.initial_batch(x), core.initial_batch(x)
    for _ in range(50):
        nominal.step(a, np.ones(4, dtype=np.int64))
        core.step(b, np.ones(4, dtype=np.int64))
    assert np.max(np.abs(a.state - b.state)) > 1e-6


def test_a_mismatch_the_nominal_controller_cannot_stabilise_is_still_simulated():
    """The MIP's named mismatch (+10 %): A_K of the true plant is not Hurwitz (its own analysis
    would refuse it), yet the env integrates it; the theory stays the nominal model's."""
    import pickle

    import sympy as sp

    from etc_gym.plants.errors import NotHurwitzError

    mip = get_plant("mip")
    scenario = named_scenario("mismatched", mip)
    perturbed = mip.spec.with_parameters(scenario.mismatch)
    with pytest.raises(NotHurwitzError):
        type(mip)(perturbed, mip.task, mip.manifold_order)
    core = EventTriggeredCore(mip, EnvConfig(scenario=scenario))
    true = core.true_plant
    x = mip.initial_set("paper")[:1]
    u = mip.control(x)
    f = sp.lambdify([*perturbed.states, *perturbed.inputs], list(perturbed.vector_field), "math")
    np.testing.assert_allclose(true.vector_field(x, u)[0], f(*x[0], *u[0]), rtol=1e-12, atol=1e-15)
    assert not np.allclose(true.vector_field(x, u), mip.vector_field(x, u))
    np.testing.assert_array_equal(true.analysis.P, mip.analysis.P)  # the nominal theory
    np.testing.assert_array_equal(true.lyapunov(x), mip.lyapunov(x))
    again = pickle.loads(pickle.dumps(true))
    np.testing.assert_array_equal(again.vector_field(x, u), true.vector_field(x, u))
    env = gym.make(MIP, scenario="mismatched")
    env.reset(seed=0)
    for _ in range(20):
        obs, *_ = env.step(1)
    assert np.all(np.isfinite(obs))


def test_a_delayed_update_applies_the_old_states_control():
    """delay = dt: the update requested at t_1 acts over [t_2, t_3] with K(x(t_1))."""
    plant = get_plant("example1")
    dt = plant.task.dt
    core = EventTriggeredCore(plant, EnvConfig(scenario=Scenario(delay=dt)))
    x0 = plant.initial_set("paper")[:1]
    batch = core.initial_batch(x0)
    u0 = batch.held_input.copy()
    core.step(batch, np.array([0]))
    x1 = batch.state.copy()
    core.step(batch, np.array([1]))  # requested at t_1, not yet applied
    np.testing.assert_array_equal(batch.state, integrate_held(plant, x1, u0, dt, 1).state)
    x2 = batch.state.copy()
    core.step(batch, np.array([0]))
    np.testing.assert_array_equal(batch.state, integrate_held(plant, x2, plant.control(x1), dt, 1).state)


def test_a_lost_update_keeps_the_held_input():
    plant = get_plant("example1")
    core = EventTriggeredCore(plant, EnvConfig(scenario=Scenario(loss_probability=1.0)))
    batch = core.initial_batch(plant.initial_set("paper")[:3], [np.random.default_rng(i) for i in range(3)])
    held_input, held_state = batch.held_input.copy(), batch.held_state.copy()
    for _ in range(5):
        out = core.step(batch, np.ones(3, dtype=np.int64))
        assert out.info["lost"].all() and out.info["updated"].all()
        assert np.all(out.reward <= -core.config.update_cost)  # still charged: it was sent
    np.testing.assert_array_equal(batch.held_input, held_input)
    np.testing.assert_array_equal(batch.held_state, held_state)


def test_noise_reaches_the_observation_and_the_controller_not_the_true_state():
    env = gym.make(EX1, noise_std=1e-3)
    obs, _ = env.reset(seed=0)
    core, batch = env.unwrapped.core, env.unwrapped._batch
    x = env.unwrapped.state
    assert not np.allclose(obs[:2], x, atol=1e-6)  # the observation carries the measured state
    np.testing.assert_array_equal(batch.held_input, get_plant("example1").control(batch.measured))
    _, _, _, _, info = env.step(1)
    np.testing.assert_array_equal(info["state"], env.unwrapped.state)  # the true state is in info
    assert core.scenario.noisy


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"disturbance_amplitude": -0.1}, "disturbance_amplitude must be a non-negative"),
        ({"loss_probability": 1.5}, r"loss_probability must be a probability in \[0, 1\]"),
        ({"noise_std": -1.0}, "noise_std must be a non-negative"),
        ({"disturbance": "wind"}, "disturbance must be one of"),
        ({"delay": 0.001}, "delay must be a non-negative multiple of the integration step"),
        ({"delay": 0.006}, "at most dt"),
        ({"mismatch": {"gravity": 1.1}}, r"has no parameter\(s\) \['gravity'\]; its parameters: \['a_g', 'b'"),
        ({"scenario": "windy"}, "unknown scenario 'windy'; named scenarios"),
        ({"scenario": {"amplitude": 1}}, r"unknown scenario field\(s\) \['amplitude'\]"),
    ],
)
def test_bad_scenarios_give_clear_errors(kwargs, message):
    env_id = MIP if "mismatch" in kwargs else EX1
    with pytest.raises(ValueError, match=message):
        gym.make(env_id, **kwargs)


@pytest.mark.parametrize("name", ["nominal", "disturbed", "noisy", "delayed", "lossy"])
def test_named_scenarios_run_on_every_plant(name):
    for plant_name in BUILTIN_PLANTS:
        plant = get_plant(plant_name)
        scenario = named_scenario(name, plant)
        env = gym.make(f"etc_gym:{ID_FAMILIES['paper'].env_id(plant_name)}", horizon=0.05, scenario=name)
        env.reset(seed=0)
        for _ in range(5):
            env.step(1)
        assert env.unwrapped.core.scenario == scenario
    with pytest.raises(ValueError, match="declares no parameters"):
        named_scenario("mismatched", get_plant("example1"))
    assert named_scenario("mismatched", get_plant("mip")).mismatch["b1"] == 1.1


def test_the_ultimate_bound_is_the_largest_norm_of_the_last_quarter():
    from etc_gym.baselines import make_rule
    from etc_gym.evaluation import evaluate

    rule = make_rule("sigma_sf", get_plant("example1"))
    result = evaluate(rule, "paper", config=EnvConfig(horizon=2.0), record_trajectory=True, reference=False)
    late_from = int(np.ceil(0.75 * round(2.0 / 0.003)))
    for ep, rec in zip(result.episodes, result.records):
        states = rec.trajectory["state"][late_from:]  # check instants k >= late_from (row k: x(t_k))
        assert ep.ultimate_bound == pytest.approx(np.max(np.linalg.norm(states, axis=-1)), rel=1e-12)


def test_the_deviation_under_a_disturbance_is_measured_against_the_disturbed_continuous_controller():
    """Always-update differs from the continuous controller under the same disturbance only by the
    zero-order hold (D tiny); never-update does not follow it at all."""
    from etc_gym.baselines import make_rule
    from etc_gym.evaluation.scenarios import evaluate_scenarios

    plant = get_plant("example1")
    disturbed = Scenario("disturbed", "piecewise_constant", 0.05, 2.0)
    config = EnvConfig(horizon=2.0)
    always = evaluate_scenarios(make_rule("always", plant), ["nominal", disturbed], "paper", config=config)
    never = evaluate_scenarios(make_rule("never", plant), ["nominal", disturbed], "paper", config=config)
    assert always[1].scenario == "disturbed" and always[1].deviation.mean < 1e-5
    assert never[1].deviation.mean > 100 * always[1].deviation.mean


def test_the_disturbance_realisation_does_not_depend_on_the_actions():
    """Two policies from the same seed see the same disturbance sequence (separate streams)."""
    plant = get_plant("example1")
    core = EventTriggeredCore(
        plant, EnvConfig(scenario=Scenario(disturbance="band_limited", disturbance_amplitude=0.1, loss_probability=0.5))
    )
    seqs = []
    for pattern in (np.ones(3, dtype=np.int64), np.zeros(3, dtype=np.int64)):
        batch = core.initial_batch(plant.initial_set("paper")[:3], [np.random.default_rng(i) for i in range(3)])
        seqs.append(np.array([core.step(batch, pattern).info["disturbance"] for _ in range(20)]))
    np.testing.assert_array_equal(seqs[0], seqs[1])
    assert np.std(seqs[0]) > 0
