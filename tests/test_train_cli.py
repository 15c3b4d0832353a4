"""The command line (etc_gym.cli.main, behind train.py and etc-gym) on bad input: a clear message
and exit code 2, never a traceback; and train.py itself runs from the checkout."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import assert_user_error
from stable_baselines3 import PPO

from etc_gym.agents import LearnedTrigger
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.plants import get_plant

ROOT = Path(__file__).resolve().parents[1]


def run_train_script(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
    )


@pytest.fixture(scope="module")
def example1_trigger(tmp_path_factory) -> Path:
    """An (untrained) Example 1 trigger file: enough to test loading and compatibility."""
    plant = get_plant("example1")
    model = PPO("MlpPolicy", EventTriggeredEnv(plant), n_steps=64, seed=0, device="cpu")
    path = tmp_path_factory.mktemp("model") / "trigger.zip"
    return LearnedTrigger(model, plant, metadata={"update_cost": 0.01}).save(path)


def test_unknown_plant(cli, tmp_path):
    assert_user_error(cli("--plant", "pendulum", "--timesteps", "64"), "unknown plant 'pendulum'", "example1")
    assert_user_error(cli("train", "--plant", "pendulum"), "unknown plant 'pendulum'")
    assert not (tmp_path / "runs").exists()


def test_missing_model(cli, tmp_path):
    assert_user_error(cli("evaluate", "--model", str(tmp_path / "nowhere.zip")), "no such file", "nowhere.zip")


def test_corrupt_model(cli, tmp_path, example1_trigger):
    broken = tmp_path / "broken.zip"
    broken.write_bytes(example1_trigger.read_bytes()[:3000])
    assert_user_error(cli("evaluate", "--model", str(broken)), "broken.zip")
    not_a_model = tmp_path / "notes.zip"
    not_a_model.write_text("hello")
    assert_user_error(cli("evaluate", "--model", str(not_a_model)), "corrupt or not a zip")


def test_model_for_another_plant(cli, example1_trigger):
    assert_user_error(
        cli("evaluate", "--model", str(example1_trigger), "--plant", "mip"),
        "trained for plant 'example1'",
        "8 entries",
        "'mip'",
        "16 entries",
    )


def test_resume_without_checkpoint(cli, tmp_path):
    assert_user_error(cli("--resume", "--out", str(tmp_path / "fresh")), "no checkpoint")
    assert not (tmp_path / "fresh").exists()


@pytest.mark.slow
def test_train_py_runs_from_the_checkout(tmp_path):
    """``python train.py`` is a thin script over the same main: its help, and its exit code on a user error."""
    proc = run_train_script("--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage: train.py" in proc.stdout and "convert-trigger" in proc.stdout  # the commands
    proc = run_train_script("train", "--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage: train.py train" in proc.stdout and "--plant" in proc.stdout and "--resume" in proc.stdout
    proc = run_train_script("--plant", "pendulum", cwd=tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "error: " in proc.stderr and "unknown plant 'pendulum'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "runs").exists()
