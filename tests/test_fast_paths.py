"""The fast paths give the reference paths' values bit for bit, on every plant and a user plant.

* The single env's float step (:meth:`EventTriggeredCore.step_one`) against the batched step on
  arrays (``B = 3``, numpy's array loops), step for step: observation bytes, reward, episode end
  and info (compared by ``repr``: every bit of every float, ``-0.0`` included).
* The float forms of numpy functions (:func:`etc_gym.plants.codegen.scalar_function`) against
  numpy, bit for bit.

Which code evaluates a transcendental function depends on the machine (numpy's SIMD loops or
libm, :data:`etc_gym.plants.codegen.FUNCTION_CHOICES`).  The MIP and the user plant that call
``arctanh`` run every test under each outcome, forced: ``@libm`` (every function libm's),
``@numpy`` (every function numpy's) and ``@svml`` (numpy's ``arctanh``, libm's ``sin`` and ``cos``:
a CPU with AVX-512), whichever the probe chooses on this machine.

The batched reference is the numpy step: this file builds its cores with ``ETC_GYM_JIT=0``
(:func:`numpy_step`) and the JIT's tests below switch it on themselves, against numpy cores.
"""

from __future__ import annotations

import functools
import math
import pickle

import numpy as np
import pytest
import sympy as sp

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import DRAW_BLOCK_STEPS, EventTriggeredCore, ScenarioStreams, scalar_info
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.scenario import Scenario
from etc_gym.plants import define_plant, get_plant
from etc_gym.plants.codegen import _MATH_EQUIVALENTS, forced_function_choice, scalar_function
from etc_gym.plants.numeric import Plant


def _user_plant():
    y, z, u = sp.symbols("y z u")
    return define_plant(
        "fast_path_textbook",
        states=[y, z],
        inputs=[u],
        vector_field=[y * z, z + u - y**2],
        gains=[[0, -2]],
        domain=0.5,
        manifold_order=6,
        dt=0.05,
        horizon=5.0,
    )


def _user_plant_with_arctanh():
    """A user plant whose vector field calls arctanh on a state (taken out of the JIT's loop) and
    on an expression with another call (left in it, as a libm call)."""
    y, z, u = sp.symbols("y z u")
    return define_plant(
        "fast_path_arctanh",
        states=[y, z],
        inputs=[u],
        vector_field=[y * z, z + u - y**2 + sp.Rational(1, 100) * sp.atanh(z) + sp.atanh(sp.sin(y * z) / 2) / 1000],
        gains=[[0, -2]],
        domain=0.5,
        manifold_order=4,
        dt=0.05,
        horizon=5.0,
    )


@pytest.fixture(autouse=True)
def numpy_step(monkeypatch):
    """The batched step is numpy's, the reference (the JIT runs by default where numba is installed)."""
    monkeypatch.setenv("ETC_GYM_JIT", "0")


CHOICES = {"libm": "libm", "numpy": "numpy", "svml": {"numpy.arctanh": "numpy"}}
MIP = [f"mip@{choice}" for choice in CHOICES]
USER_ARCTANH = [f"user_arctanh@{choice}" for choice in CHOICES]
PLANTS = ["example1", "example2", *MIP, "user"]


def _split(name):
    """``("mip", "numpy")`` for ``"mip@numpy"``; ``(name, None)`` for a plant without a forced choice."""
    base, _, choice = name.partition("@")
    return base, (choice or None)


def _plant(name):
    """The plant of a test id, built under its forced function choice (``mip@numpy``)."""
    base, choice = _split(name)
    with forced_function_choice(CHOICES[choice] if choice else "probe"):
        if base == "user_arctanh":
            return _user_plant_with_arctanh()
        if base == "user":
            return _user_plant()
        plant = get_plant(base)
        return Plant(plant.spec, plant.task) if choice else plant


def _staged(name):
    """Whether the JIT builds the plant's staged step (numpy's ufuncs between the compiled passes;
    it runs with one substep per check period, more run the single loop with libm's values)."""
    base, choice = _split(name)
    return choice in ("numpy", "svml") and base in ("mip", "user_arctanh")


def _compare_runs(plant, kwargs, x0, actions):
    """Step the single env (float path) and row 0 of a batched core (array path) side by side."""
    single = EventTriggeredEnv(plant, **kwargs)
    obs, _ = single.reset(seed=0, options={"initial_state": x0})
    core = EventTriggeredCore(plant, EnvConfig.from_kwargs(dict(kwargs)))
    rngs = [np.random.default_rng(s) for s in (0, 1, 2)]  # row 0: the single env's stream (seed 0)
    batch = core.initial_batch(np.repeat(np.asarray(x0, dtype=float)[None, :], 3, axis=0), rngs)
    assert obs.tobytes() == core.observe(batch)[0].tobytes()
    ended_at = None
    for k, action in enumerate(actions):
        obs, reward, terminated, truncated, info = single.step(int(action))
        out = core.step(batch, np.full(3, action, dtype=np.int64))
        assert obs.dtype == np.float32 and obs.tobytes() == out.observation[0].tobytes(), f"step {k}"
        assert repr(reward) == repr(float(out.reward[0])), f"step {k}"
        assert (terminated, truncated) == (bool(out.terminated[0]), bool(out.truncated[0]))
        assert repr(info) == repr(scalar_info(out.info)), f"step {k}"
        assert single.state.tobytes() == batch.state[0].tobytes()
        if terminated or truncated:
            ended_at = k
            break
    return single, ended_at


@pytest.mark.parametrize("name", PLANTS)
def test_single_env_float_step_equals_the_batched_array_step(name):
    plant = _plant(name)
    rng = np.random.default_rng(1)
    x0 = plant.initial_set("reference")[0]
    actions = (rng.random(400) < 0.3).astype(np.int64)
    _compare_runs(plant, {"horizon": 400 * plant.task.dt}, x0, actions)  # ends truncated at the last step


SCENARIOS = {
    "disturbed": dict(disturbance="piecewise_constant", disturbance_amplitude=0.05, disturbance_rate=40.0),
    "band_limited": dict(disturbance="band_limited", disturbance_amplitude=0.05, disturbance_rate=5.0),
    "noisy": dict(noise_std=1e-3),
    "delayed": dict(delay=0.001, substeps=3),
    "lossy": dict(loss_probability=0.5),
    "everything": dict(
        disturbance="piecewise_constant",
        disturbance_amplitude=0.02,
        noise_std=1e-3,
        loss_probability=0.3,
        delay=0.001,
        substeps=3,
    ),
}


@pytest.mark.parametrize(
    "name, scenario",
    [(name, scenario) for name in ("example1", *MIP) for scenario in (*SCENARIOS, "named_disturbed", "named_noisy")]
    + [(name, "mismatched") for name in MIP],  # Example 1 declares no parameters
)
def test_single_env_float_step_under_scenarios_equals_the_batched_step(name, scenario):
    plant = _plant(name)
    kwargs = SCENARIOS.get(scenario) or {"scenario": scenario.removeprefix("named_")}
    if scenario == "mismatched":
        kwargs = {"mismatch": {"b1": 1.3, "b5": 0.8}, "noise_std": 1e-4}
    kwargs = {**kwargs, "horizon": 300 * plant.task.dt}
    if "delay" in kwargs:
        kwargs["delay"] = plant.task.dt / 3  # one of the 3 substeps
    actions = (np.random.default_rng(3).random(300) < 0.4).astype(np.int64)
    _compare_runs(plant, kwargs, plant.initial_set("reference")[-1], actions)


@pytest.mark.parametrize("name", PLANTS)
def test_float_step_with_substeps_and_settings_equals_the_batched_step(name):
    plant = _plant(name)
    kwargs = {"substeps": 3, "update_cost": 0.3, "state_cost": 2.5, "failure_penalty": 0.0, "horizon": 1.0}
    rng = np.random.default_rng(2)
    x0 = plant.initial_set("reference")[-1]
    _compare_runs(plant, kwargs, x0, (rng.random(200) < 0.5).astype(np.int64))


def test_the_float_path_runs_inside_the_domain(monkeypatch):
    """Inside the domain the single env never falls back to the batched step."""
    env = EventTriggeredEnv("mip")
    env.reset(seed=3)

    def refuse(*args, **kwargs):
        raise AssertionError("the single env fell back to the batched step")

    monkeypatch.setattr(env.core, "step", refuse)
    for k in range(300):
        env.step(int(k % 4 == 0))


def test_leaving_the_domain_falls_back_to_the_batched_step_with_the_same_values():
    plant = get_plant("example1")
    _, ended_at = _compare_runs(plant, {}, np.array([0.39, 0.15]), np.zeros(3000, dtype=np.int64))
    assert ended_at is not None  # the held input let the state leave S_1: the batched step ended it


@pytest.mark.parametrize("name", ["example2", *MIP])
def test_batched_route_of_step_one_equals_its_float_route(name, monkeypatch):
    """Every step through the fallback (batch of one) gives what the float route gives."""
    plant = _plant(name)
    fast, slow = EventTriggeredEnv(plant, horizon=0.5), EventTriggeredEnv(plant, horizon=0.5)
    fast.reset(seed=4)
    slow.reset(seed=4)
    monkeypatch.setattr(slow.core, "_step_floats", lambda episode, action: None)
    for k in range(250):
        a, b = fast.step(int(k % 3 == 0)), slow.step(int(k % 3 == 0))
        assert a[0].tobytes() == b[0].tobytes() and repr(a[1:]) == repr(b[1:]), f"step {k}"
        if a[2] or a[3]:
            break


@pytest.mark.parametrize("fqn", sorted(_MATH_EQUIVALENTS))
def test_float_forms_of_numpy_functions_equal_numpy_bit_for_bit(fqn):
    fn = getattr(np, fqn.split(".")[1])
    _, low, high = _MATH_EQUIVALENTS[fqn]
    sample = np.random.default_rng(7).uniform(low, high, 20000)
    scalar = scalar_function(fqn)
    values = np.array([scalar(v) for v in sample.tolist()])
    assert values.tobytes() == fn(sample).tobytes()
    assert all(type(v) is float for v in map(scalar, sample[:5].tolist()))


def test_sqrt_on_floats_is_math_sqrt():
    assert scalar_function("numpy.sqrt") is math.sqrt


@pytest.mark.parametrize("name", [*MIP, *USER_ARCTANH])
def test_float_kernels_give_numpy_s_nan_and_inf_where_libm_raises(name):
    """Outside arctanh's domain (|x| >= 1), at inf and where a division by zero raises on floats,
    every float kernel returns what the array path returns (NaN, inf), bit for bit, and raises
    nothing; the forced choice is the plant's."""
    plant = _plant(name)
    base, choice = _split(name)
    forced = CHOICES[choice]
    want = {
        fqn: (forced if isinstance(forced, str) else forced.get(fqn, "libm")) for fqn in plant.kernels.function_choice
    }
    assert plant.kernels.function_choice == want and "numpy.arctanh" in want
    kernels, n = plant.kernels, plant.n
    rows = []
    for edge in (1.0, -1.0, 1.5, math.inf, math.nan):
        for i in range(min(n, 2)):
            row = [0.1] * n
            row[i] = edge
            rows.append(row)
    x = np.array(rows)
    u = np.zeros((len(rows), plant.m))
    h = plant.task.dt
    cases = [
        (kernels.vector_field, (x, u), ()),
        (kernels.rk4, (x, u), (h,)),
        (kernels.substep, (x, u), (h,)),
        (kernels.closed_loop_rk4, (x,), (h,)),
        (kernels.lyapunov_now_and_held, (x, x), (h,)),
        (kernels.lyapunov_updated, (x,), (h,)),
    ]
    raised = 0
    with np.errstate(all="ignore"):
        for kernel, arrays, scalars in cases:
            batched = np.asarray(kernel.rows(arrays, scalars), dtype=float)
            for r in range(len(rows)):
                args = [v for a in arrays for v in a[r].tolist()]
                try:
                    kernel.raw_scalar_fn(*args, *scalars)
                except (ArithmeticError, ValueError):
                    raised += 1
                one, want_row = np.array(kernel.scalar_fn(*args, *scalars), dtype=float), batched[:, r]
                assert repr(one.tolist()) == repr(want_row.tolist()), (kernel.name, rows[r])  # NaN's sign aside
    assert raised > 0 if choice != "numpy" else True  # libm's arctanh raises there: the guard was needed


def _reference_scenario_run(core, seeds, x0, actions_seq):
    """The scenario draws as each episode takes them from its own streams, one call at a time."""
    sc, plant, dt = core.scenario, core.plant, core.dt
    n, m, amplitude = plant.n, plant.m, sc.disturbance_amplitude
    streams = [ScenarioStreams.from_generator(np.random.default_rng(s)) for s in seeds]
    noise = [[s.noise.standard_normal(n) for s in streams]] if sc.noisy else []
    disturbance = np.zeros((len(seeds), m))
    disturbances, losses = [], []
    for k, actions in enumerate(actions_seq):
        out = disturbance.copy()
        for i, stream in enumerate(streams):
            if not sc.disturbed:
                continue
            if sc.disturbance == "piecewise_constant":
                if k == 0 or stream.disturbance.random() < 1.0 - np.exp(-sc.disturbance_rate * dt):
                    out[i] = stream.disturbance.uniform(-amplitude, amplitude, size=m)
            else:
                a = np.exp(-2.0 * np.pi * sc.disturbance_rate * dt)
                xi = stream.disturbance.standard_normal(m)
                out[i] = amplitude * xi if k == 0 else a * out[i] + np.sqrt(1.0 - a * a) * amplitude * xi
        disturbance = out
        disturbances.append(out)
        lost = np.zeros(len(seeds), dtype=bool)
        if sc.loss_probability > 0:
            for i in np.flatnonzero(actions).tolist():
                lost[i] = streams[i].loss.random() < sc.loss_probability
        losses.append(lost)
        if sc.noisy:
            noise.append([s.noise.standard_normal(n) for s in streams])
    return disturbances, losses, noise


@pytest.mark.parametrize(
    "scenario",
    [
        {"disturbance": "piecewise_constant", "disturbance_amplitude": 0.05, "disturbance_rate": 60.0},
        {"disturbance": "band_limited", "disturbance_amplitude": 0.05, "disturbance_rate": 5.0},
        {"noise_std": [1e-3, 2e-3]},
        {"loss_probability": 0.4, "noise_std": 1e-3, "disturbance": "band_limited", "disturbance_amplitude": 0.01},
    ],
)
def test_buffered_scenario_draws_are_each_episodes_own_draws_in_order(scenario):
    """Drawing blocks ahead per episode (vectorised steps) gives the numbers of one call at a time."""
    plant = get_plant("example1")
    core = EventTriggeredCore(plant, EnvConfig(scenario=Scenario(**scenario)))
    seeds = [3, 1, 4, 1, 5]
    x0 = np.repeat(plant.initial_set("reference")[:1], len(seeds), axis=0)
    actions_seq = (np.random.default_rng(0).random((3 * DRAW_BLOCK_STEPS, len(seeds))) < 0.5).astype(np.int64)
    disturbances, losses, noise = _reference_scenario_run(core, seeds, x0, actions_seq)
    batch = core.initial_batch(x0, [np.random.default_rng(s) for s in seeds])
    if core.scenario.noisy:
        assert batch.measured.tobytes() == (batch.state + np.array(noise[0]) * core._noise).tobytes()
    for k, actions in enumerate(actions_seq):
        out = core.step(batch, actions)
        assert out.info["disturbance"].tobytes() == disturbances[k].tobytes(), f"step {k}"
        np.testing.assert_array_equal(out.info["lost"], losses[k])
        if core.scenario.noisy:
            assert batch.measured.tobytes() == (batch.state + np.array(noise[k + 1]) * core._noise).tobytes()


# -- the JIT (etc_gym/envs/jit.py; the default where numba is installed; skipped without numba) ------
BIT_EXACT_UNDER_JIT = {"example1", "example2", "user", "mip@libm", "user_arctanh@libm"}  # numba's libm is the kernels'
# (with a numpy function, the MIP's step is staged with one substep: numpy's values, bit for bit there too)


def _batch_copy(batch):
    from etc_gym.envs.core import BatchState

    return BatchState(**{name: np.array(getattr(batch, name)) for name in batch.row_fields()})


@pytest.mark.parametrize("name", [*PLANTS, *USER_ARCTANH])
@pytest.mark.parametrize("substeps", [1, 2])  # 1: the MIP's numpy functions from numpy between passes (_staged_step)
def test_jit_step_equals_the_numpy_step(name, substeps, monkeypatch):
    pytest.importorskip("numba")
    plant = _plant(name)
    numpy_core = EventTriggeredCore(plant, EnvConfig(substeps=substeps, horizon=100.0))
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    jit_core = EventTriggeredCore(plant, EnvConfig(substeps=substeps, horizon=100.0))
    assert jit_core.jit_threads == 1 and numpy_core.jit_threads == 0
    x0 = plant.initial_set("reference")
    edge = np.where(np.isfinite(plant.domain_high), plant.domain_high, plant.observation_bound)
    x0 = np.concatenate([x0, 0.98 * edge[None, :]])  # a row near the edge of the domain: it leaves it
    x0 = np.clip(x0, plant.domain_low * 0.99, plant.domain_high * 0.99)
    reference = numpy_core.initial_batch(x0)
    rng = np.random.default_rng(5)
    exact = name in BIT_EXACT_UNDER_JIT or (_split(name)[0] == "mip" and substeps == 1)
    failed_rows = 0
    for k in range(200):
        actions = (rng.random(reference.state.shape[0]) < 0.3).astype(np.int64)
        batch = _batch_copy(reference)  # the same inputs every step: no drift between the two
        want = numpy_core.step(reference, actions)
        got = jit_core.step(batch, actions)
        assert jit_core._jit_staged == _staged(name) and numpy_core._jit is None  # compiled at the first step
        for field in ("state", "held_state", "held_input", "time", "last_event_time", "steps"):
            a, b = getattr(reference, field), getattr(batch, field)
            if exact:
                assert np.asarray(a).tobytes() == np.ascontiguousarray(b).tobytes(), (k, field)
            else:
                np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-300, err_msg=f"{k} {field}")
        for key, value in want.info.items():
            other = got.info[key]
            if isinstance(value, dict):
                for term in value:
                    np.testing.assert_allclose(other[term], value[term], rtol=0 if exact else 1e-12)
            elif exact:
                np.testing.assert_array_equal(other, value, err_msg=f"{k} {key}")
            else:
                np.testing.assert_allclose(other, value, rtol=1e-12, err_msg=f"{k} {key}")
        if exact:
            assert want.observation.tobytes() == got.observation.tobytes()
        else:  # float32 observations: equal up to one float32 rounding of a value 1e-12 off
            np.testing.assert_allclose(got.observation, want.observation, rtol=2e-7, atol=1e-30)
        np.testing.assert_array_equal(got.terminated, want.terminated)
        np.testing.assert_array_equal(got.truncated, want.truncated)
        failed_rows += int(want.terminated.sum())
        if want.terminated.any():  # go on with the episodes that did not end
            reference.select(~want.terminated)
            if reference.state.shape[0] < 2:
                break
    assert failed_rows >= 1  # the failure path of the compiled loop was compared too


@pytest.mark.slow
@pytest.mark.parametrize("name", PLANTS)
def test_threaded_jit_step_gives_the_serial_jit_bits(name, monkeypatch):
    """ETC_GYM_JIT_THREADS=2 splits the episodes over threads; each episode's arithmetic is the same."""
    numba = pytest.importorskip("numba")
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")
    plant = _plant(name)
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    serial = EventTriggeredCore(plant, EnvConfig(horizon=100.0))
    monkeypatch.setenv("ETC_GYM_JIT_THREADS", "2")
    threaded = EventTriggeredCore(plant, EnvConfig(horizon=100.0))
    assert (serial.jit_threads, threaded.jit_threads) == (1, 2)
    rng = np.random.default_rng(3)
    x0 = plant.initial_set("reference")[rng.integers(0, len(plant.initial_set("reference")), 300)]
    a, b = serial.initial_batch(x0), threaded.initial_batch(x0)
    for k in range(50):
        actions = (rng.random(x0.shape[0]) < 0.4).astype(np.int64)
        want, got = serial.step(a, actions), threaded.step(b, actions)
        assert serial._jit is not threaded._jit  # the prange loop
        assert want.observation.tobytes() == got.observation.tobytes(), k
        assert want.reward.tobytes() == got.reward.tobytes(), k
        for field in ("state", "held_state", "held_input", "time", "last_event_time", "steps"):
            assert getattr(a, field).tobytes() == getattr(b, field).tobytes(), (k, field)


@pytest.mark.parametrize("name", PLANTS)
def test_jit_shield_predicts_and_decides_as_the_numpy_shield(name, monkeypatch):
    """Under ETC_GYM_JIT=1 the shield's batched V predictions come from the compiled loops: numpy's
    values (bit for bit where the plant has no SVML function), and the same actions and counters."""
    pytest.importorskip("numba")
    from etc_gym.baselines.certified import Shield, _lyapunov_now_and_held
    from etc_gym.envs.jit import shield_predictions

    plant = _plant(name)
    dt = plant.task.dt
    rng = np.random.default_rng(12)
    scale = np.abs(plant.initial_set("reference")).max(axis=0) + 1e-3
    x = rng.uniform(-1, 1, size=(400, plant.n)) * scale * rng.choice([1.0, 4.0], size=(400, 1))
    x_held = x + rng.normal(size=x.shape) * scale * rng.choice([0.0, 0.05, 0.5], size=(400, 1))
    now_and_held, updated = shield_predictions(plant)
    got = np.empty(400), np.empty(400), np.empty(400)
    with np.errstate(all="ignore"):
        now_and_held(x, x_held, dt, got[0], got[1])
        updated(x, dt, got[2])
        want = (*_lyapunov_now_and_held(plant, x, x_held, dt), plant.kernels.lyapunov_updated.rows((x,), (dt,))[0])
    exact = name in BIT_EXACT_UNDER_JIT or _split(name)[0] == "mip"  # staged where numpy's functions are used
    for a, b in zip(got, want):
        if exact:
            assert a.tobytes() == np.asarray(b, dtype=float).tobytes()
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12)

    class Holds:
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            return np.zeros(np.shape(observation)[0], dtype=np.int64), state

    obs = np.concatenate([x, x_held - x, np.zeros((400, 4))], axis=1).astype(np.float32)
    monkeypatch.setenv("ETC_GYM_JIT", "0")
    numpy_shield = Shield(Holds(), plant)
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    jit_shield = Shield(Holds(), plant)
    assert jit_shield._jit and not numpy_shield._jit
    want_actions, got_actions = numpy_shield.predict(obs)[0], jit_shield.predict(obs)[0]
    assert 0 < np.count_nonzero(want_actions) < 400  # some holds pass, some are forced
    np.testing.assert_array_equal(got_actions, want_actions)
    assert jit_shield.counters == numpy_shield.counters
    # one held state for every state: broadcast as numpy broadcasts it
    proposed = np.zeros(400, dtype=np.int64)
    want_decided = numpy_shield.decide(x, x_held[:1], proposed)
    got_decided = jit_shield.decide(x, x_held[:1], proposed)
    np.testing.assert_array_equal(got_decided[0], want_decided[0])
    for key, mask in want_decided[1].items():
        np.testing.assert_array_equal(got_decided[1][key], mask, err_msg=key)


def _shield_states(plant, rng, count):
    """Observations of ``count`` states (half of them far out, where no action keeps the
    certificate) and held states near them or not."""
    scale = np.abs(plant.initial_set("reference")).max(axis=0) + 1e-3
    x = rng.uniform(-1, 1, size=(count, plant.n)) * scale * rng.choice([1.0, 4.0], size=(count, 1))
    x_held = x + rng.normal(size=x.shape) * scale * rng.choice([0.0, 0.05, 0.5], size=(count, 1))
    return np.concatenate([x, x_held - x, np.zeros((count, 4))], axis=1).astype(np.float32)


class _Replay:
    """A policy that proposes the actions ``proposed`` in turn (one per observation)."""

    def __init__(self, proposed, dim):
        self.proposed, self.dim, self.at = proposed, dim, 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        k = np.asarray(observation).reshape(-1, self.dim).shape[0]
        out = self.proposed[self.at : self.at + k]
        self.at += k
        return (out if np.ndim(observation) == 2 else int(out[0])), state


@pytest.mark.parametrize("name", PLANTS)
@pytest.mark.parametrize("margin", [0.0, 1e-3])
def test_jit_shield_decides_in_compiled_loops_as_the_numpy_shield(name, margin, monkeypatch):
    """Under ETC_GYM_JIT=1 (rho = 0, on_unavoidable="update") predict decodes, predicts and decides
    in compiled loops and keeps the failing states in its own buffer: the numpy shield's actions
    batch by batch and its counters, across flushes, batch sizes that grow and shrink, and
    observations that are not float32 or not contiguous."""
    pytest.importorskip("numba")
    import etc_gym.baselines.certified as certified
    from etc_gym.baselines.certified import Shield

    monkeypatch.setattr(certified, "PENDING_ROWS", 53)  # flush often
    plant = _plant(name)
    rng = np.random.default_rng(21)
    obs = _shield_states(plant, rng, 600)
    proposed = (rng.random(600) < 0.4).astype(np.int64)
    Replay = functools.partial(_Replay, proposed, obs.shape[1])

    monkeypatch.setenv("ETC_GYM_JIT", "0")
    calls = []
    real = Shield._act_compiled
    monkeypatch.setattr(Shield, "_act_compiled", lambda self, *a: calls.append(1) or real(self, *a))
    numpy_shield = Shield(Replay(), plant, margin=margin)
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    jit_shield = Shield(Replay(), plant, margin=margin)
    edges = [0, 40, 240, 250, 600]  # 40, 200 (the buffers grow), 10, 350 rows
    for i, (lo, hi) in enumerate(zip(edges, edges[1:])):
        batch = obs[lo:hi]
        if i == 2:
            batch = batch.astype(np.float64)  # the same values in float64
        if i == 3:
            batch = np.asfortranarray(batch).astype(">f4")  # not C-contiguous, big-endian
        want, got = numpy_shield.predict(obs[lo:hi])[0], jit_shield.predict(batch)[0]
        np.testing.assert_array_equal(got, want, err_msg=f"batch {i}")
        if i == 2:  # pickled mid-run (with kept rows, without the buffers' free room), it goes on alike
            assert name == "example1" or jit_shield._kept.count > 0
            jit_shield = pickle.loads(pickle.dumps(jit_shield))
            assert jit_shield._kept.x.shape[0] == jit_shield._kept.count
    assert len(calls) == 4  # every batch took the compiled decisions
    assert numpy_shield.forced > 0 and jit_shield.counters == numpy_shield.counters
    assert name == "example1" or numpy_shield.unavoidable > 0
    # Settings the compiled decisions do not cover take the other path (also under the JIT).
    for settings in ({"rho": 0.2}, {"on_unavoidable": "policy"}):
        shield = Shield(Replay(), plant, **settings)
        assert shield._jit
        shield.predict(obs[:50])
        assert len(calls) == 4


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5"])
def test_jit_threads_must_be_a_positive_integer(value, monkeypatch):
    from etc_gym.envs.jit import jit_threads

    monkeypatch.setenv("ETC_GYM_JIT_THREADS", value)
    with pytest.raises(ValueError, match="ETC_GYM_JIT_THREADS must be a positive integer"):
        jit_threads()


@pytest.mark.parametrize("name", MIP)
def test_jit_steps_on_with_the_numpy_bits_across_resets(name, monkeypatch):
    """Under each function choice, one batch stepped on (no copies), with episodes restarted in
    place, stays bit for bit numpy's; the staged step (numpy's functions) carries the next step's
    first arguments in the batch's cache."""
    pytest.importorskip("numba")
    plant = _plant(name)
    numpy_core = EventTriggeredCore(plant)
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    jit_core = EventTriggeredCore(plant)
    rng = np.random.default_rng(21)
    x0 = plant.initial_set("reference")[np.zeros(64, dtype=int)] * rng.uniform(0.3, 1.0, (64, 1))
    a, b = numpy_core.initial_batch(x0), jit_core.initial_batch(x0)
    hits = 0
    for k in range(300):
        actions = (rng.random(64) < 0.3).astype(np.int64)
        hits += "jit_arguments" in b.cache and b.cache["jit_arguments"][0] is b.state
        want, got = numpy_core.step(a, actions), jit_core.step(b, actions)
        assert jit_core._jit_staged == _staged(name)
        assert want.observation.tobytes() == got.observation.tobytes(), k
        assert want.reward.tobytes() == got.reward.tobytes(), k
        assert a.state.tobytes() == np.ascontiguousarray(b.state).tobytes(), k
        if k % 50 == 25:  # restart a few episodes in place, elsewhere in the domain
            index = rng.choice(64, 5, replace=False)
            fresh = x0[index] * 0.5
            numpy_core.reset_episodes(a, index, fresh)
            jit_core.reset_episodes(b, index, fresh)
            assert "jit_arguments" not in b.cache
    assert hits >= 290 if _staged(name) else hits == 0  # the carried arguments were used where staged


@pytest.mark.parametrize("name", ["example1", *MIP])
def test_a_jit_vector_env_pickles_and_steps_on_alike(name, monkeypatch):
    """Compiled code does not pickle: the core drops it and builds it again at its next batched step."""
    import pickle

    from etc_gym.envs.vector_env import EventTriggeredVectorEnv

    pytest.importorskip("numba")
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    env = EventTriggeredVectorEnv(_plant(name), num_envs=4)
    env.reset(seed=3)
    env.step(np.array([1, 0, 1, 1]))
    monkeypatch.setenv("ETC_GYM_JIT", "0")  # what the unpickled core uses is what it was built with
    copy = pickle.loads(pickle.dumps(env))
    assert copy.core._jit is None and copy.core.jit_threads == 1
    assert copy.core.plant.kernels.function_choice == env.core.plant.kernels.function_choice
    for k in range(20):
        actions = np.array([k % 2, 1, 0, (k // 3) % 2])
        assert env.step(actions)[0].tobytes() == copy.step(actions)[0].tobytes()
    assert copy.core._jit is not None and copy.core._jit_staged == env.core._jit_staged == _staged(name)


@pytest.mark.parametrize("name", MIP)
def test_jit_steps_that_leave_the_domain_or_overflow_are_numpy_s_without_warnings(name, monkeypatch):
    """At the edge of the MIP's domain (arctanh near 1, large rates) a step leaves the domain or
    turns non-finite: the staged JIT gives the numpy step's values (the non-finite row's state cost
    summed in the same order) and, as numpy's step, no floating-point warning."""
    import warnings

    pytest.importorskip("numba")
    plant = _plant(name)
    numpy_core = EventTriggeredCore(plant)
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    jit_core = EventTriggeredCore(plant)
    rng = np.random.default_rng(4)
    edge = np.column_stack(
        [
            rng.choice([-1.0, 1.0], 400) * np.nextafter(1.0, 0.0),  # arctanh(x1) about 18.7
            rng.choice([-1.0, 1.0], 400) * rng.uniform(0.99, 0.9999, 400),
            rng.uniform(-1.5, 1.5, 400),
            rng.uniform(-19.9, 19.9, 400),
            rng.uniform(-9.9, 9.9, 400),
            rng.uniform(-19.9, 19.9, 400),
        ]
    )
    x0 = np.concatenate([plant.initial_set("reference")[:1], edge])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a, b = numpy_core.initial_batch(x0), jit_core.initial_batch(x0)
        actions = rng.integers(0, 2, 401)
        want, got = numpy_core.step(a, actions), jit_core.step(b, actions)
    assert want.terminated[1:].any() and not want.terminated[0]
    assert np.count_nonzero(want.info["non_finite"]) >= 10
    for key in ("state_cost", "failed", "non_finite", "lyapunov_after", "error_norm"):
        assert np.asarray(want.info[key]).tobytes() == np.asarray(got.info[key]).tobytes(), key
    assert want.observation.tobytes() == got.observation.tobytes()
    assert a.state.tobytes() == np.ascontiguousarray(b.state).tobytes()


def test_jit_takes_out_of_its_loop_the_calls_numpy_computes_otherwise_than_libm():
    """The staged step evaluates with numpy the vector field's calls of functions the kernels take
    from numpy whose argument is arithmetic of the parameters; a call on another call's result
    stays in the loop; with every function libm's nothing is taken out."""
    pytest.importorskip("numba")
    from etc_gym.envs.jit import _hoist_vector_field

    svml = _hoist_vector_field(_plant("mip@svml").kernels.scalar_source(), 6)
    assert svml is not None
    text, groups = svml
    assert [(fn, first, stop) for fn, first, stop in groups] == [(np.arctanh, 0, 2)]  # atanh(x1), atanh(x0): one call
    assert "def _f_args(x0, x1, x2, x3, x4, x5):\n    return (x1, x0,)" in text
    assert "arctanh" not in text.split("def _f_args")[0]
    assert "_numpy_sin(" in text and "_numpy_cos(" in text  # libm's: left in the loop
    every = _hoist_vector_field(_plant("mip@numpy").kernels.scalar_source(), 6)
    assert every is not None and {fn for fn, _, _ in every[1]} == {np.arctanh, np.sin, np.cos}
    assert "_numpy_sin(" not in every[0].split("def _f_args")[0]
    assert _hoist_vector_field(_plant("mip@libm").kernels.scalar_source(), 6) is None
    user = _hoist_vector_field(_plant("user_arctanh@svml").kernels.scalar_source(), 2)
    assert user is not None and [g[1:] for g in user[1]] == [(0, 1)]  # atanh of a state taken out ...
    assert user[0].split("def _f_args")[0].count("_numpy_arctanh(") == 1  # ... the one of sin(y z) / 2 left in
    for name in ("example1", "example2"):
        plant = get_plant(name)
        assert _hoist_vector_field(plant.kernels.scalar_source(), plant.n) is None  # nothing to take out


def test_jit_request_without_numba_says_how_to_install_and_the_default_runs_numpy(monkeypatch):
    """Without numba: ETC_GYM_JIT=1 is an error naming the extra; unset, the numpy step runs silently."""
    import warnings

    import etc_gym.envs.jit as jit

    monkeypatch.setattr(jit, "jit_available", lambda: False)
    monkeypatch.setenv("ETC_GYM_JIT", "1")
    with pytest.raises(ImportError, match=r"pip install \"etc-gym\[fast\]\""):
        EventTriggeredCore(get_plant("example1"))
    monkeypatch.delenv("ETC_GYM_JIT")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        core = EventTriggeredCore(get_plant("example1"))
    assert core.jit_threads == 0
    batch = core.initial_batch(get_plant("example1").initial_set("paper")[:3])
    core.step(batch, np.ones(3, dtype=np.int64))
    assert core._jit is None


def test_the_jit_is_the_default_where_numba_is_installed(monkeypatch):
    pytest.importorskip("numba")
    from etc_gym.envs.jit import jit_requested

    monkeypatch.delenv("ETC_GYM_JIT")
    assert jit_requested() and EventTriggeredCore(get_plant("example1")).jit_threads == 1
    monkeypatch.setenv("ETC_GYM_JIT", "0")
    assert not jit_requested() and EventTriggeredCore(get_plant("example1")).jit_threads == 0


@pytest.mark.parametrize("value", ["yes", "2", "on"])
def test_jit_setting_must_be_0_or_1(value, monkeypatch):
    monkeypatch.setenv("ETC_GYM_JIT", value)
    with pytest.raises(ValueError, match=r"ETC_GYM_JIT must be 0 .* 1 .* or unset"):
        EventTriggeredCore(get_plant("example1"))


@pytest.mark.parametrize("name", PLANTS)
def test_shield_certificate_of_one_state_on_floats_equals_the_batched_certificate(name):
    from etc_gym.baselines.certified import certificate

    plant = _plant(name)
    rng = np.random.default_rng(8)
    x = plant.initial_set("reference")
    held = x * (1.0 + 0.05 * rng.standard_normal(x.shape))
    for substeps, rho in ((1, 0.0), (3, 0.4)):
        batched = certificate(plant, np.repeat(x, 2, axis=0), np.repeat(held, 2, axis=0), plant.task.dt, substeps, rho)
        for i in range(len(x)):
            one = certificate(plant, x[i], held[i], plant.task.dt, substeps, rho)
            for key, value in one.items():
                assert value.shape == (1,) and value.tobytes() == batched[key][2 * i : 2 * i + 1].tobytes(), key


# -- the shield's lazy decision (predict counts unavoidable breaches later, batched) ---------------
@pytest.mark.parametrize("name", PLANTS)
@pytest.mark.parametrize(("rho", "margin", "on_unavoidable"), [(0.0, 0.0, "update"), (0.3, 0.001, "policy")])
@pytest.mark.parametrize("holding", [0.5, 0.1])  # the share of held proposals (few: only theirs predicted now)
def test_shield_predict_acts_and_counts_as_the_eager_decision(name, rho, margin, on_unavoidable, holding, monkeypatch):
    """``predict`` predicts only what its actions need and counts the unavoidable breaches later:
    the same actions and, once read, the same counters as ``decide`` (which predicts eagerly), one
    observation at a time (floats) and in batches, also across the pending store's flushes."""
    import etc_gym.baselines.certified as certified
    from etc_gym.baselines.certified import Shield

    monkeypatch.setattr(certified, "PENDING_ROWS", 37)  # flush often
    plant = _plant(name)
    rng = np.random.default_rng(11)
    obs = _shield_states(plant, rng, 300)
    decoded = EventTriggeredCore(plant).codec.decode(obs)
    proposed = (rng.random(300) >= holding).astype(np.int64)
    Replay = functools.partial(_Replay, proposed, obs.shape[1])

    settings = dict(rho=rho, margin=margin, on_unavoidable=on_unavoidable)
    eager = Shield(Replay(), plant, **settings)
    expected, masks = eager.decide(decoded.state, decoded.held_state, proposed)
    assert np.count_nonzero(~masks["hold_ok"]) > 0
    assert name == "example1" or np.count_nonzero(masks["unavoidable"]) > 0  # (Example 1: updating always helps)
    single = Shield(Replay(), plant, **settings)
    assert [int(single.predict(o)[0]) for o in obs] == expected.tolist()
    batched = Shield(Replay(), plant, **settings)
    actions = np.concatenate([batched.predict(obs[i : i + 50])[0] for i in range(0, 300, 50)])
    assert actions.tolist() == expected.tolist()
    for shield in (single, batched):
        assert shield.counters == eager.counters
    single.reset_counters()
    assert single.counters == {"checks": 0, "policy_updates": 0, "forced": 0, "unavoidable": 0}


@pytest.mark.parametrize("name", PLANTS)
def test_rk4_kernels_give_the_substeps_new_states(name):
    """The shield's prediction kernels (no domain check, no cost) give the env's RK4 states bit for
    bit, on arrays and on floats, also outside the domain and for non-finite states."""
    plant = _plant(name)
    kernels = plant.kernels
    rng = np.random.default_rng(12)
    scale = np.abs(plant.initial_set("reference")).max(axis=0) + 1e-3
    x = rng.uniform(-1, 1, size=(64, plant.n)) * scale * rng.choice([0.5, 1.0, 30.0], size=(64, 1))
    x[0] = np.nan
    u = np.asarray(kernels.control.rows((x,))).T * rng.choice([1.0, 3.0], size=(64, 1))
    n = plant.n
    with np.errstate(all="ignore"):
        for h in (plant.task.dt, plant.task.dt / 3, 0.1):
            pairs = [
                (kernels.rk4.rows((x, u), (h,)), kernels.substep.rows((x, u), (h,))[:n]),
                (kernels.closed_loop_rk4.rows((x,), (h,)), kernels.closed_loop_substep.rows((x,), (h,))[:n]),
            ]
            for got, want in pairs:
                assert np.asarray(got).tobytes() == np.asarray(want).tobytes()
            for i in range(1, 64, 9):
                row, inputs = x[i].tolist(), u[i].tolist()
                try:
                    want = kernels.substep.scalar_fn(*row, *inputs, h)[:n]
                except ArithmeticError:
                    continue
                assert repr(kernels.rk4.scalar_fn(*row, *inputs, h)) == repr(tuple(want))
                assert repr(kernels.closed_loop_rk4.scalar_fn(*row, h)) == repr(
                    tuple(kernels.closed_loop_substep.scalar_fn(*row, h)[:n])
                )


@pytest.mark.parametrize("name", PLANTS)
def test_fused_lyapunov_predictions_equal_their_composition(name):
    """``lyapunov_now_and_held`` / ``lyapunov_updated`` (the shield's one-step predictions in one
    generated function) give V of the composed kernels bit for bit, on arrays and on floats."""
    from etc_gym.baselines.certified import _lyapunov, _lyapunov_now_and_held, predict_held

    plant = _plant(name)
    kernels = plant.kernels
    rng = np.random.default_rng(13)
    scale = np.abs(plant.initial_set("reference")).max(axis=0) + 1e-3
    x = rng.uniform(-1, 1, size=(64, plant.n)) * scale * rng.choice([0.5, 1.0, 30.0], size=(64, 1))
    held = x * (1.0 + 0.3 * rng.standard_normal(x.shape))
    h = plant.task.dt
    with np.errstate(all="ignore"):
        now, after = kernels.lyapunov_now_and_held.rows((x, held), (h,))
        (updated,) = kernels.lyapunov_updated.rows((x,), (h,))
        assert now.tobytes() == _lyapunov(plant, x).tobytes()
        side_by_side = _lyapunov_now_and_held(plant, x, held, h)  # the shield's batched form
        assert side_by_side[0].tobytes() == now.tobytes() and side_by_side[1].tobytes() == after.tobytes()
        assert after.tobytes() == _lyapunov(plant, predict_held(plant, x, plant.control(held), h)).tobytes()
        assert updated.tobytes() == _lyapunov(plant, predict_held(plant, x, plant.control(x), h)).tobytes()
        for i in range(0, 64, 7):
            one = kernels.lyapunov_now_and_held.scalar_fn(*x[i].tolist(), *held[i].tolist(), h)
            assert repr(tuple(map(float, one))) == repr((float(now[i]), float(after[i])))
            assert repr(float(kernels.lyapunov_updated.scalar_fn(*x[i].tolist(), h)[0])) == repr(float(updated[i]))
