"""Accuracy of the fixed-step integrator against solve_ivp, and property-based tests of the env."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.integrator import solve_ivp_held
from etc_gym.plants.registry import BUILTIN_PLANTS

# Relative error bound per episode (max over the episode, relative to the state's scale).
TOLERANCE = {"example1": 1e-8, "example2": 1e-7, "mip": 1e-7}


def _replay_with_solve_ivp(env: EventTriggeredEnv, actions: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Run ``actions`` in the env and re-integrate the same held inputs with DOP853 at rtol 1e-11."""
    plant = env.plant
    env_states, ref_states = [env.state], [env.state]
    x_ref = env.state
    u_ref = plant.control(x_ref[None])[0]
    for action in actions:
        if action == 1:
            u_ref = plant.control(x_ref[None])[0]
        _, _, term, trunc, _ = env.step(action)
        x_ref = solve_ivp_held(plant, x_ref, u_ref, env.dt)
        env_states.append(env.state)
        ref_states.append(x_ref)
        if term or trunc:
            break
    return np.array(env_states), np.array(ref_states)


@pytest.mark.parametrize("name", ["example1", "example2", "mip"])
@pytest.mark.parametrize("pattern", ["every_step", "mostly_hold"])
def test_integrator_matches_solve_ivp(name, pattern):
    env = EventTriggeredEnv(plant=name, horizon=400 * EventTriggeredEnv(plant=name).dt)
    env.reset(seed=5, options={"initial_set": "paper", "index": 0})
    rng = np.random.default_rng(0)
    if pattern == "every_step":
        actions = [1] * 400
    else:  # long holds: update on about 1 step in 25
        actions = [int(a) for a in (rng.random(400) < 0.04)]
    env_states, ref_states = _replay_with_solve_ivp(env, actions)
    scale = np.max(np.abs(ref_states), axis=0) + 1e-12
    rel_err = np.max(np.abs(env_states - ref_states) / scale)
    assert rel_err < TOLERANCE[name], rel_err


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(list(BUILTIN_PLANTS)),
    seed=st.integers(0, 2**31 - 1),
    actions=st.lists(st.integers(0, 1), min_size=1, max_size=60),
)
def test_random_action_sequences_keep_observations_in_space(name, seed, actions):
    env = EventTriggeredEnv(plant=name, horizon=40 * EventTriggeredEnv(plant=name).dt)
    obs, _ = env.reset(seed=seed)
    assert env.observation_space.contains(obs)
    for action in actions:
        obs, reward, term, trunc, info = env.step(action)
        assert env.observation_space.contains(obs), obs
        assert np.isfinite(reward)
        assert all(np.isfinite(v) for v in info["reward_terms"].values())
        if term or trunc:
            obs, _ = env.reset(seed=seed + 1)
            assert env.observation_space.contains(obs)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), hold_steps=st.integers(1, 3000))
def test_long_holds_end_in_failure_or_stay_in_space(seed, hold_steps):
    """Never updating can drive a plant out of its domain; the episode must then terminate with a
    finite observation inside the observation space."""
    env = EventTriggeredEnv(plant="example2", horizon=hold_steps * 0.01 + 0.01)
    obs, _ = env.reset(seed=seed)
    for _ in range(hold_steps):
        obs, reward, term, trunc, info = env.step(0)
        assert env.observation_space.contains(obs)
        if term:
            assert info["failed"]
            break
        if trunc:
            break
