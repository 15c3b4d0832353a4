"""Hostile input at every door (the catalogue in ``tests/hostile_doors.py``): each attempt is refused
with a one-line error or handled correctly, and no payload runs.

Among them, the cases that failed before this work: a symbolic link or a hard link planted as the
lock file, a second run accepted while the first wrote its comparison, ``convert-trigger``
unpickling before it checked its arguments, and Ctrl-C / SIGTERM losing the run.  The table of
every door before and after comes from ``python tools/hostile_doors.py``.
"""

from __future__ import annotations

import sys

import pytest
from hostile_doors import ATTEMPTS, PWNED, Attempt

pytestmark = [pytest.mark.faults, pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")]


SLOW_DOORS = ("signals", "whole-command lock", "ray", "JIT cache")
"""Doors whose attempts run a training, a comparison, a sweep or a compilation in a subprocess (marked slow)."""
SLOW_ATTEMPTS = ("100,000 extra members", "a full disk during a resumed run")
"""Other attempts of more than a few seconds (marked slow)."""


def _marked(attempt: Attempt) -> object:
    slow = attempt.door in SLOW_DOORS or attempt.name in SLOW_ATTEMPTS
    return pytest.param(attempt, marks=pytest.mark.slow) if slow else attempt


@pytest.mark.parametrize("attempt", [_marked(a) for a in ATTEMPTS], ids=[f"{a.door}: {a.name}" for a in ATTEMPTS])
def test_the_door_holds(attempt: Attempt, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    outcome = attempt.run(tmp_path)
    assert not (tmp_path / PWNED).exists(), "the payload ran: code from the input was executed"
    assert outcome == "clean", outcome


def test_the_catalogue_covers_every_door_of_the_review():
    doors = {a.door for a in ATTEMPTS}
    assert doors == {
        "plant strings",
        "lock files",
        "whole-command lock",
        "convert-trigger",
        "trigger files",
        "metadata and run state",
        "analysis cache",
        "signals",
        "non-finite observations",
        "command line",
        "ray",
        # issue 32
        "JIT cache",
        "sizes",
        "numbers in files",
        "output path",
        "refused before work",
        "terminal",
    }
    names = [f"{a.door}: {a.name}" for a in ATTEMPTS]
    assert len(names) == len(set(names))
