"""Gymnasium's own per-environment tests, on every built-in etc-gym id (every family of
``ID_FAMILIES``: the paper's ids, ``-Train-v0`` and ``-Events-v0``).

Gymnasium runs eight tests on each of its registered environments with a ``Discrete`` action
space (its ``tests/envs/test_envs.py``: ``test_all_env_api``, ``test_all_env_passive_env_checker``,
``test_env_determinism_rollout``, ``test_pickle_env``; ``tests/envs/test_rendering.py``:
``test_render_modes``; ``tests/envs/test_action_dim_check.py``:
``test_discrete_actions_out_of_bound``; ``tests/vector/test_sync_vector_env.py``:
``test_sync_vector_determinism``; ``tests/wrappers/test_passive_env_checker.py``:
``test_passive_checker_wrapper_warnings``).  Here is each, written for these ids with the same
checks, and the environment checker's full default use (its render checks too) with every warning
an error, which is what a ``-W error`` run of ``check_env`` sees (on a headless machine as well).
"""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import SyncVectorEnv
from gymnasium.wrappers import PassiveEnvChecker

from etc_gym.envs.registration import BUILTIN_IDS

IDS = [env_id for family in BUILTIN_IDS.values() for env_id in family]
SEED = 0


def _quick(env_id: str) -> dict:
    """Shorter episodes for the rollouts (the registered settings otherwise)."""
    return {"horizon": 2.0} if "-Events-" in env_id else {}


def _no_warnings(caught: list[warnings.WarningMessage]) -> None:
    messages = [str(w.message) for w in caught]
    assert not messages, f"unexpected warnings: {messages}"


def test_every_family_is_covered():
    assert len(IDS) == len(set(IDS)) and all(BUILTIN_IDS.values())
    assert any("-Events-" in i for i in IDS) and any("-Train-" in i for i in IDS)


@pytest.mark.parametrize("env_id", IDS)
def test_all_env_api(env_id):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.spec(env_id).make().unwrapped
        check_env(env, skip_render_check=True)
        env.close()
    _no_warnings(caught)


@pytest.mark.parametrize("env_id", IDS)
def test_all_env_passive_env_checker(env_id):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id)
        env.reset()
        env.step(env.action_space.sample())
        env.close()
    _no_warnings(caught)


@pytest.mark.parametrize("env_id", IDS)
def test_env_determinism_rollout(env_id):
    spec = gym.spec(env_id)
    env_1 = spec.make(disable_env_checker=True, **_quick(env_id))
    env_2 = spec.make(disable_env_checker=True, **_quick(env_id))
    obs_1, info_1 = env_1.reset(seed=SEED)
    obs_2, info_2 = env_2.reset(seed=SEED)
    assert data_equivalence(obs_1, obs_2, exact=True) and data_equivalence(info_1, info_2, exact=True)
    env_1.action_space.seed(SEED)
    for step in range(50):
        action = env_1.action_space.sample()
        one, two = env_1.step(action), env_2.step(action)
        assert data_equivalence(one, two, exact=True), f"step {step}"
        assert env_1.observation_space.contains(one[0])
        if one[2] or one[3]:
            env_1.reset(seed=SEED)
            env_2.reset(seed=SEED)
    env_1.close()
    env_2.close()


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_env(env_id):
    env = gym.spec(env_id).make(disable_env_checker=True).unwrapped
    copy = pickle.loads(pickle.dumps(env))
    assert data_equivalence(env.reset(seed=SEED), copy.reset(seed=SEED), exact=True)
    action = env.action_space.sample()
    assert data_equivalence(env.step(action), copy.step(action), exact=True)
    env.close()
    copy.close()


def _check_frame(frame) -> None:
    assert isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.dtype == np.uint8


@pytest.mark.parametrize("env_id", IDS)
def test_render_modes(env_id):
    env = gym.spec(env_id).make()
    assert "rgb_array" in env.metadata["render_modes"] and env.metadata["render_fps"] > 0
    for mode in env.metadata["render_modes"]:
        if mode == "human":
            continue
        rendering = gym.spec(env_id).make(render_mode=mode)
        rendering.reset(seed=SEED)
        _check_frame(rendering.render())
        rendering.step(rendering.action_space.sample())
        _check_frame(rendering.render())
        rendering.close()
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_discrete_actions_out_of_bound(env_id):
    env = gym.spec(env_id).make(disable_env_checker=True).unwrapped
    assert isinstance(env.action_space, gym.spaces.Discrete)
    env.reset(seed=SEED)
    with pytest.raises(Exception):  # noqa: B017 - Gymnasium's test asks for any exception
        env.step(int(env.action_space.start + env.action_space.n))
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_sync_vector_determinism(env_id, seed=123, n=3):
    def make():
        env = gym.make(env_id, disable_env_checker=True)
        env.action_space.seed(seed)
        return env

    env_1 = SyncVectorEnv([make for _ in range(n)])
    env_2 = SyncVectorEnv([make for _ in range(n)])
    env_1.action_space.seed(seed)
    env_2.action_space.seed(seed)
    for _ in range(100):
        assert np.array_equal(env_1.action_space.sample(), env_2.action_space.sample())
    env_1.close()
    env_2.close()


@pytest.mark.parametrize("env_id", IDS)
def test_passive_checker_wrapper_warnings(env_id):
    env = gym.spec(env_id).make(disable_env_checker=True).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checked = PassiveEnvChecker(env)
        checked.reset()
        checked.step(checked.action_space.sample())
        checked.close()
    _no_warnings(caught)


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_with_its_render_checks_raises_no_warning(env_id):
    """The checker's default use: it also makes and renders one env per declared render mode
    (``"human"`` is declared only where a display exists, so a headless run stays quiet)."""
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()
