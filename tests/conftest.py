"""Shared test setup: a private analysis cache, never the user's home-directory cache.

The cache folder is made before any test imports etc-gym (``cache_dir()`` reads
``$ETC_GYM_CACHE`` on every call), so a stale or poisoned ``~/.cache/etc_gym`` can never change
a test's numbers; subprocesses started by tests inherit it.  One folder serves a whole run: the
workers of ``pytest -n 2`` inherit the controller's, so the JIT's compiled code (``<cache>/jit``)
is compiled once per run, not once per process.
"""

from __future__ import annotations

import os
import tempfile

if "PYTEST_XDIST_WORKER" not in os.environ or "ETC_GYM_CACHE" not in os.environ:  # a worker keeps its run's
    os.environ["ETC_GYM_CACHE"] = tempfile.mkdtemp(prefix="etc_gym_test_cache_")

import pytest  # noqa: E402 - after the cache folder is set

from etc_gym.cli import main  # noqa: E402


@pytest.fixture
def cli(capsys, tmp_path, monkeypatch):
    """Run ``main(argv)`` in-process from an empty folder; returns (exit code, stdout, stderr)."""
    monkeypatch.chdir(tmp_path)

    def run(*argv: str) -> tuple[int, str, str]:
        code = main(list(argv), prog="etc-gym")
        out, err = capsys.readouterr()
        return code, out, err

    return run
