"""Shared test setup: a private analysis cache, never the user's home-directory cache.

The cache folder is made before any test imports etc-gym (``cache_dir()`` reads
``$ETC_GYM_CACHE`` on every call), so a stale or poisoned ``~/.cache/etc_gym`` can never change
a test's numbers; subprocesses started by tests inherit it.
"""

from __future__ import annotations

import os
import tempfile

os.environ["ETC_GYM_CACHE"] = tempfile.mkdtemp(prefix="etc_gym_test_cache_")
