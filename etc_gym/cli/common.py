"""What the commands of :mod:`etc_gym.cli` share: the user error of a bad command line, the folder an
option names, the help of ``--allow-pickle`` and the name of a signal."""

from __future__ import annotations

from pathlib import Path

from etc_gym.errors import EtcGymError

__all__ = ["ALLOW_PICKLE_HELP", "SUBCOMMANDS", "UsageError", "named_folder", "signal_name"]

SUBCOMMANDS = ("train", "evaluate", "convert-trigger", "reproduce", "sweep")
"""The commands of ``etc-gym``, the default (``train``) first."""

ALLOW_PICKLE_HELP = (
    "also open files that hold pickled data (a plain SB3 .zip, an old-format trigger or checkpoint); "
    "ONLY for files you trust: unpickling runs any code the file carries"
)


class UsageError(EtcGymError, ValueError):
    """A bad command line (a model that is a folder, an existing output file, ...): ``error: ...``, exit 2."""


def named_folder(text: str, option: str) -> Path:
    """The folder an option names; an empty or blank name is refused (it would silently mean another folder)."""
    if not text.strip():
        raise UsageError(f"{option} must name a folder, got {text!r}")
    return Path(text)


def signal_name(signum: int | None) -> str:
    """``SIGINT`` (Ctrl-C, also for None) or ``SIGTERM``."""
    import signal

    return signal.Signals(signum or signal.SIGINT).name
