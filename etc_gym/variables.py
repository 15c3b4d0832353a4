"""Every environment variable etc-gym reads, parsed and checked in one place.

| variable | meaning | default |
|---|---|---|
| ``ETC_GYM_CACHE`` | the cache folder (analyses, plant snapshots, compiled steps) | ``~/.cache/etc_gym`` |
| ``ETC_GYM_JIT_THREADS`` | threads of the compiled batched step (a positive integer) | 1 |
| ``ETC_GYM_JIT`` | no longer read: the step is always compiled (see :data:`RETIRED`) | |

Each reader raises :class:`~etc_gym.errors.InvalidInputError` for a value it cannot use, naming
the variable and what it accepts; :func:`check_variables` reads them all at once (the command
line does so before it writes anything).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from etc_gym.errors import EtcGymWarning, InvalidInputError

__all__ = ["VARIABLES", "RETIRED", "cache_folder", "jit_threads", "check_variables", "RetiredVariableWarning"]

VARIABLES = {
    "ETC_GYM_CACHE": "the cache folder (a non-empty path; default ~/.cache/etc_gym)",
    "ETC_GYM_JIT_THREADS": "threads of the compiled batched step (a positive integer; default 1)",
}
"""The variables etc-gym reads, with what each accepts."""

RETIRED = {
    "ETC_GYM_JIT": (
        "ETC_GYM_JIT is no longer read: numba is required and every path runs the compiled step "
        "(NUMBA_DISABLE_JIT=1 runs the same functions interpreted, slowly, for debugging)"
    ),
}
"""Variables of earlier versions, with what replaces them (a warning when one is set)."""

MAX_JIT_THREADS = 1024
"""Largest ``ETC_GYM_JIT_THREADS`` accepted (numba's own limit is the machine's cores)."""


class RetiredVariableWarning(EtcGymWarning):
    """An environment variable of an earlier version is set; it has no effect now."""


_WARNED: set[str] = set()


def cache_folder() -> Path:
    """``$ETC_GYM_CACHE``, or ``~/.cache/etc_gym`` where it is unset.

    :raises InvalidInputError: for a set but empty (or blank) value, which would otherwise put the
        cache in the current folder.
    """
    value = os.environ.get("ETC_GYM_CACHE")
    if value is None:
        return Path.home() / ".cache" / "etc_gym"
    if not value.strip() or "\x00" in value:
        raise InvalidInputError(
            f"ETC_GYM_CACHE must name a folder ({VARIABLES['ETC_GYM_CACHE']}), got {value!r}: unset it for the default"
        )
    return Path(value)


def jit_threads() -> int:
    """``$ETC_GYM_JIT_THREADS`` (default 1): threads of the compiled batched step.

    :raises InvalidInputError: if it is not an integer from 1 to :data:`MAX_JIT_THREADS`.
    """
    text = os.environ.get("ETC_GYM_JIT_THREADS", "").strip() or "1"
    try:
        threads = int(text) if text.isdigit() and len(text) <= 6 else 0
    except ValueError:
        threads = 0
    if not 1 <= threads <= MAX_JIT_THREADS:
        raise InvalidInputError(
            f"ETC_GYM_JIT_THREADS must be an integer from 1 to {MAX_JIT_THREADS} (1 = serial), got {text[:40]!r}"
        )
    return threads


def warn_retired() -> None:
    """Warn once per process for each retired variable that is set."""
    for name, message in RETIRED.items():
        if name in os.environ and name not in _WARNED:
            _WARNED.add(name)
            warnings.warn(message, RetiredVariableWarning, stacklevel=3)


def check_variables() -> None:
    """Read every variable (:data:`VARIABLES`), so that a bad value is refused before any work.

    :raises InvalidInputError: for the first bad value.
    """
    cache_folder()
    jit_threads()
    warn_retired()
