"""Numerical honesty and bad settings: the integrator guard, diverging steps, refused values."""

from __future__ import annotations

import math
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

import etc_gym  # noqa: F401 - registers the ids
from etc_gym.envs import EnvConfig, EventTriggeredCore
from etc_gym.envs.integrator import IntegratorAccuracyWarning, integrate_held, solve_ivp_held, suggested_substeps
from etc_gym.plants import get_plant
from etc_gym.plants.registry import BUILTIN_PLANTS


def _one_period_error(plant, dt: float, substeps: int) -> float:
    """Largest relative error of the RK4 step against solve_ivp over one held period from the paper's start."""
    x0 = plant.initial_set("paper")[0]
    u = plant.control(x0[None])[0]
    rk4 = integrate_held(plant, x0[None], u[None], dt, substeps).state[0]
    ref = solve_ivp_held(plant, x0, u, dt)
    return float(np.max(np.abs(rk4 - ref)) / max(np.max(np.abs(ref)), 1e-12))


@pytest.mark.parametrize("name, dt", [("mip", 0.5), ("example2", 1.0)])
def test_the_guard_warns_and_its_suggestion_is_accurate(name, dt):
    """The two known inaccurate settings (MIP at 0.5 s: 40 % off; Example 2 at 1 s: 12 % off) are flagged, and the
    suggested number of substeps brings the step within 2e-5 of solve_ivp."""
    plant = get_plant(name)
    needed = suggested_substeps(plant, dt)
    assert needed > 1
    with pytest.warns(IntegratorAccuracyWarning, match=f"substeps={needed}"):
        EventTriggeredCore(plant, EnvConfig(dt=dt))
    assert _one_period_error(plant, dt, 1) > 1e-2  # the warning is deserved
    assert _one_period_error(plant, dt, needed) < 2e-5
    with warnings.catch_warnings():
        warnings.simplefilter("error", IntegratorAccuracyWarning)
        EventTriggeredCore(plant, EnvConfig(dt=dt, substeps=needed))


@pytest.mark.parametrize("name", list(BUILTIN_PLANTS))
def test_the_default_check_periods_need_no_warning(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error", IntegratorAccuracyWarning)
        EventTriggeredCore(get_plant(name), EnvConfig())


def test_a_diverging_step_fails_with_a_finite_observation_in_the_space():
    with pytest.warns(IntegratorAccuracyWarning):
        env = gym.make("etc_gym/CenterManifoldExample1-v0", dt=100.0, horizon=200.0)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(0)
    assert terminated and info["failed"] and not truncated
    assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"dt": True}, "dt must be a positive finite number"),
        ({"update_cost": True}, "update_cost must be a non-negative finite number"),
        ({"substeps": 10**9}, "substeps must be an integer from 1 to 10000"),
        ({"substeps": True}, "substeps must be an integer"),
        ({"dt": 1e-9, "horizon": 100.0}, "check periods per episode"),
    ],
)
def test_bad_settings_are_refused_at_once(kwargs, message):
    start = time.perf_counter()
    with pytest.raises(ValueError, match=message):
        EnvConfig(**kwargs)
    assert time.perf_counter() - start < 1.0  # refused, not attempted


def test_numpy_scalars_are_numbers():
    config = EnvConfig(dt=np.float32(0.003), horizon=np.float64(1.0), substeps=np.int64(2))
    assert math.isclose(config.dt, 0.003, rel_tol=1e-7) and config.substeps == 2
    assert type(config.dt) is float and type(config.substeps) is int


def test_huge_manifold_order_is_refused_at_once():
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"manifold_order must be an integer in \[2, 30\] or None"):
        gym.make("etc_gym/CenterManifoldExample1-v0", manifold_order=10**6)
    assert time.perf_counter() - start < 5.0


def test_a_boolean_index_is_refused_with_a_clear_message():
    env = gym.make("etc_gym/CenterManifoldExample1-v0")
    with pytest.raises(ValueError, match="index must be an integer row number of set 'paper'"):
        env.reset(options={"initial_set": "paper", "index": True})
