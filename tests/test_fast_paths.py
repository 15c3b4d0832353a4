"""The fast paths give the reference paths' values bit for bit, on every plant and a user plant.

* The single env's float step (:meth:`EventTriggeredCore.step_one`) against the batched step on
  arrays (``B = 3``, numpy's array loops), step for step: observation bytes, reward, episode end
  and info (compared by ``repr``: every bit of every float, ``-0.0`` included).
* The float forms of numpy functions (:func:`etc_gym.plants.codegen.scalar_function`) against
  numpy, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore, scalar_info
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.plants import define_plant, get_plant
from etc_gym.plants.codegen import _MATH_EQUIVALENTS, scalar_function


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


PLANTS = ["example1", "example2", "mip", "user"]


def _plant(name):
    return _user_plant() if name == "user" else get_plant(name)


def _compare_runs(plant, kwargs, x0, actions):
    """Step the single env (float path) and row 0 of a batched core (array path) side by side."""
    single = EventTriggeredEnv(plant, **kwargs)
    obs, _ = single.reset(seed=0, options={"initial_state": x0})
    core = EventTriggeredCore(plant, EnvConfig.from_kwargs(dict(kwargs)))
    batch = core.initial_batch(np.repeat(np.asarray(x0, dtype=float)[None, :], 3, axis=0))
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


@pytest.mark.parametrize("name", ["example2", "mip"])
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
