"""Ray's helper processes end with the sweep that started them, ``kill -9`` of the sweep included.

``ray.init`` on this machine starts Ray's processes under the sweep process: the GCS server and
the raylet (which end with it) and, under the raylet, ``ray::DashboardAgent`` and
``ray::RuntimeEnvAgent``, which outlive a sweep killed with ``kill -9`` by half a minute or more
(they wait for Ray's own liveness checks and ignore SIGTERM meanwhile).

:func:`start_reaper` starts a small watcher process before ``ray.init``.  It notes, every
:data:`POLL_S` seconds, every descendant of the sweep process (pid and start time, from
``/proc``), and waits on a pipe whose other end only the sweep holds.  When the pipe closes (the
sweep ended, however it ended) it sends SIGTERM, then after :data:`GRACE_S` seconds SIGKILL, to
each noted process that still runs; the start time guards against a pid reused meanwhile.

A process started in the last instant before a ``kill -9`` (a Ray worker the raylet was spawning)
may not have been noted yet, and the raylet dies with the sweep, so it is no longer a descendant
either.  Every Ray process inherits the sweep's environment, so :func:`start_reaper` puts a
one-off token in it (:data:`MARKER`); at the end the watcher also notes every process whose
initial environment (``/proc/<pid>/environ``) carries that token.  Only processes that started
after the watcher and either descend from the sweep or carry its token are touched.  Linux only
(elsewhere no watcher starts).

The watcher runs this file by its path in Python's isolated mode, so it imports the standard
library only (importing the package took 2-4 s, long enough under load for a sweep killed early to
leave Ray's helpers unnoted), and :func:`start_reaper` waits for its first note (a byte on its
stdout) before it returns, so Ray starts only once the watcher is watching.
"""

from __future__ import annotations

import os
import secrets
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

__all__ = [
    "start_reaper",
    "stop_reaper",
    "descendants",
    "POLL_S",
    "GRACE_S",
    "READY",
    "READY_TIMEOUT_S",
    "MARKER",
    "marked",
]

POLL_S = 0.2
"""Seconds between two notes of the sweep's descendants."""
GRACE_S = 1.0
"""Seconds between SIGTERM and SIGKILL of a noted process that still runs."""


def _stat(pid: int) -> tuple[int, int, str] | None:
    """``(parent pid, start time, state)`` of ``pid`` from ``/proc/<pid>/stat``, or None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), int(fields[19]), fields[0]


def descendants(root: int) -> dict[int, int]:
    """Every live descendant of ``root``: pid -> start time (clock ticks since boot)."""
    children: dict[int, list[int]] = {}
    starts: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        info = _stat(int(entry.name))
        if info is None or info[2] == "Z":
            continue
        children.setdefault(info[0], []).append(int(entry.name))
        starts[int(entry.name)] = info[1]
    found: dict[int, int] = {}
    todo = list(children.get(root, []))
    while todo:
        pid = todo.pop()
        if pid not in found:
            found[pid] = starts[pid]
            todo.extend(children.get(pid, []))
    return found


def _still_running(pid: int, start: int) -> bool:
    info = _stat(pid)
    return info is not None and info[1] == start and info[2] != "Z"


def _end(noted: dict[int, int]) -> None:
    """SIGTERM, then SIGKILL after the grace period, to every noted process still running."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        running = {pid: start for pid, start in noted.items() if _still_running(pid, start)}
        for pid in running:
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        if not running:
            return
        deadline = time.monotonic() + GRACE_S
        while time.monotonic() < deadline and any(_still_running(p, s) for p, s in running.items()):
            time.sleep(0.05)


MARKER = "ETC_GYM_RAY_SWEEP"
"""The environment variable whose one-off value marks the processes Ray starts for one sweep."""
READY = b"r"
"""The byte the watcher writes once it has made its first note."""
READY_TIMEOUT_S = 60.0
"""Seconds :func:`start_reaper` waits for the watcher's first note before it gives up on it."""


def marked(token: str) -> dict[int, int]:
    """Every live process whose initial environment sets :data:`MARKER` to ``token``: pid -> start time."""
    needle = f"{MARKER}={token}".encode()
    found: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes()
        except OSError:  # gone, or another user's
            continue
        info = _stat(int(entry.name))
        if info is not None and info[2] != "Z" and needle in environ.split(b"\0"):
            found[int(entry.name)] = info[1]
    return found


def watch(sweep_pid: int, pipe_fd: int = 0, ready_fd: int | None = None, token: str | None = None) -> None:
    """The watcher's loop (see the module docstring); returns once the noted processes are ended.

    ``ready_fd``, if given, receives :data:`READY` after the first note and is then closed; with a
    ``token``, the processes marked with it are noted at the end too.
    """
    me = os.getpid()
    own = _stat(me)
    born = own[1] if own is not None else 0  # only processes started after the watcher are Ray's
    noted: dict[int, int] = {}
    while True:
        noted.update({pid: start for pid, start in descendants(sweep_pid).items() if pid != me and start >= born})
        if ready_fd is not None:
            os.write(ready_fd, READY)
            os.close(ready_fd)
            ready_fd = None
        readable, _, _ = select.select([pipe_fd], [], [], POLL_S)
        if readable and not os.read(pipe_fd, 1024):  # end of file: the sweep is gone or done
            break
        if os.getppid() != sweep_pid:  # the sweep is gone (this process was handed to another parent)
            break
    if token is not None:
        noted.update({pid: start for pid, start in marked(token).items() if pid != me and start >= born})
    _end(noted)


def start_reaper() -> subprocess.Popen | None:
    """Start the watcher of this process's descendants (None where ``/proc`` is missing).

    Sets :data:`MARKER` in this process's environment, for the processes it starts from now on
    (:func:`stop_reaper` removes it).
    """
    if not sys.platform.startswith("linux"):
        return None
    token = f"{os.getpid()}-{secrets.token_hex(8)}"
    os.environ[MARKER] = token
    reaper = subprocess.Popen(
        [sys.executable, "-I", str(Path(__file__).resolve()), str(os.getpid()), token],  # the standard library only
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        start_new_session=True,  # Ctrl-C of the terminal stops the sweep, not its watcher
    )
    assert reaper.stdout is not None
    readable, _, _ = select.select([reaper.stdout], [], [], READY_TIMEOUT_S)
    first = os.read(reaper.stdout.fileno(), 1) if readable else b""
    reaper.stdout.close()
    if first != READY:
        # imported here, not at the top: the watcher runs this file with the standard library only
        from etc_gym.errors import EtcGymError

        stop_reaper(reaper)
        raise EtcGymError(
            f"the watcher of Ray's helper processes did not start within {READY_TIMEOUT_S:.0f} s "
            f"(exit code {reaper.returncode}); without it a killed sweep would leave Ray's processes running"
        )
    return reaper


def stop_reaper(reaper: subprocess.Popen | None, timeout: float = 10.0) -> None:
    """Close the watcher's pipe (it ends what is left of Ray's processes) and wait for it."""
    if reaper is None:
        return
    os.environ.pop(MARKER, None)
    if reaper.stdin is not None:
        reaper.stdin.close()
    try:
        reaper.wait(timeout)
    except subprocess.TimeoutExpired:
        reaper.kill()
        reaper.wait()


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    watch(int(sys.argv[1]), ready_fd=1, token=sys.argv[2] if len(sys.argv) > 2 else None)
