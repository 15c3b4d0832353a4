"""RL Zoo hyperparameters: the shipped ppo.yml is the generated one, its keys are what rl_zoo3
consumes or passes to PPO, its settings make valid envs; optionally a tiny rl_zoo3 train run."""

from __future__ import annotations

import importlib.util
import inspect
import shlex
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from torch import nn

import etc_gym
from etc_gym.agents import load_trigger
from etc_gym.agents.hyperparams import HYPERPARAMS, zoo
from etc_gym.agents.hyperparams.zoo import (
    YAML_PATH,
    conf_file,
    eval_env_kwargs,
    shipped_plants,
    zoo_commands,
    zoo_entry,
    zoo_yaml,
)
from etc_gym.agents.hyperparams.zoo import main as main_zoo
from etc_gym.cli import main
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation import evaluate
from etc_gym.plants import get_plant

ZOO_KEYS = {"n_envs", "n_timesteps", "policy", "normalize", "policy_kwargs", "env_kwargs"}
"""Keys rl_zoo3's ExperimentManager consumes itself; every other key goes to PPO(...)."""


def _shipped() -> dict:
    yaml = pytest.importorskip("yaml")
    return yaml.load(YAML_PATH.read_text(), Loader=yaml.UnsafeLoader)  # the zoo's loader


PAPER_PLANTS = ("example1", "example2", "mip")
"""The shipped file has their entries; a built-in plant added since may have none."""


def _entries() -> dict:
    """The zoo file's entries for every built-in plant with hyperparameters (the shipped file, or the
    one written for a plant it lacks)."""
    yaml = pytest.importorskip("yaml")
    entries = {}
    for plant in HYPERPARAMS:
        entries.update(yaml.load(conf_file(plant).read_text(), Loader=yaml.UnsafeLoader))
    return entries


def test_shipped_yaml_is_the_generated_one_for_the_plants_it_lists():
    listed = shipped_plants()
    assert set(PAPER_PLANTS) <= set(listed) <= set(HYPERPARAMS)
    assert YAML_PATH.read_text() == zoo_yaml(listed), "run: python -m etc_gym.agents.hyperparams.zoo --write"
    assert main_zoo(["--check"]) == 0


def test_every_plant_has_an_entry_under_its_train_id():
    assert [etc_gym.TRAIN_PLANT_OF_ID[env_id] for env_id in _shipped()] == shipped_plants()  # keys: train ids
    for env_id, plant in etc_gym.TRAIN_PLANT_OF_ID.items():
        assert _entries()[env_id] == zoo_entry(HYPERPARAMS[plant])


def test_a_plant_the_shipped_file_lacks_gets_a_file_with_its_entry(tmp_path, monkeypatch):
    """What a plant added as the tutorial says gets from the zoo commands, without regenerating."""
    yaml = pytest.importorskip("yaml")
    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path / "cache"))
    shipped = tmp_path / "ppo.yml"
    shipped.write_text(zoo_yaml(["example1"]))
    monkeypatch.setattr(zoo, "YAML_PATH", shipped)  # a shipped file with the entry of example1 only
    assert conf_file("example1") == shipped
    written = conf_file("example2")
    assert written == tmp_path / "cache" / "zoo" / "ppo.yml" and oct(written.parent.stat().st_mode & 0o777) == "0o700"
    assert written.read_text() == zoo_yaml()
    assert str(written) in zoo_commands("example2")["train"]
    assert yaml.load(written.read_text(), Loader=yaml.UnsafeLoader)["etc_gym/CenterManifoldExample2-Train-v0"]


@pytest.mark.parametrize("env_id", list(etc_gym.TRAIN_ENV_IDS))
def test_entries_are_valid_zoo_and_ppo_settings(env_id):
    entry = _entries()[env_id]
    hp = HYPERPARAMS[etc_gym.TRAIN_PLANT_OF_ID[env_id]]
    ppo_args = set(inspect.signature(PPO.__init__).parameters)
    assert set(entry) - ZOO_KEYS <= ppo_args
    normalize = eval(entry["normalize"])  # as the zoo does
    assert normalize == {"norm_obs": hp.normalize_observation, "norm_reward": hp.normalize_reward, "clip_obs": 10.0}
    assert eval(entry["policy_kwargs"], {"nn": nn}) == {"net_arch": list(hp.net_arch), "activation_fn": nn.Tanh}
    assert entry["n_envs"] == hp.n_envs and entry["n_timesteps"] == hp.total_timesteps
    # training settings = the id's registered settings; evaluation = the paper's dt and horizon
    assert entry["env_kwargs"] == {k: v for k, v in gym.spec(env_id).kwargs.items() if k != "plant"}
    train = gym.make(env_id, **entry["env_kwargs"])
    paper_id = {p: i for i, p in etc_gym.PLANT_OF_ID.items()}[hp.plant]
    paper = gym.make(paper_id).unwrapped
    evaluation = gym.make(env_id, **eval_env_kwargs(hp))
    assert (evaluation.unwrapped.dt, evaluation.unwrapped.horizon) == (paper.dt, paper.horizon)
    assert evaluation.spec.max_episode_steps == paper.core.max_steps
    assert train.spec.max_episode_steps == train.unwrapped.core.max_steps


def test_commands_name_the_shipped_file():
    commands = zoo_commands("example1")
    assert str(YAML_PATH) in commands["train"] and "--eval-env-kwargs" in commands["train"]
    assert "--env-kwargs" in commands["enjoy"] and "runpy" in commands["record_video"]


@pytest.mark.slow
def test_tiny_rl_zoo_train_run(tmp_path, monkeypatch):
    # find_spec, not importorskip: importing rl_zoo3 patches gymnasium's TimeLimit in this
    # process (its gym_patches add "TimeLimit.truncated" to infos), which changes other tests
    if importlib.util.find_spec("rl_zoo3") is None:
        pytest.skip("rl_zoo3 is not installed (the zoo extra)")
    command = shlex.split(zoo_commands("example1", timesteps=4096)["train"])
    command[0] = sys.executable
    command += ["--eval-freq", "4096", "--eval-episodes", "1", "--seed", "0", "--device", "cpu"]
    command += ["--num-threads", "1", "-f", str(tmp_path / "logs")]
    out = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Episode length: 8334.00" in out.stdout  # evaluated at the paper's 3 ms / 25 s
    assert list((tmp_path / "logs").rglob("etc_gym-CenterManifoldExample1-Train-v0.zip"))
    # The zoo's files are pickles: convert them once (trusted: we just trained them), with the
    # printed command, which names the files every run writes (not best_model.zip: a run shorter
    # than its evaluation period has none), then evaluate the policy with etc-gym at the paper's
    # settings without any pickle opt-in.
    for best in (tmp_path / "logs").rglob("best_model.zip"):
        best.unlink()
    convert = shlex.split(zoo_commands("example1")["convert"])
    assert convert[0] == "etc-gym" and convert[3] == "zoo_trigger_example1.zip"
    monkeypatch.chdir(tmp_path)  # the commands' paths are relative to the folder the zoo ran in
    assert main(convert[1:]) == 0
    trigger = load_trigger(tmp_path / "zoo_trigger_example1.zip")
    assert trigger.obs_mean is not None and not np.allclose(trigger.obs_mean, 0.0)  # the zoo's statistics came along
    result = evaluate(trigger, "reference", config=EnvConfig(horizon=1.0))
    assert result.aggregate["updates_mean"] >= 1 and result.dt == get_plant("example1").task.dt == 0.003
