"""The SB3 VecEnv adapter: DummyVecEnv's behaviour on the batched env, and PPO learns through it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

import etc_gym
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.sb3_adapter import EventTriggeredSB3VecEnv, make_sb3_vec_env
from etc_gym.envs.vector_env import EventTriggeredVectorEnv
from etc_gym.plants import get_plant


@pytest.mark.parametrize("env_id", list(etc_gym.ENV_IDS))
def test_adapter_behaves_as_dummy_vec_env_of_single_envs(env_id):
    n_envs, kwargs = 4, {"dt": 0.005, "horizon": 0.1}  # 20 checks per episode
    adapter = make_sb3_vec_env(env_id, n_envs, seed=5, info_keys=("updated", "inter_event_time"), **kwargs)
    dummy = DummyVecEnv([lambda: gym.make(env_id, **kwargs) for _ in range(n_envs)])
    dummy.seed(5)
    obs_a, obs_d = adapter.reset(), dummy.reset()
    assert obs_a.dtype == np.float32 and np.array_equal(obs_a, obs_d)
    assert [i["initial_state"].tolist() for i in adapter.reset_infos] == [
        i["initial_state"].tolist() for i in dummy.reset_infos
    ]
    rng = np.random.default_rng(0)
    dones = 0
    for _ in range(80):
        actions = rng.integers(0, 2, size=n_envs)
        adapter.step_async(actions)
        dummy.step_async(actions)
        (oa, ra, da, ia), (od, rd, dd, idd) = adapter.step_wait(), dummy.step_wait()
        assert np.array_equal(oa, od) and oa.dtype == od.dtype
        assert np.array_equal(ra, rd) and ra.dtype == rd.dtype == np.float32
        assert np.array_equal(da, dd)
        for info_a, info_d in zip(ia, idd):
            assert info_a["TimeLimit.truncated"] == info_d["TimeLimit.truncated"]
            assert ("terminal_observation" in info_a) == ("terminal_observation" in info_d)
            if "terminal_observation" in info_a:
                assert np.array_equal(info_a["terminal_observation"], info_d["terminal_observation"])
            for key in ("updated", "inter_event_time"):
                assert (key in info_a) == (key in info_d) and info_a.get(key) == info_d.get(key)
        dones += int(da.sum())
    assert dones >= 12  # autoresets were exercised


def test_adapter_needs_same_step_autoreset_and_known_info_keys():
    with pytest.raises(ValueError, match="SAME_STEP"):
        EventTriggeredSB3VecEnv(EventTriggeredVectorEnv("example1", num_envs=2))
    with pytest.raises(ValueError, match="info key"):
        make_sb3_vec_env("example1", 2, info_keys=("reward",))
    with pytest.raises(ValueError, match="unknown plant"):
        make_sb3_vec_env("no_such_plant", 2)
    venv = make_sb3_vec_env("etc_gym:etc_gym/CenterManifoldExample2-v0", 3)
    single = gym.make("etc_gym/CenterManifoldExample2-v0").unwrapped
    assert venv.venv.autoreset_mode is AutoresetMode.SAME_STEP and venv.venv.plant.name == "example2"
    assert venv.get_attr("dt") == [single.dt] * 3


def test_adapter_takes_a_plant_object_a_name_or_a_gymnasium_id_alike():
    """A Plant object, its name and its registered id give the same batched episodes."""
    plant = get_plant("example2")
    venvs = [
        make_sb3_vec_env(p, 3, seed=4, horizon=0.1)
        for p in (plant, "example2", "etc_gym/CenterManifoldExample2-v0", "etc_gym:etc_gym/CenterManifoldExample2-v0")
    ]
    assert venvs[0].venv.plant is plant  # the object itself, not a copy looked up by name
    assert all(v.venv.plant.fingerprint == plant.fingerprint for v in venvs)
    first = venvs[0].reset()
    for venv in venvs[1:]:
        assert np.array_equal(venv.reset(), first)
    rng = np.random.default_rng(2)
    for _ in range(25):  # across an autoreset (the horizon is 0.1 s)
        actions = rng.integers(0, 2, size=3)
        expected = venvs[0].step(actions)
        for venv in venvs[1:]:
            got = venv.step(actions)
            for x, y in zip(expected[:3], got[:3]):
                assert np.array_equal(x, y)
    # The plant is not an environment setting: EnvConfig refuses unknown names, listing the allowed ones.
    with pytest.raises(ValueError, match="unknown environment setting"):
        make_sb3_vec_env(plant, 2, manifold_orders=4)
    with pytest.raises(TypeError, match="Plant or a plant name"):
        make_sb3_vec_env(3.5, 2)


def _evaluate(model: PPO, env_kwargs: dict, deterministic: bool, episodes: int = 6) -> tuple[float, float, int]:
    """Mean updates per episode, mean return and number of failed episodes on single envs."""
    env = EventTriggeredEnv("example1", **env_kwargs)
    updates, returns, failures = [], [], 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=1000 + episode)
        done, n_updates, total = False, 0, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, _ = env.step(int(action))
            n_updates += int(action)
            total += reward
            done = terminated or truncated
        updates.append(n_updates)
        returns.append(total)
        failures += int(terminated)
    return float(np.mean(updates)), float(np.mean(returns)), failures


@pytest.mark.slow
def test_ppo_learns_to_update_less_without_failing_through_the_adapter():
    """PPO on the batched env learns a trigger: far fewer updates than before, and no failure.

    Example 1 with a 30 ms check period and a 3 s horizon (100 checks): always-hold leaves S_1
    after about 50 checks, always-update costs 100 updates.  The untrained policy updates about
    half the time; the trained one must keep the plant inside S_1 with a small fraction of that.
    """
    torch.set_num_threads(1)
    env_kwargs = {"dt": 0.03, "horizon": 3.0}
    venv = make_sb3_vec_env("example1", 16, seed=0, **env_kwargs)
    model = PPO(
        "MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=4, learning_rate=1e-3, gamma=0.98, seed=0, device="cpu"
    )
    updates_before, return_before, _ = _evaluate(model, env_kwargs, deterministic=False)
    model.learn(50_000)
    updates_after, return_after, failures = _evaluate(model, env_kwargs, deterministic=False)
    det_updates, _, det_failures = _evaluate(model, env_kwargs, deterministic=True)
    always_update = round(env_kwargs["horizon"] / env_kwargs["dt"])
    assert updates_before > 0.3 * always_update  # the start really is a coin flip
    assert failures == 0 and det_failures == 0
    assert updates_after < 0.15 * always_update and det_updates < 0.15 * always_update
    assert return_after > return_before
