"""Backends: local worker processes and Ray Tune trials, both calling :func:`~etc_gym.experiments.sweep.trials.run_trial`."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import json
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from etc_gym.atomic import remove_stale_temp_files
from etc_gym.checks import positive_integer, positive_number
from etc_gym.errors import EtcGymError, InvalidInputError
from etc_gym.experiments.sweep.grid import Trial
from etc_gym.experiments.sweep.reaper import start_reaper, stop_reaper
from etc_gym.experiments.sweep.trials import (
    THREAD_VARS,
    failure_record,
    json_safe,
    read_record,
    record_path,
    run_trial,
    write_record,
)
from etc_gym.interrupts import completed_interruptibly, immediate_interrupts
from etc_gym.locks import FolderLock
from etc_gym.plants.numeric import Plant

__all__ = ["SweepResult", "run_trials", "RAY_CONNECT_TIMEOUT_S"]


class RayUnavailableError(EtcGymError, RuntimeError):
    """The ray backend was asked for but Ray Tune is not installed."""


class ClusterUnreachableError(EtcGymError, ConnectionError):
    """The Ray cluster at the given address does not answer."""


RAY_CONNECT_TIMEOUT_S = 30.0
"""How long a sweep waits for the Ray cluster at ``address`` before it fails (seconds)."""
MAX_CONNECT_TIMEOUT_S = 3600.0
"""Longest wait for a Ray cluster (an hour; a socket takes no infinite timeout)."""
MAX_WORKERS = 4096
"""Most local worker processes, or CPUs per Ray trial (more than any one machine has cores)."""

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_WATCHDOG_PERIOD_S = 0.5


def _die_with_parent(parent_pid: int) -> None:
    """Worker initializer: the worker ends when the sweep process ``parent_pid`` dies, however it dies.

    On Linux the kernel sends the worker SIGKILL when its parent dies (``prctl(PR_SET_PDEATHSIG)``),
    ``kill -9`` of the parent included; the parent may have died before that call, so the parent pid
    is checked after it. Elsewhere (macOS, BSD) a daemon thread polls the parent pid and ends the
    worker when it changes (the worker was handed to another process: its parent is gone).
    """
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
            if os.getppid() != parent_pid:  # died before prctl: the kernel will send nothing
                os._exit(1)
            return
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="etc-gym-parent-watchdog", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(_WATCHDOG_PERIOD_S)
    os._exit(1)  # the parent is gone: no one will read this worker's result


def _usable_cores() -> int:
    """Cores this process may run on (the affinity mask, which containers and taskset narrow)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _progress(total: int, desc: str) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="trial", disable=total == 0)


def _run_local(
    trials: Sequence[Trial],
    plants: dict[str, Plant],
    out_dir: Path,
    handle: Callable[[dict[str, Any]], None],
    workers: int,
) -> None:
    """Run ``trials`` in ``workers`` spawned processes and ``handle`` each record as it arrives."""
    context = multiprocessing.get_context("spawn")  # no state (torch threads, plants) shared with us
    # Workers die with this process (any signal, kill -9 included) instead of running on orphaned.
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_die_with_parent, initargs=(os.getpid(),)
    )
    try:
        with _single_threaded_children():  # workers start on submit
            futures = {
                pool.submit(run_trial, trial.to_dict(), plants[trial.plant], str(out_dir)): trial for trial in trials
            }
        for future in completed_interruptibly(futures):
            try:
                record = future.result()
            except Exception as exc:  # noqa: BLE001 - the worker died (crash, killed): record it
                record = failure_record(futures[future], f"worker process failed: {type(exc).__name__}: {exc}")
                write_record(out_dir, record)
            handle(record)
    except BaseException:
        # Ctrl-C: drop the queued trials and stop the running ones (their records are not written,
        # so the next run does them again) instead of waiting for the whole queue.
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        raise
    pool.shutdown(wait=True)


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Children started inside inherit one BLAS/OpenMP thread (set before they import numpy)."""
    saved = {var: os.environ.get(var) for var in THREAD_VARS}
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def _check_ray_address(address: str | None, timeout: float) -> None:
    """Fail at once, not after Ray's own minute-long retries, when ``host:port`` takes no connection.

    ``address`` forms ``host:port`` and ``ray://host:port`` are probed with a TCP connection of at
    most ``timeout`` seconds; other forms (None, ``"auto"``, ``"local"``) are left to Ray.

    :raises ConnectionError: nothing accepts connections at the address within ``timeout``.
    """
    if address is None:
        return
    target = address[len("ray://") :] if address.startswith("ray://") else address
    if "://" in target or "/" in target:
        return
    host, sep, port_text = target.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        return
    host = host.strip("[]")  # [::1]:6379
    try:
        with socket.create_connection((host, int(port_text)), timeout=timeout):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise ClusterUnreachableError(
            f"cannot reach the Ray cluster at {address!r} within {timeout:g} s ({reason}); "
            "is Ray running there (ray start --head) and the port open?"
        ) from exc


def _tune_trainable(config: dict[str, Any], plants: dict[str, Plant]) -> None:
    """Ray Tune function trainable: :func:`run_trial` and one report of its record."""
    from ray import tune

    record = run_trial(config["trial"], plants[config["trial"]["plant"]], config["out_dir"])
    # The record travels back as one JSON string so Tune does not flatten or alter it; the
    # driver writes it too, so it lands in ``out_dir`` even when this node cannot see that folder.
    tune.report({"record": json.dumps(json_safe(record)), "ok": record["status"] == "ok"})


def _run_ray(
    trials: Sequence[Trial],
    plants: dict[str, Plant],
    out_dir: Path,
    handle: Callable[[dict[str, Any]], None],
    address: str | None,
    cpus_per_trial: float,
    connect_timeout: float = RAY_CONNECT_TIMEOUT_S,
) -> None:
    """Run ``trials`` as Ray Tune trials and ``handle`` each record as it arrives.

    Uses the running Ray session if there is one, else connects to ``address`` (or starts Ray on
    this machine when ``address`` is None) and shuts it down at the end.  A Ray started here is
    watched by :mod:`etc_gym.experiments.sweep.reaper`: its helper processes end with this one,
    even after ``kill -9``.
    """
    try:
        import ray
        from ray import tune
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RayUnavailableError('the ray backend needs Ray Tune: pip install "etc-gym[ray]"') from exc

    done: set[str] = set()

    class WriteRecords(tune.Callback):
        """Writes each record on the driver the moment Tune reports it (resumable on interrupt)."""

        def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info: Any) -> None:
            if "record" not in result:  # a result Tune fills in itself
                return
            record = json.loads(result["record"])
            if record["trial_id"] not in done:
                done.add(record["trial_id"])
                write_record(out_dir, record)
                handle(record)

    started_here = not ray.is_initialized()
    reaper = None
    if started_here:
        _check_ray_address(address, connect_timeout)
        if address is None:  # Ray started on this machine: its helpers end with this process (kill -9 too)
            reaper = start_reaper()
        try:
            ray.init(address=address, include_dashboard=False)
        except BaseException:
            stop_reaper(reaper)
            raise
    try:
        tuner = tune.Tuner(
            tune.with_resources(tune.with_parameters(_tune_trainable, plants=plants), {"cpu": cpus_per_trial}),
            param_space={
                "trial": tune.grid_search([trial.to_dict() for trial in trials]),
                "out_dir": str(out_dir),
            },
            tune_config=tune.TuneConfig(
                trial_dirname_creator=lambda t: Trial.from_dict(t.config["trial"]).trial_id,
                reuse_actors=True,
            ),
            run_config=tune.RunConfig(
                name=f"sweep-{time.strftime('%Y%m%d-%H%M%S')}",
                storage_path=str(out_dir / "ray_results"),
                failure_config=tune.FailureConfig(max_failures=0),
                callbacks=[WriteRecords()],
                verbose=0,
            ),
        )
        with immediate_interrupts():  # Tune blocks for the whole sweep and has no safe points of ours
            results = tuner.fit()
        # ResultGrid is a sequence by __len__/__getitem__ only (not typed as iterable), so index it.
        # A trial with neither record nor error was stopped (Ctrl-C): run it next time.
        for i in range(len(results)):
            result = results[i]
            if result.config is None:  # Tune gives every result of a Tuner its trial's config
                raise RuntimeError(f"ray result {i} has no config: its trial is unknown")
            trial = Trial.from_dict(result.config["trial"])
            if trial.trial_id not in done and result.error is not None:  # the worker died: Tune's error
                done.add(trial.trial_id)
                record = failure_record(trial, f"ray trial failed: {result.error}")
                write_record(out_dir, record)
                handle(record)
    finally:
        if started_here:
            ray.shutdown()
            stop_reaper(reaper)


@dataclass
class SweepResult:
    """What :func:`run_trials` did.

    :param records: the record of every trial of the sweep (run now or earlier), in grid order
        (without trials stopped before they finished).
    :param ran: ids of the trials run now.
    :param skipped: ids of the trials skipped because an ``ok`` record already existed.
    :param wall_time_s: wall time of this call.
    """

    records: list[dict[str, Any]]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    wall_time_s: float = 0.0

    @property
    def failed(self) -> list[dict[str, Any]]:
        """Records of the failed trials."""
        return [r for r in self.records if r["status"] != "ok"]


def run_trials(
    trials: Sequence[Trial],
    plants: Sequence[Plant],
    out_dir: Path | str,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    cpus_per_trial: float = 1.0,
    progress: bool = True,
    connect_timeout: float = RAY_CONNECT_TIMEOUT_S,
) -> SweepResult:
    """Run every trial that has no ``ok`` record under ``out_dir`` yet.

    :param trials: trials to run (:func:`expand_grid`).
    :param plants: the plants of the trials (each trial names its plant; the objects travel to
        the workers).
    :param out_dir: sweep folder; records go to ``<out_dir>/trials/``.
    :param backend: ``"local"`` (worker processes) or ``"ray"`` (Ray Tune trials).
    :param workers: local worker processes (default: one per core, at most one per trial).
    :param address: Ray cluster address (``"auto"``, ``"ray://host:10001"``, ...); None starts
        Ray on this machine unless a Ray session is already initialized.
    :param cpus_per_trial: CPUs Ray reserves for each trial.
    :param progress: show a progress bar.
    :param connect_timeout: seconds to wait for a Ray cluster at a ``host:port`` address.
    :raises ValueError: on an unknown backend or a bad number of workers.
    :raises ConnectionError: nothing answers at the Ray ``address`` within ``connect_timeout``.
    :raises etc_gym.locks.FolderLockedError: another sweep (or run) is writing to ``out_dir``.
    """
    if backend not in ("local", "ray"):
        raise InvalidInputError(f"backend must be 'local' or 'ray', got {backend!r}")
    if workers is not None:
        positive_integer(workers, "workers", maximum=MAX_WORKERS)
    positive_number(connect_timeout, "connect_timeout (seconds)", maximum=MAX_CONNECT_TIMEOUT_S)
    positive_number(cpus_per_trial, "cpus_per_trial", maximum=MAX_WORKERS)
    ids = [t.trial_id for t in trials]
    if len(set(ids)) != len(ids):
        raise InvalidInputError("duplicate trials in the sweep")
    by_name = {plant.name: plant for plant in plants}
    missing = sorted({t.plant for t in trials} - set(by_name))
    if missing:
        raise InvalidInputError(f"no plant object given for the trials of {missing}; pass them in plants=")
    start = time.perf_counter()
    out_dir = Path(out_dir).resolve()
    with FolderLock(out_dir, "sweep"):  # one sweep per folder: a second one refuses at once
        (out_dir / "trials").mkdir(parents=True, exist_ok=True)
        remove_stale_temp_files(out_dir / "trials")  # of writes a kill -9 interrupted; we hold the lock
        remove_stale_temp_files(out_dir, recursive=False)

        records: dict[str, dict[str, Any]] = {}
        todo: list[Trial] = []
        for trial in trials:
            previous = read_record(record_path(out_dir, trial))
            if previous is not None and previous.get("status") == "ok":
                records[trial.trial_id] = previous
            else:
                todo.append(trial)
        skipped = [t for t in ids if t in records]

        if todo:
            bar = _progress(len(todo), f"sweep ({backend})") if progress else None

            def handle(record: dict[str, Any]) -> None:
                records[record["trial_id"]] = record
                if bar is not None:
                    bar.update(1)
                    if record["status"] != "ok":
                        bar.write(f"trial {record['trial_id']} failed: {record['error']}")

            try:
                if backend == "local":
                    _run_local(todo, by_name, out_dir, handle, workers or min(_usable_cores(), len(todo)))
                else:
                    _run_ray(todo, by_name, out_dir, handle, address, cpus_per_trial, connect_timeout)
            finally:
                if bar is not None:
                    bar.close()
        return SweepResult(
            records=[records[i] for i in ids if i in records],  # a trial stopped by Ctrl-C under Ray has none
            ran=[t.trial_id for t in todo],
            skipped=skipped,
            wall_time_s=time.perf_counter() - start,
        )
