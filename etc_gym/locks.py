"""One writer per folder: a lock file that names its holder and dies with it.

A training run (:func:`etc_gym.agents.train_trigger`) and a sweep
(:func:`etc_gym.experiments.sweep.run_trials`) hold :class:`FolderLock` on their output folder
while they write to it, so a second run or sweep on the same folder refuses at once
(:class:`FolderLockedError`, which the command line prints as ``error: ...``, exit 2) instead
of mixing its files with the first one's.

The lock is ``<folder>/.etc-gym.lock``, held with ``flock`` (the kernel releases it when the
holder exits, however it ends, ``kill -9`` included) and holding the holder's pid, host, start
time and command in JSON for the error message.  A lock file whose ``flock`` is free is stale
(its holder is gone) and is taken over, with a note naming the old holder.  The file itself is
left in place after a run (removing it would race with a waiting writer).

Locks are advisory and need ``fcntl`` (POSIX); on a file system without ``flock`` support, or
on Windows, no lock is taken (a warning says so).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
import warnings
from pathlib import Path
from types import TracebackType
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "FolderLock", "FolderLockedError", "read_holder"]

LOCK_NAME = ".etc-gym.lock"


class FolderLockedError(RuntimeError):
    """Another process (named in the message) is writing to this folder."""


def read_holder(lock_path: Path) -> dict[str, Any]:
    """The holder information of a lock file (empty if unreadable)."""
    try:
        data = json.loads(Path(lock_path).read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _describe(holder: dict[str, Any]) -> str:
    if not holder:
        return "a process that left no details"
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    command = holder.get("command") or "?"
    return f"{holder.get('purpose', 'a writer')} (pid {holder.get('pid', '?')} on host {holder.get('host', '?')}, since {when}: {command})"


def _alive(pid: Any) -> bool:
    """True if a process ``pid`` exists on this host (or its existence cannot be ruled out)."""
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. another user's process
        return True
    return True


class FolderLock:
    """Exclusive lock on an output folder (created if missing) for one writer; a context manager.

    :param folder: the folder.
    :param purpose: what the holder does (``"training run"``, ``"sweep"``), for messages.
    :raises FolderLockedError: on entry, if another process holds the lock.
    """

    def __init__(self, folder: Path | str, purpose: str = "writer") -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.purpose = purpose
        self.took_over: dict[str, Any] | None = None
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        """Take the lock (see the class); returns self."""
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this object")
        if fcntl is None:  # pragma: no cover - Windows
            warnings.warn("no fcntl on this platform: the run folder is not locked", stacklevel=2)
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                holder = read_holder(self.path)
                orphan = ""
                if holder.get("host") == socket.gethostname() and not _alive(holder.get("pid")):
                    orphan = f" (pid {holder.get('pid')} has exited, but a process it started still holds the lock)"
                raise FolderLockedError(
                    f"{self.folder} is in use by another {_describe(holder)}{orphan}; wait for it to end "
                    f"or choose another folder (the lock {self.path} is released when that process exits)"
                ) from None
            except OSError as exc:  # a file system without flock
                os.close(fd)
                warnings.warn(f"cannot lock {self.path} ({exc}): the folder is not locked", stacklevel=2)
                return self
            # The file may have been replaced between open and flock: hold the one at the path.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = read_holder(self.path)
        if previous:
            self.took_over = previous  # its flock was free: the holder is gone
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.time(),
            "purpose": self.purpose,
            "command": " ".join(sys.argv)[:500],
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        """Give the lock up (the file stays, emptied; a later writer takes it without a note)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        os.close(fd)  # releases the flock

    @property
    def held(self) -> bool:
        """True while this object holds the lock."""
        return self._fd is not None

    def stale_note(self) -> str | None:
        """A note naming the holder whose stale lock was taken over, or None."""
        if not self.took_over:
            return None
        return f"note: took over the stale lock of {_describe(self.took_over)} on {self.folder}: that process is gone"

    def __enter__(self) -> FolderLock:
        self.acquire()
        note = self.stale_note()
        if note:
            print(note, file=sys.stderr)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()
