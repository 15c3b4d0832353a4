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
its files (passing it to :func:`~etc_gym.agents.train_trigger` as ``folder_lock``), and takes the
lock of ``<run folder>/events`` at the same moment when it trains an event-level trigger there.

A folder inside a folder another process holds is refused too (``--out X/events`` while a run
writes ``X``): :meth:`FolderLock.acquire` looks at the lock file of every folder above the one it
locks and refuses if another process holds one (the locks this process holds itself are known,
:func:`held_folders`, so a command may lock a subfolder of its own folder).

What a lock file says about its holder is data from a file: its fields are range-checked and its
text shown with control characters escaped (a ``purpose`` holding ``ESC [2K`` and a carriage
return cannot forge a line on the terminal).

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

from etc_gym.checks import integer, real_number, short_repr
from etc_gym.errors import EtcGymError, InvalidInputError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "FolderLock", "FolderLockedError", "UnsafeLockFileError", "held_folders", "read_holder"]

LOCK_NAME = ".etc-gym.lock"
_HOLDER_BYTES = 64 * 1024  # the holder's JSON is a few hundred bytes; more is not a lock file of ours
_NO_FOLLOW = getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)
_MAX_PID = 2**31 - 1  # pid_t is a 32-bit signed integer
_MAX_TIME = 253_402_300_799.0  # the last second of year 9999, the largest time a date is printed for
_SHOWN_CHARS = 200  # characters of a holder's field in a message
_BUSY_RETRIES = 20  # a lock held with no details yet may be between its flock and its record (or probed)
_BUSY_WAIT_S = 0.01

_HELD: dict[str, FolderLock] = {}
"""The folders this process holds (real path -> lock): a subfolder of one of them may be locked."""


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


def _shown(value: Any, default: str = "?") -> str:
    """A holder's field for a message: plain printable text as it is (cut short), anything else as a
    shortened ``repr`` (control characters escaped)."""
    if value is None or value == "":
        return default
    if isinstance(value, str) and value.isprintable():
        return value if len(value) <= _SHOWN_CHARS else value[: _SHOWN_CHARS - 3] + "..."
    return short_repr(value, _SHOWN_CHARS)


def _when(started: Any) -> str:
    """The start time of a holder as a local date, or ``?`` for anything but a time of years 1970 to 9999."""
    try:
        seconds = real_number(started, "started", minimum=0.0, maximum=_MAX_TIME)
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(seconds))
    except (InvalidInputError, OverflowError, ValueError, OSError):
        return "?"


def _describe(holder: dict[str, Any]) -> str:
    if not holder:
        return "a process that left no details"
    return (
        f"{_shown(holder.get('purpose'), 'a writer')} (pid {_shown(holder.get('pid'))} on host "
        f"{_shown(holder.get('host'))}, since {_when(holder.get('started'))}: {_shown(holder.get('command'))})"
    )


def _pid(value: Any) -> int | None:
    """A holder's pid, or None for anything but an integer from 1 to the largest pid."""
    try:
        return integer(value, "pid", minimum=1, maximum=_MAX_PID)
    except InvalidInputError:
        return None


def _alive(value: Any) -> bool:
    """True if a process ``pid`` exists on this host (or its existence cannot be ruled out)."""
    pid = _pid(value)
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. another user's process
        return True
    return True


def held_folders() -> list[Path]:
    """The folders this process holds a :class:`FolderLock` on (their real paths)."""
    return [Path(folder) for folder in _HELD]


def _held_by_another(lock_path: Path) -> bool:
    """Whether another process holds the ``flock`` of the lock file ``lock_path`` (False if there is
    no such regular file, or it cannot be probed)."""
    if fcntl is None:  # pragma: no cover - Windows
        return False
    try:
        fd = _open_no_follow(lock_path, os.O_RDONLY)
    except (OSError, FolderLockedError):
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # shared: two probes never refuse each other
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # releases the probe's shared lock
    return False


def _ancestor_pids() -> set[int]:
    """The pids of this process's parent, its parent's parent, ... (on Linux from ``/proc``; elsewhere the parent)."""
    found: set[int] = set()
    pid = os.getppid()
    while pid > 1 and pid not in found:
        found.add(pid)
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
    return found


def _busy_ancestor(folder: Path) -> tuple[Path, dict[str, Any]] | None:
    """The nearest folder above ``folder`` whose lock another process holds, with its holder (or None).

    A folder held by this process, or by one of the processes that started it (a sweep whose worker
    trains a trial in ``<sweep>/trials/<id>/run``), is not busy for it: its work is a part of theirs.
    """
    real = Path(os.path.realpath(folder))
    for above in real.parents:
        if str(above) in _HELD:
            return None  # this process holds it (and so everything inside)
        lock_path = above / LOCK_NAME
        try:
            present = os.path.lexists(lock_path)
        except OSError:
            present = False
        if present and _held_by_another(lock_path):
            holder = read_holder(lock_path)
            same_host = holder.get("host") == socket.gethostname()
            if same_host and _pid(holder.get("pid")) in _ancestor_pids():
                return None  # held by a process that started this one, for the work this one does
            return above, holder
    return None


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
        self._real = ""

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
        busy = _busy_ancestor(self.folder)
        if busy is not None:
            above, holder = busy
            raise FolderLockedError(
                f"{self.folder} is inside {above}, which is in use by another {_describe(holder)}; wait for it to "
                f"end or choose a folder outside {above}"
            )
        self.folder.mkdir(parents=True, exist_ok=True)
        retries = _BUSY_RETRIES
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
                if not holder and retries > 0:  # taken this instant (its record not written yet) or probed
                    retries -= 1
                    time.sleep(_BUSY_WAIT_S)
                    continue
                orphan = ""
                if (
                    holder.get("host") == socket.gethostname()
                    and _pid(holder.get("pid"))
                    and not _alive(holder.get("pid"))
                ):
                    orphan = (
                        f" (pid {_shown(holder.get('pid'))} has exited, but a process it started still holds the lock)"
                    )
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
        self._real = os.path.realpath(self.folder)
        _HELD[self._real] = self
        return self

    def release(self) -> None:
        """Give the lock up (the file stays, emptied; a later writer takes it without a note)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        if _HELD.get(self._real) is self:
            del _HELD[self._real]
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
