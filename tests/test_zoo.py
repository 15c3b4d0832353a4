"""RL Zoo hyperparameters: the shipped ppo.yml is the generated one, its keys are what rl_zoo3
consumes or passes to PPO, its settings make valid envs; optionally a tiny rl_zoo3 train run."""

from __future__ import annotations

import importlib.util
import inspect
import os
import shlex
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from torch import nn

import etc_gym
from etc_gym.agents import load_trigger, make_event_training_env
from etc_gym.agents.hyperparams import EVENT_HYPERPARAMS, HYPERPARAMS, zoo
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
from etc_gym.envs.registration import BUILTIN_IDS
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


EVENT_IDS = BUILTIN_IDS["events"]


def test_every_plant_has_an_entry_under_its_train_id_and_its_events_id():
    listed = shipped_plants()
    train_keys = [env_id for env_id in _shipped() if env_id in etc_gym.TRAIN_PLANT_OF_ID]
    assert [etc_gym.TRAIN_PLANT_OF_ID[env_id] for env_id in train_keys] == listed  # in the file's order
    events_of = {plant: env_id for env_id, plant in EVENT_IDS.items()}
    assert set(_shipped()) == set(train_keys) | {events_of[p] for p in listed if p in EVENT_HYPERPARAMS}
    entries = _entries()
    for env_id, plant in etc_gym.TRAIN_PLANT_OF_ID.items():
        assert entries[env_id] == zoo_entry(HYPERPARAMS[plant])
    for env_id, plant in EVENT_IDS.items():
        if plant in EVENT_HYPERPARAMS:
            assert entries[env_id] == zoo_entry(EVENT_HYPERPARAMS[plant])


@pytest.mark.parametrize("env_id", list(EVENT_IDS))
def test_event_level_entries_train_and_evaluate_the_plants_event_level_trigger(env_id):
    """The entry's settings are the plant's ppo_events (what etc-gym's own event-level training
    runs with), and its evaluation env has the training env's actions and observations."""
    if EVENT_IDS[env_id] not in EVENT_HYPERPARAMS:
        pytest.skip(f"{EVENT_IDS[env_id]} declares no ppo_events")
    entry = _entries()[env_id]
    hp = EVENT_HYPERPARAMS[EVENT_IDS[env_id]]
    ppo_args = set(inspect.signature(PPO.__init__).parameters)
    assert set(entry) - ZOO_KEYS <= ppo_args
    assert (entry["n_envs"], entry["n_timesteps"], entry["gamma"]) == (hp.n_envs, hp.total_timesteps, hp.gamma)
    train = gym.make(env_id, **entry["env_kwargs"]).unwrapped
    ours = make_event_training_env(get_plant(hp.plant), 1, 0, **{
        "shield_rho": hp.shield_rho, "hold_count": hp.hold_count, "max_hold": hp.max_hold,
        "hold_mode": hp.hold_mode, "lookahead": hp.lookahead, "update_cost": hp.update_cost, **hp.train_env,
    })  # fmt: skip
    assert train.observation_space == ours.observation_space and train.action_space == ours.action_space
    assert train.vector.longest_hold == ours.venv.longest_hold and train.vector.config == ours.venv.config
    evaluation = gym.make(env_id, **eval_env_kwargs(hp)).unwrapped
    paper = get_plant(hp.plant).task
    assert (evaluation.vector.core.dt, evaluation.vector.core.horizon) == (paper.dt, paper.horizon)
    # the same actions; the observations' bounds differ only where the horizons do (the time since
    # the last update is bounded by the horizon), so record_video runs at the training settings
    assert evaluation.action_space == train.action_space
    assert evaluation.observation_space.shape == train.observation_space.shape
    assert (evaluation.observation_space == train.observation_space) == (paper.horizon == train.vector.core.horizon)
    commands = zoo_commands(hp.plant, decisions="event")
    assert set(commands) == {"train", "enjoy", "record_video"} and env_id in commands["train"]
    words = shlex.split(commands["train"])  # the shell's words: the zoo evaluates each value as Python
    values = dict(w.split(":", 1) for w in words[words.index("--eval-env-kwargs") + 1 :])
    assert {k: eval(v) for k, v in values.items()} == eval_env_kwargs(hp)
    words = shlex.split(commands["record_video"])
    values = dict(w.split(":", 1) for w in words[words.index("--env-kwargs") + 1 :])
    assert {k: eval(v) for k, v in values.items()} == entry["env_kwargs"]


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


@pytest.mark.slow
def test_tiny_rl_zoo_train_enjoy_and_record_video_on_an_events_id(tmp_path):
    """The printed commands of an event-level entry, as a user runs them (tiny: 2 envs, 256
    decisions); enjoy without --no-render (headless: the human mode warns and shows nothing);
    record_video writes one frame per decision."""
    if importlib.util.find_spec("rl_zoo3") is None:
        pytest.skip("rl_zoo3 is not installed (the zoo extra)")
    pytest.importorskip("moviepy")
    commands = zoo_commands("example1", timesteps=256, decisions="event")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("DISPLAY", None)

    def run(name: str, *extra: str) -> subprocess.CompletedProcess:
        command = shlex.split(commands[name])
        command[0] = sys.executable
        out = subprocess.run([*command, *extra], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        return out

    train = run("train", "--eval-freq", "128", "--eval-episodes", "1", "--seed", "0", "--device", "cpu",
                "--num-threads", "1", "-params", "n_envs:2", "n_steps:64", "batch_size:64")  # fmt: skip
    assert "Episode length:" in train.stdout  # evaluated at the paper's 3 ms / 25 s, one decision a step
    run_dir = tmp_path / "logs" / "ppo" / "etc_gym-CenterManifoldExample1-Events-v0_1"
    assert (run_dir / "etc_gym-CenterManifoldExample1-Events-v0.zip").is_file()
    enjoy = run("enjoy", "-n", "30", "--deterministic", "--device", "cpu", "--num-threads", "1")
    assert "cannot open a window" in enjoy.stderr  # human mode, headless: one warning, no crash
    run("record_video", "-n", "30", "-o", str(tmp_path / "videos"), "--deterministic")
    (video,) = (tmp_path / "videos").glob("*.mp4")
    from moviepy import VideoFileClip

    with VideoFileClip(str(video)) as clip:
        assert clip.n_frames == 31 and clip.fps == 4  # the first frame and one per decision
    assert video.stat().st_size > 10_000
