"""Atomic file writes: an interruption leaves the previous file intact, never half a file.

Every result, checkpoint, trigger, cache entry and plot of etc-gym is written through these
functions: the data goes to a temporary file in the same folder, which then replaces the target
with :func:`os.replace` (atomic on POSIX and Windows), so a symbolic link at the target is
replaced, never written through.  A write the operating system refuses (a full disk, a file-size
limit, a name too long) raises :class:`OutputWriteError`, which names the file (the command line
prints it as one ``error:`` line); the previous file is left as it was.
:func:`check_output_folder` refuses, before any work, an output folder that could not be written,
that is a symbolic link, or (for a command's own folder) that holds files etc-gym did not write;
:func:`read_regular_file` reads a file only if it is a regular one of bounded size (a FIFO planted
where a file is expected cannot hang the reader).
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from etc_gym.errors import EtcGymError

__all__ = [
    "read_regular_file",
    "NotARegularFileError",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_savefig",
    "check_output_folder",
    "OutputFolderError",
    "OutputWriteError",
    "remove_stale_temp_files",
]

# ``.<name>.<8 random characters of mkstemp><suffix>``: the suffix is ".tmp" or the target's own.
_TEMP_NAME = re.compile(r"\.(?P<name>.+)\.[a-z0-9_]{8}(?P<suffix>\.[^.]+)")  # fullmatch


def remove_stale_temp_files(folder: str | os.PathLike, recursive: bool = True) -> list[Path]:
    """Remove the temporary files that interrupted atomic writes (``kill -9``) left in ``folder``.

    Only for a folder no one else is writing to (call it while holding its
    :class:`~etc_gym.locks.FolderLock`): a temporary file of a running write is removed too.
    Returns the removed paths.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for path in folder.rglob(".*") if recursive else folder.glob(".*"):
        match = _TEMP_NAME.fullmatch(path.name)
        if match is None or not path.is_file() or path.is_symlink():
            continue
        if match["suffix"] == ".tmp" or match["suffix"] == Path(match["name"]).suffix:
            try:
                path.unlink()
            except OSError:
                continue
            removed.append(path)
    return removed


class NotARegularFileError(EtcGymError, ValueError):
    """A path to read is not a regular file (a FIFO, a device, a folder) or is larger than allowed."""


def read_regular_file(path: str | os.PathLike, max_bytes: int) -> bytes | None:
    """The bytes of ``path`` if it is a regular file of at most ``max_bytes``; None if it does not exist.

    Opened without blocking, so a FIFO or a device planted at the path is refused instead of
    waited on, and the size is checked before reading.

    :raises NotARegularFileError: not a regular file, or larger than ``max_bytes``.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return None
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise NotARegularFileError(f"{path} is not a regular file")
        if info.st_size > max_bytes:
            raise NotARegularFileError(f"{path} has {info.st_size} bytes, more than {max_bytes}")
        data = handle.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise NotARegularFileError(f"{path} has more than {max_bytes} bytes")
    return data


class OutputFolderError(EtcGymError, ValueError):
    """An output folder that is a file or a link, cannot be created or written, or holds others' files."""


class OutputWriteError(EtcGymError, OSError):
    """The operating system refused a write (a full disk, a file-size limit, a name too long, a read-only
    folder); the message names the file.  An ``OSError``, so ``except OSError`` still catches it."""


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def check_output_folder(path: Path, option: str = "--out", written_by: str | None = None) -> None:
    """Refuse, before any work, an output folder that is a file or a symbolic link, cannot be created or
    written, or (with ``written_by``) holds files that no etc-gym command wrote.

    Creates nothing: a folder that does not exist yet is probed by a temporary folder in its
    nearest existing parent, removed at once.

    :param written_by: the name of the file every etc-gym command leaves in its folder (the lock
        file, :data:`etc_gym.locks.LOCK_NAME`): an existing folder that has entries but not this
        one holds someone else's files, which the command's own would replace (``config.json``,
        ...), and is refused.  None: any folder is fine (a command that writes one named file).
    :raises OutputFolderError: with the reason (a ``ValueError``: the command line's ``error: ...``, exit 2).
    """
    path = Path(path)
    try:
        _check_output_folder(path, option, written_by)
    except OSError as exc:  # a name too long, a loop of links, a folder that cannot be read
        raise OutputFolderError(f"{option} {path} cannot be used ({_reason(exc)})") from exc


def _check_output_folder(path: Path, option: str, written_by: str | None) -> None:
    if os.path.islink(path):
        raise OutputFolderError(
            f"{option} {path} is a symbolic link (to {os.readlink(path)}); name the folder itself, not a link to it"
        )
    if path.exists() and not path.is_dir():
        raise OutputFolderError(f"{option} {path} is an existing file, not a folder")
    if written_by is not None and path.is_dir():
        entries = sorted(entry.name for entry in os.scandir(path))
        if entries and written_by not in entries:
            shown = ", ".join(entries[:5]) + (f" and {len(entries) - 5} more" if len(entries) > 5 else "")
            raise OutputFolderError(
                f"{option} {path} holds files no etc-gym command wrote ({shown}); choose a new or an empty folder "
                "(its files would be replaced)"
            )
    existing = path
    while not existing.exists() and existing != existing.parent:
        if os.path.islink(existing):  # a link to nowhere (or a loop): exists() is False
            raise OutputFolderError(f"{option} {path} cannot be a folder: {existing} is a broken symbolic link")
        existing = existing.parent
    if not existing.is_dir():
        raise OutputFolderError(f"{option} {path} cannot be a folder: {existing} is a file")
    try:
        if existing == path:
            with tempfile.TemporaryFile(dir=path):
                pass
        else:
            shutil.rmtree(tempfile.mkdtemp(prefix=".etc-gym-probe-", dir=existing))
    except OSError as exc:
        raise OutputFolderError(f"{option} {path} is not writable ({_reason(exc)})") from exc


def _temporary_beside(path: Path, suffix: str) -> tuple[int, str]:
    """A new temporary file in ``path``'s folder (created if missing), named as
    :func:`remove_stale_temp_files` finds it: ``(descriptor, name)``."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    except OSError as exc:
        raise OutputWriteError(f"cannot write {path}: {_reason(exc)}") from exc


def _fill_and_replace(path: Path, tmp: str, fill: Callable[[], None]) -> Path:
    """``fill()`` writes the temporary file ``tmp``, which then replaces ``path`` (mode ``0o644``);
    on any failure ``tmp`` is removed and the previous file kept."""
    try:
        fill()
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, OutputWriteError):
            raise OutputWriteError(f"cannot write {path}: {_reason(exc)} (the previous file is kept)") from exc
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path.

    The file is readable by everyone (``0o644``): results are meant to be shared.
    """
    path = Path(path)
    fd, tmp = _temporary_beside(path, ".tmp")

    def fill() -> None:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())

    return _fill_and_replace(path, tmp, fill)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savefig(fig: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> Path:
    """Save a matplotlib figure to ``path`` atomically (format from the suffix); returns the path."""
    path = Path(path)
    fd, tmp = _temporary_beside(path, path.suffix)
    os.close(fd)
    return _fill_and_replace(path, tmp, lambda: fig.savefig(tmp, **savefig_kwargs))
