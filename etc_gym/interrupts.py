"""Ctrl-C and SIGTERM as one exception, raised at safe points; and sections a signal cannot cut in half.

Schedulers, ``docker stop`` and ``kill`` send SIGTERM; a terminal sends SIGINT (Ctrl-C).  Python
turns only the second into an exception (``KeyboardInterrupt``); the first ends the process at
once, with nothing saved.  Under :func:`signals_as_interrupts` (the command line holds it for the
whole command) both become :class:`Interrupted` (a ``KeyboardInterrupt``, so every ``except
KeyboardInterrupt`` that saves work handles SIGTERM too), and the command exits ``128 + signal``
(130 for SIGINT, 143 for SIGTERM) after saying what was kept.

**A flag, raised at safe points.**  The signal handler does not raise where the main thread happens
to be: an exception raised inside a ``__del__`` method or a weakref callback is printed as
"Exception ignored" and lost (the run went on and exited 0), and one raised inside a library's
import or a C++ callback can abort the process.  The handler records the signal; the code raises
it at points where stopping is safe, with :func:`check_interrupt`: every training step (the
callbacks), between evaluations, trials and comparison rows, before results are written, and when
the command ends (a signal after the last safe point still gives 143).  Two more rules:

* a second signal while the first waits for a safe point raises at once (a stuck command still
  stops on a second Ctrl-C);
* an :class:`Interrupted` that Python had to ignore anyway (raised there by the rule above, or in
  an :func:`immediate_interrupts` block) is recorded again (``sys.unraisablehook``), so the next
  safe point raises it.

:func:`immediate_interrupts` marks a block where raising at once is safe and waiting is not (a
call into a library that blocks for minutes: Ray Tune's ``fit``).  :func:`deferred_interrupts`
holds SIGINT and SIGTERM back while a block runs (writing the last checkpoint and the triggers
of a run) and delivers a signal that arrived meanwhile when the block ends.

Outside :func:`signals_as_interrupts` nothing changes (Python's own handling; a library user's
Ctrl-C is a ``KeyboardInterrupt`` as always), except inside :func:`deferred_interrupts`.  Both act
in the main thread only (Python runs signal handlers there); elsewhere they change nothing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, wait
from types import FrameType
from typing import Any

__all__ = [
    "Interrupted",
    "INTERRUPT_SIGNALS",
    "check_interrupt",
    "completed_interruptibly",
    "deferred_interrupts",
    "exit_code",
    "immediate_interrupts",
    "interrupt_pending",
    "signals_as_interrupts",
]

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


class _State:
    """The signals of the running :func:`signals_as_interrupts` block (one per process: the main thread's)."""

    def __init__(self) -> None:
        self.active = False  # inside signals_as_interrupts
        self.pending: list[int] = []  # signals received and not raised yet
        self.deferred = 0  # depth of deferred_interrupts blocks
        self.immediate = 0  # depth of immediate_interrupts blocks


_STATE = _State()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _handle(signum: int, frame: FrameType | None) -> None:
    """The handler under :func:`signals_as_interrupts`: record; raise only where that is known to be safe."""
    if _STATE.deferred:
        _STATE.pending.append(signum)
        return
    if _STATE.immediate or _STATE.pending:  # a block that may be cut, or a second signal
        _STATE.pending.clear()
        raise Interrupted(signum)
    _STATE.pending.append(signum)


def interrupt_pending() -> int | None:
    """The signal waiting for the next safe point, or None."""
    return _STATE.pending[0] if _STATE.pending else None


def check_interrupt() -> None:
    """A safe point: raise :class:`Interrupted` for a signal received since the last one (under
    :func:`signals_as_interrupts`, outside :func:`deferred_interrupts`); otherwise nothing."""
    if _STATE.pending and not _STATE.deferred and _in_main_thread():
        signum = _STATE.pending[0]
        _STATE.pending.clear()
        raise Interrupted(signum)


POLL_S = 0.25
"""How often a wait for results (:func:`completed_interruptibly`) looks for a signal."""


def completed_interruptibly(futures: Iterable[Future]) -> Iterator[Future]:
    """``concurrent.futures.as_completed(futures)`` with a safe point (:func:`check_interrupt`) every
    :data:`POLL_S` seconds of waiting: a signal stops the wait at once, not after the next result."""
    pending = set(futures)
    while pending:
        done, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
        yield from done
        check_interrupt()


def _rearm(unraisable: Any, previous: Callable[[Any], None]) -> None:
    """``sys.unraisablehook``: an :class:`Interrupted` Python ignored (raised in ``__del__``, a weakref
    callback) is recorded again for the next safe point; anything else goes to the previous hook."""
    exc = getattr(unraisable, "exc_value", None)
    if isinstance(exc, Interrupted) and _STATE.active:
        if exc.signum not in _STATE.pending:
            _STATE.pending.append(exc.signum)
        return
    previous(unraisable)


@contextlib.contextmanager
def _installed(handler: Callable[[int, FrameType | None], Any]) -> Iterator[dict[int, Any]]:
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
    """Inside the block SIGINT and SIGTERM are recorded and raised as :class:`Interrupted` at the next
    safe point (:func:`check_interrupt`); the previous handlers come back after."""
    if not _in_main_thread() or _STATE.active:
        yield
        return
    previous_hook = sys.unraisablehook
    _STATE.active, _STATE.pending, _STATE.deferred, _STATE.immediate = True, [], 0, 0
    sys.unraisablehook = lambda unraisable: _rearm(unraisable, previous_hook)
    try:
        with _installed(_handle):
            yield
    finally:
        sys.unraisablehook = previous_hook
        _STATE.active, _STATE.pending = False, []


@contextlib.contextmanager
def immediate_interrupts() -> Iterator[None]:
    """Inside the block (under :func:`signals_as_interrupts`) a signal raises at once: for a blocking call
    into a library that has no safe points of ours and may be cut anywhere (a wait, Ray Tune's ``fit``).
    A signal that was already pending raises on entry."""
    if not _STATE.active or not _in_main_thread():
        yield
        return
    check_interrupt()
    _STATE.immediate += 1
    try:
        yield
    finally:
        _STATE.immediate -= 1


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs; deliver the first that arrived when it ends.

    Under :func:`signals_as_interrupts` the end of the block is a safe point: a signal that arrived
    in it (or before it and not raised yet) raises :class:`Interrupted` there.  Elsewhere the held
    signal is handled as the handler in force after the block would handle it (Python's default
    for SIGINT: ``KeyboardInterrupt``; the default for SIGTERM: the process ends).
    """
    if not _in_main_thread():
        yield
        return
    if _STATE.active:
        _STATE.deferred += 1
        try:
            yield
        finally:
            _STATE.deferred -= 1
        check_interrupt()  # not in a finally: an exception of the block goes on as it is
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
