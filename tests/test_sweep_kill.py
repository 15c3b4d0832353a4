"""Sweeps whose workers die with them (no orphan process after ``kill -9``) and a Ray address that cannot be reached.

A sweep runs in a subprocess (``etc_gym.cli.main(["sweep", ...])``, analytic trials made slow by a
long evaluation horizon); once its worker processes exist and a first trial has finished, the
sweep gets ``kill -9``. No worker may survive it, and the same command afterwards must keep the
finished trial, leave no temporary file and finish the others.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from etc_gym.atomic import remove_stale_temp_files
from etc_gym.cli import main
from etc_gym.experiments import sweep
from etc_gym.experiments.sweep import Trial, run_trials
from etc_gym.experiments.sweep.backends import _die_with_parent
from etc_gym.plants import get_plant

pytestmark = pytest.mark.faults

ROOT = Path(__file__).resolve().parents[1]
LINUX = sys.platform.startswith("linux")


def _children(pid: int) -> set[int]:
    """Pids whose parent is ``pid`` (from /proc: psutil is not a dependency)."""
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
        except OSError:
            continue
        for line in status.splitlines():
            if line.startswith("PPid:"):
                if int(line.split()[1]) == pid:
                    found.add(int(entry.name))
                break
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited; only its parent (init here) has not reaped it yet


def _is_worker(pid: int) -> bool:
    try:
        return b"multiprocessing" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _argv(out: Path, horizon: float) -> list[str]:
    argv = ["sweep", "--plants", "example1", "--rules", "sigma_sf", "--sigma-factors", "0.5", "1", "2"]
    argv += ["--update-cost-factors", "--seeds", "0", "--horizon", str(horizon), "--eval-states", "0"]
    return [*argv, "--workers", "2", "--out", str(out), "--no-progress"]


@pytest.mark.slow
@pytest.mark.skipif(not LINUX, reason="reads /proc")
def test_kill_9_of_a_sweep_kills_its_workers_and_the_rerun_finishes_the_trials(tmp_path):
    out = tmp_path / "sweep"
    horizon = 8.0  # about 1.3 s per trial on one core
    code = f"import sys; from etc_gym.cli import main; sys.exit(main({_argv(out, horizon)!r}))"
    parent = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        workers: set[int] = set()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and parent.poll() is None:
            workers |= {pid for pid in _children(parent.pid) if _is_worker(pid)}
            if len(workers) >= 2 and list((out / "trials").glob("*.json")):
                break
            time.sleep(0.05)
        assert parent.poll() is None, "the sweep ended before it could be killed: make the trials slower"
        assert len(workers) >= 2, f"no workers seen: {workers}"
        finished = {p.name for p in (out / "trials").glob("*.json")}
        parent.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        parent.wait(10)
        while time.monotonic() - killed < 5 and any(_alive(pid) for pid in workers):
            time.sleep(0.01)
        survivors = [pid for pid in workers if _alive(pid)]
        print(f"workers gone {time.monotonic() - killed:.3f} s after kill -9 of the sweep")
    finally:
        if parent.poll() is None:
            parent.kill()
    for pid in survivors:  # do not leave them running if the test fails
        os.kill(pid, signal.SIGKILL)
    assert not survivors, f"workers {survivors} outlived the killed sweep"
    # A dead worker writes nothing more.
    time.sleep(0.5)
    assert {p.name for p in (out / "trials").glob("*.json")} >= finished

    (out / "trials" / ".left.json.abcd1234.tmp").write_text("{")  # as a write killed mid-way leaves it
    assert main(_argv(out, horizon)) == 0
    records = [json.loads(p.read_text()) for p in (out / "trials").glob("*.json")]
    assert len(records) == 3 and all(r["status"] == "ok" for r in records)
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")], "temporary files left over"
    # The trials finished before the kill were kept, not run again.
    trials = [Trial.from_dict(r["trial"]) for r in records]
    result = run_trials(trials, [get_plant("example1")], out, workers=1, progress=False)
    assert result.ran == [] and len(result.skipped) == 3
    assert finished


@pytest.mark.slow
@pytest.mark.skipif(not LINUX, reason="prctl(PR_SET_PDEATHSIG)")
def test_a_worker_whose_parent_already_died_exits_at_once(tmp_path):
    # The race of the initializer: the parent died before prctl, so the kernel will send nothing.
    code = (
        "import os, sys, time; sys.path.insert(0, sys.argv[1]);"
        "from etc_gym.experiments.sweep.backends import _die_with_parent;"
        "_die_with_parent(os.getppid() + 1); time.sleep(30)"
    )
    start = time.monotonic()
    child = subprocess.run([sys.executable, "-c", code, str(ROOT)], timeout=20)
    assert child.returncode == 1 and time.monotonic() - start < 15


def test_initializer_keeps_a_worker_whose_parent_lives():
    _die_with_parent(os.getppid())  # no exit: the parent (pytest's parent) is alive


def test_temp_files_of_interrupted_writes_are_removed_and_nothing_else(tmp_path):
    stale = [tmp_path / ".a.json.k3j2h1g0.tmp", tmp_path / "sub" / ".pareto.png.abcdefgh.png"]
    kept = [tmp_path / ".etc-gym.lock", tmp_path / "a.json", tmp_path / ".hidden.txt", tmp_path / ".x.json.short.tmp"]
    for path in stale + kept:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("x")
    assert sorted(remove_stale_temp_files(tmp_path)) == sorted(stale)
    assert all(p.exists() for p in kept)


# -- Ray at an unreachable address --------------------------------------------------------------------
@pytest.mark.parametrize("address", ["127.0.0.1:1", "ray://127.0.0.1:1", "192.0.2.1:6379"])
def test_ray_sweep_at_an_unreachable_address_fails_within_the_timeout(address, tmp_path, capsys):
    pytest.importorskip("ray.tune", reason='Ray Tune is not installed (pip install "etc-gym[ray]")')
    argv = [*_argv(tmp_path, 1.0)[1:], "--backend", "ray", "--address", address, "--ray-timeout", "1"]
    start = time.monotonic()
    assert sweep.main(argv) == 2
    elapsed = time.monotonic() - start
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "cannot reach the Ray cluster" in err and address in err
    assert elapsed < 10, f"took {elapsed:.1f} s"
    print(f"{address}: error after {elapsed:.2f} s")


def test_ray_address_probe_waits_at_most_the_timeout(monkeypatch):
    # Here an unroutable address fails at once (no route); where packets are dropped the TCP
    # connect is what waits, and it is given the timeout.
    from etc_gym.experiments.sweep import backends

    seen = {}

    def dropped(address, timeout):
        seen.update(address=address, timeout=timeout)
        raise TimeoutError("timed out")

    monkeypatch.setattr(backends.socket, "create_connection", dropped)
    with pytest.raises(ConnectionError, match=r"'head:6379' within 2.5 s \(timed out\)"):
        backends._check_ray_address("head:6379", 2.5)
    assert seen == {"address": ("head", 6379), "timeout": 2.5}
    backends._check_ray_address("auto", 2.5)  # left to Ray
    assert seen["address"] == ("head", 6379)
