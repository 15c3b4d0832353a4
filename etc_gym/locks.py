"""One writer per folder: a lock file that names its holder and dies with it.

A training run (:func:`etc_gym.agents.train_trigger`), a sweep
(:func:`etc_gym.experiments.sweep.run_trials`), a reproduction
(:func:`etc_gym.experiments.reproduce.reproduce`), ``etc-gym evaluate`` and ``etc-gym
convert-trigger`` hold :class:`FolderLock` on their output folder while they write to it, so a
second writer on the same folder refuses at once (:class:`FolderLockedError`, which the command
line prints as ``error: ...``, exit 2) instead of mixing its files with the first one's.

The lock is ``<folder>/.etc-gym.lock``, held with ``flock`` (the kernel releases it when the
holder exits, however it ends, ``kill -9`` included) and holding the holder's pid, host, start
time and command in JSON for the error message.  A lock file whose ``flock`` is free is stale
(its holder is gone) and is taken over, with a note naming the old holder.  The file itself is
left in place after a run (removing it would race with a waiting writer).

The lock file is created exclusively (``O_CREAT | O_EXCL``) and an existing one is opened with
``O_NOFOLLOW``: a lock path that is a symbolic link, a hard link to another file (more than one
link) or not a regular file is refused (:class:`UnsafeLockFileError`) and nothing is written
through it, so a planted link cannot make a run overwrite a file outside its folder.

A command that writes more than one step's files into a folder holds the lock for the whole
command: ``etc-gym train`` takes it before training and keeps it through the comparison and
its files (passing it to :func:`~etc_gym.agents.train_trigger` as ``folder_lock``).

Locks are advisory and need ``fcntl`` (POSIX); on a file system without ``flock`` support, or
on Windows, no lock is taken (a warning says so).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import stat
import sys
import time
import warnings
from pathlib import Path
from types import TracebackType
from typing import Any

from etc_gym.errors import EtcGymError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "FolderLock", "FolderLockedError", "UnsafeLockFileError", "read_holder"]

LOCK_NAME = ".etc-gym.lock"
_HOLDER_BYTES = 64 * 1024  # the holder's JSON is a few hundred bytes; more is not a lock file of ours
_NO_FOLLOW = getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)


class FolderLockedError(EtcGymError, RuntimeError):
    """Another process (named in the message) is writing to this folder."""


class UnsafeLockFileError(FolderLockedError):
    """The lock path is a symbolic link, a hard link or not a regular file: refused, nothing written through it."""


def _open_no_follow(path: Path, flags: int, mode: int = 0o644) -> int:
    """``os.open`` that never follows a symbolic link at ``path`` and accepts only a regular file
    with one link.

    :raises UnsafeLockFileError: a symbolic link, a hard link or not a regular file.
    """
    try:
        fd = os.open(path, flags | _NO_FOLLOW, mode)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.EMLINK) or os.path.islink(path):
            raise UnsafeLockFileError(
                f"{path} is a symbolic link; a lock file must be a regular file of its folder: remove the link "
                "(nothing was written through it)"
            ) from None
        raise
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        os.close(fd)
        what = "not a regular file" if not stat.S_ISREG(info.st_mode) else f"a file with {info.st_nlink} hard links"
        raise UnsafeLockFileError(
            f"{path} is {what}; a lock file must be a regular file of its folder with one link: remove it "
            "(nothing was written to it)"
        )
    return fd


def read_holder(lock_path: Path) -> dict[str, Any]:
    """The holder information of a lock file (empty if unreadable, a link or not a regular file)."""
    try:
        fd = _open_no_follow(Path(lock_path), os.O_RDONLY)
    except (OSError, FolderLockedError):
        return {}
    try:
        data = json.loads(os.read(fd, _HOLDER_BYTES) or b"{}")
    except (OSError, ValueError, RecursionError):
        return {}
    finally:
        os.close(fd)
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
        """Take the lock (see the class); returns self.

        :raises FolderLockedError: another process holds it.
        :raises UnsafeLockFileError: the lock path is a link or not a regular file.
        """
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this object")
        if fcntl is None:  # pragma: no cover - Windows
            warnings.warn("no fcntl on this platform: the run folder is not locked", stacklevel=2)
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                fd = _open_no_follow(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL)
            except FileExistsError:
                fd = _open_no_follow(self.path, os.O_RDWR)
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
                same = os.fstat(fd).st_ino == os.lstat(self.path).st_ino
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

    def is_lock_of(self, folder: Path | str) -> bool:
        """True if this is the lock of ``folder`` (the same folder, however its path is written)."""
        return os.path.realpath(self.folder) == os.path.realpath(folder)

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
