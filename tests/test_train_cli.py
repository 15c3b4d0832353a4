"""train.py on bad input: a clear message and a non-zero exit, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from stable_baselines3 import PPO

from agents import LearnedTrigger
from etc_gym.envs.etc_env import EventTriggeredEnv

ROOT = Path(__file__).resolve().parents[1]


def run_train(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"},
    )


def assert_user_error(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    for fragment in fragments:
        assert fragment in proc.stderr, (fragment, proc.stderr)


@pytest.fixture(scope="module")
def example1_trigger(tmp_path_factory) -> Path:
    """An (untrained) Example 1 trigger file: enough to test loading and compatibility."""
    model = PPO("MlpPolicy", EventTriggeredEnv("example1"), n_steps=64, seed=0, device="cpu")
    path = tmp_path_factory.mktemp("model") / "trigger.zip"
    return LearnedTrigger(model, "example1", metadata={"update_cost": 0.01}).save(path)


def test_unknown_plant(tmp_path):
    proc = run_train("--plant", "pendulum", "--timesteps", "64", cwd=tmp_path)
    assert_user_error(proc, "unknown plant 'pendulum'", "example1")
    assert not (tmp_path / "runs").exists()


def test_missing_model(tmp_path):
    proc = run_train("evaluate", "--model", str(tmp_path / "nowhere.zip"), cwd=tmp_path)
    assert_user_error(proc, "no such file", "nowhere.zip")


def test_corrupt_model(tmp_path, example1_trigger):
    broken = tmp_path / "broken.zip"
    broken.write_bytes(example1_trigger.read_bytes()[:3000])
    proc = run_train("evaluate", "--model", str(broken), cwd=tmp_path)
    assert_user_error(proc, "broken.zip")
    not_a_model = tmp_path / "notes.zip"
    not_a_model.write_text("hello")
    assert_user_error(run_train("evaluate", "--model", str(not_a_model), cwd=tmp_path), "corrupt or not a zip")


def test_model_for_another_plant(tmp_path, example1_trigger):
    proc = run_train("evaluate", "--model", str(example1_trigger), "--plant", "mip", cwd=tmp_path)
    assert_user_error(proc, "trained for plant 'example1'", "8 entries", "'mip'", "16 entries")


def test_resume_without_checkpoint(tmp_path):
    proc = run_train("--resume", "--out", str(tmp_path / "fresh"), cwd=tmp_path)
    assert_user_error(proc, "no checkpoint")
