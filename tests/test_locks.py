"""One writer per run folder: a training run or a sweep holds a lock on its folder; a
second writer refuses with the holder's pid and host; a lock whose holder died (``kill -9``) is
taken over with a note."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from etc_gym.agents import train_trigger
from etc_gym.agents.train_settings import QUIET, TrainSettings
from etc_gym.cli import main
from etc_gym.experiments.sweep import expand_grid, run_trials
from etc_gym.locks import LOCK_NAME, FolderLock, FolderLockedError, read_holder
from etc_gym.plants import get_plant

pytestmark = pytest.mark.faults

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE1 = get_plant("example1")


def test_second_writer_refuses_with_the_holder_named(tmp_path):
    with FolderLock(tmp_path / "run", "training run") as lock:
        holder = read_holder(lock.path)
        assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
        assert holder["purpose"] == "training run"
        with pytest.raises(FolderLockedError, match=rf"in use by another training run \(pid {os.getpid()} on host"):
            FolderLock(tmp_path / "run", "sweep").acquire()
    # Released: the next writer takes it without a stale-lock note.
    with FolderLock(tmp_path / "run") as again:
        assert again.took_over is None


def test_lock_of_a_killed_process_is_stale_and_taken_over(tmp_path):
    folder = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from etc_gym.locks import FolderLock; "
            f"FolderLock({str(folder)!r}, 'training run').acquire(); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderLockedError, match=f"pid {holder.pid}"):
            FolderLock(folder).acquire()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
    assert read_holder(folder / LOCK_NAME)["pid"] == holder.pid  # the dead holder's file is still there
    lock = FolderLock(folder, "training run").acquire()
    try:
        assert lock.took_over is not None and lock.took_over["pid"] == holder.pid
        assert f"stale lock of training run (pid {holder.pid}" in (lock.stale_note() or "")
        assert read_holder(lock.path)["pid"] == os.getpid()
    finally:
        lock.release()


def test_a_hand_written_lock_file_without_flock_is_stale(tmp_path):
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": 999999, "host": "elsewhere", "purpose": "sweep"}))
    with FolderLock(tmp_path) as lock:
        assert lock.took_over is not None and lock.took_over["host"] == "elsewhere"


def test_training_run_and_cli_refuse_a_busy_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "run"
    with FolderLock(run, "training run"):
        with pytest.raises(FolderLockedError, match="in use by another training run"):
            train_trigger(EXAMPLE1, out_dir=run, settings=TrainSettings(total_timesteps=64), report=QUIET)
        assert main(["train", "--out", str(run), "--timesteps", "64", "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and "in use by another training run" in err and "Traceback" not in err
        assert sorted(p.name for p in run.iterdir()) == [LOCK_NAME]  # the second run wrote nothing


def test_sweep_and_sweep_cli_refuse_a_busy_folder(tmp_path, capsys):
    trials = expand_grid(plants=[EXAMPLE1], rules=["sigma_sf"], sigma_factors=[1.0], eval_states=1, horizon=0.5)
    sweep = tmp_path / "sweep"
    with FolderLock(sweep, "sweep"):
        with pytest.raises(FolderLockedError, match="in use by another sweep"):
            run_trials(trials, [EXAMPLE1], sweep, progress=False)
        argv = ["sweep", "--rules", "sigma_sf", "--sigma-factors", "1", "--update-cost-factors", "--eval-states", "1"]
        assert main([*argv, "--horizon", "0.5", "--out", str(sweep), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "error: " in err and "in use by another sweep" in err and "Traceback" not in err
    assert not (sweep / "trials").exists()
