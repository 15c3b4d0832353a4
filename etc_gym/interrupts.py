"""Ctrl-C and SIGTERM as one exception, and sections that a signal cannot cut in half.

Schedulers, ``docker stop`` and ``kill`` send SIGTERM; a terminal sends SIGINT (Ctrl-C).  Python
turns only the second into an exception (``KeyboardInterrupt``); the first ends the process at
once, with nothing saved.  :func:`signals_as_interrupts` makes both raise :class:`Interrupted`
(a ``KeyboardInterrupt``, so every ``except KeyboardInterrupt`` that saves work handles SIGTERM
too); the command line holds it for the whole command and exits ``128 + signal`` (130 for
SIGINT, 143 for SIGTERM) after saying what was kept.

:func:`deferred_interrupts` holds SIGINT and SIGTERM back while a block runs (writing the last
checkpoint and the triggers of a run) and delivers a signal that arrived meanwhile when the
block ends, as the handler in force then would.

Both act in the main thread only (Python runs signal handlers there); elsewhere they change
nothing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

__all__ = ["Interrupted", "INTERRUPT_SIGNALS", "exit_code", "signals_as_interrupts", "deferred_interrupts"]

INTERRUPT_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that interrupt a command (and that :func:`deferred_interrupts` holds back)."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived (``signum`` says which)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def exit_code(interrupt: BaseException | int | None) -> int:
    """The exit code of a command stopped by ``interrupt`` (an :class:`Interrupted`, a signal number,
    or a plain ``KeyboardInterrupt`` / None for Ctrl-C): ``128 + signal``."""
    if isinstance(interrupt, Interrupted):
        return 128 + interrupt.signum
    if isinstance(interrupt, int):
        return 128 + interrupt
    return 128 + int(signal.SIGINT)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _raise_interrupted(signum: int, frame: FrameType | None) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def _installed(handler: Callable[[int, FrameType | None], None]) -> Iterator[dict[int, Any]]:
    """``handler`` for SIGINT and SIGTERM inside the block; yields the previous handlers, put back after."""
    previous: dict[int, Any] = {int(s): signal.getsignal(s) for s in INTERRUPT_SIGNALS}
    for s in INTERRUPT_SIGNALS:
        signal.signal(s, handler)
    try:
        yield previous
    finally:
        for number, old in previous.items():
            signal.signal(number, old)


@contextlib.contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """Inside the block SIGINT and SIGTERM raise :class:`Interrupted`; the previous handlers come back after."""
    if not _in_main_thread():
        yield
        return
    with _installed(_raise_interrupted):
        yield


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs; deliver the first that arrived when it ends.

    The held signal is handled as the handler in force after the block would handle it (under
    :func:`signals_as_interrupts`: :class:`Interrupted` is raised; Python's default for SIGINT:
    ``KeyboardInterrupt``; the default for SIGTERM: the process ends).
    """
    if not _in_main_thread():
        yield
        return
    received: list[int] = []
    previous: dict[int, Any] = {}
    try:
        with _installed(lambda signum, frame: received.append(signum)) as previous:
            yield
    finally:
        if received:
            handler = previous[received[0]]
            if callable(handler):
                handler(received[0], None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), received[0])
