"""``kill -9`` of a training run: no lost finished work, no orphan, no leftover temp file.

A training run (Example 1, a budget it would need minutes for, a checkpoint and an evaluation every
512 steps) runs in a subprocess; once its checkpoint holds two evaluations it gets ``kill -9``. The
checkpoint and the best trigger it wrote must still load, the run's folder lock must be stale (not
held by a dead process), no process of the run may survive, and ``resume`` must continue from the
checkpoint (its learning curve kept point for point), reach the asked step count and leave no
temporary file of the interrupted writes behind.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from etc_gym.agents import load_trigger, train_trigger
from etc_gym.agents.checkpoint import read_run_state
from etc_gym.agents.train_settings import QUIET, TrainSettings
from etc_gym.agents.training import BEST_FILE, CHECKPOINT_FILE
from etc_gym.atomic import _TEMP_NAME
from etc_gym.plants import get_plant

pytestmark = pytest.mark.faults

ROOT = Path(__file__).resolve().parents[1]
ROLLOUT = 512  # n_envs * n_steps below: checkpoints and evaluations fall on rollout boundaries
SETTINGS = dict(
    total_timesteps=10_000_000,  # never reached: the run is killed
    n_envs=4,
    n_steps=128,
    batch_size=256,
    eval_freq=ROLLOUT,
    checkpoint_freq=ROLLOUT,
    eval_horizon=1.0,
    n_validation_states=2,
)
SCRIPT = f"""
import sys
from etc_gym.agents import train_trigger
from etc_gym.agents.train_settings import QUIET, TrainSettings
from etc_gym.agents.hyperparams import HYPERPARAMS
from etc_gym.plants import get_plant
hp = HYPERPARAMS["example1"].with_overrides(**{SETTINGS!r})
train_trigger(get_plant("example1"), out_dir=sys.argv[1], seed=5, settings=TrainSettings(hyperparams=hp), report=QUIET)
"""


def _processes_naming(text: str) -> list[int]:
    """Live (non-zombie) processes whose command line contains ``text``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if text.encode() not in (entry / "cmdline").read_bytes():
                continue
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            found.append(int(entry.name))
    return found


def _evaluations_in_checkpoint(run: Path) -> int:
    try:
        return len(read_run_state(run / CHECKPOINT_FILE).curve)
    except Exception:  # noqa: BLE001 - not written yet (the loop polls)
        return 0


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_training_loses_no_finished_work_and_resume_continues(tmp_path):
    run = tmp_path / "run-under-kill"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(run)], cwd=ROOT)
    try:
        deadline = time.monotonic() + 240
        while _evaluations_in_checkpoint(run) < 2:
            assert proc.poll() is None, f"training exited early with {proc.returncode}"
            assert time.monotonic() < deadline, "no second checkpoint within 240 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    time.sleep(0.2)
    assert _processes_naming(str(run)) == []  # nothing of the run survives it

    # Finished work is intact: the checkpoint (the last one written) and the best trigger load.
    state = read_run_state(run / CHECKPOINT_FILE)
    kept = state.curve
    assert len(kept) >= 2 and [p["timesteps"] for p in kept] == [ROLLOUT * (i + 1) for i in range(len(kept))]
    assert load_trigger(run / BEST_FILE).plant.name == "example1"

    # What an interrupted write leaves (the kill may or may not have hit one): the next run removes it.
    (run / f".{CHECKPOINT_FILE}.k9abcdef.tmp").write_bytes(b"half a checkpoint")
    total = ROLLOUT * (len(kept) + 2)
    resumed = train_trigger(
        get_plant("example1"), out_dir=run, settings=TrainSettings(total_timesteps=total), resume=True, report=QUIET
    )
    assert not resumed.interrupted and resumed.timesteps == total
    assert resumed.curve[: len(kept)] == kept  # the learning curve continues, point for point
    assert [p["timesteps"] for p in resumed.curve] == [ROLLOUT * (i + 1) for i in range(total // ROLLOUT)]
    assert [p.name for p in run.rglob("*") if _TEMP_NAME.match(p.name)] == []
