"""The ``-Train-v0`` ids: the PPO training settings with ``max_episode_steps``; paper ids unchanged;
the ``etc_gym:`` form in a fresh process."""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import pytest

import etc_gym
from etc_gym.agents.hyperparams import HYPERPARAMS
from etc_gym.envs.registration import TRAIN_SETTINGS


@pytest.mark.parametrize("env_id", list(etc_gym.TRAIN_ENV_IDS))
def test_train_id_has_the_training_settings_and_a_step_limit(env_id):
    plant = etc_gym.TRAIN_PLANT_OF_ID[env_id]
    hp = HYPERPARAMS[plant]
    spec = gym.spec(env_id)
    env = gym.make(env_id)
    # the id runs what PPO trains on: the env's own settings are the hyperparameters' training ones
    core = env.unwrapped.core
    assert core.dt == hp.train_env["dt"] and env.unwrapped.horizon == hp.train_env["horizon"]
    assert core.config.update_cost == hp.update_cost
    assert spec.kwargs == {"plant": plant, **TRAIN_SETTINGS[plant]}
    assert spec.max_episode_steps == core.max_steps == math.ceil(hp.train_env["horizon"] / hp.train_env["dt"] - 1e-9)


def test_step_limit_and_horizon_truncate_at_the_same_step():
    env = gym.make("etc_gym/CenterManifoldExample2-Train-v0")
    env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(1)
        steps += 1
    assert truncated and not terminated and steps == 500
    assert info["time"] == pytest.approx(env.unwrapped.horizon)


@pytest.mark.parametrize("env_id", list(etc_gym.ENV_IDS))
def test_paper_ids_are_unchanged(env_id):
    spec = gym.spec(env_id)
    assert spec.max_episode_steps is None and spec.kwargs == {"plant": etc_gym.PLANT_OF_ID[env_id]}


def test_prefixed_id_works_in_a_fresh_process_and_the_plain_one_does_not():
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('etc_gym:etc_gym/CenterManifoldExample1-Train-v0'); env.reset(seed=0)\n"
        "print(env.spec.max_episode_steps)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "667"
    plain = "import gymnasium as gym\ngym.make('etc_gym/CenterManifoldExample1-v0')\n"
    out = subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True)
    # Gymnasium 1.x loads no plugins: without `import etc_gym` the namespace is unknown.
    assert out.returncode != 0 and "NamespaceNotFound" in out.stderr
