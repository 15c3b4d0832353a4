"""The analysis cache cannot lie: altered, foreign or inconsistent files are refused and recomputed."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from etc_gym.plants import BUILTIN_PLANTS, analyze, clear_memory_cache
from etc_gym.plants.cache import CacheWarning, _checksum, cache_path


@pytest.fixture
def example2(tmp_path, monkeypatch):
    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path))
    spec, _ = BUILTIN_PLANTS["example2"]()
    clear_memory_cache()
    fresh = analyze(spec, 2)  # computed and written
    clear_memory_cache()
    yield spec, fresh
    clear_memory_cache()


def _poison(path, resign: bool, p_too: bool = True) -> None:
    """A poisoned cache entry: P set to 100, the sign of the reduced dynamics' coefficient flipped."""
    raw = json.loads(path.read_text())
    if p_too:
        raw["P"] = (100.0 * np.eye(len(raw["P"]))).tolist()
    for part in raw["series_reduced"]["3"]:
        for entry in part:
            value = entry[1]
            entry[1] = value[1:] if isinstance(value, str) and value.startswith("-") else f"-{value}"
    raw.pop("checksum")
    if resign:  # an attacker who rewrites the checksum too
        raw["checksum"] = _checksum(raw)
    path.write_text(json.dumps(raw))


def _same(a, b) -> None:
    for key in ("E", "P", "M", "A_K", "K1"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    assert a.series.reduced_parts == b.series.reduced_parts


def test_a_clean_cache_is_read_without_warning(example2):
    spec, fresh = example2
    with warnings.catch_warnings():
        warnings.simplefilter("error", CacheWarning)
        _same(analyze(spec, 2), fresh)


@pytest.mark.parametrize("resign", [False, True], ids=["altered", "altered-and-resigned"])
def test_a_poisoned_cache_is_refused_and_recomputed(example2, resign):
    spec, fresh = example2
    path = cache_path(spec, 2)
    _poison(path, resign)
    message = "P does not solve" if resign else "checksum"
    with pytest.warns(CacheWarning, match=message):
        recomputed = analyze(spec, 2)
    _same(recomputed, fresh)
    # The sigma bound of eq. sigma_sf is the one derived from the true P (0.03352, tests/test_theory.py).
    assert recomputed.sigma_bound_sigma_sf(0.5) == pytest.approx(fresh.sigma_bound_sigma_sf(0.5), rel=1e-12)
    clear_memory_cache()
    with warnings.catch_warnings():  # the recomputed analysis overwrote the bad file
        warnings.simplefilter("error", CacheWarning)
        _same(analyze(spec, 2), fresh)


def test_a_resigned_cache_with_unstable_reduced_dynamics_is_refused(example2):
    """Only the reduced dynamics altered (y' = +5 y^3 instead of -5 y^3), checksum rewritten: the
    check of the reduced dynamics against the vector field on the manifold catches it."""
    spec, fresh = example2
    _poison(cache_path(spec, 2), resign=True, p_too=False)
    with pytest.warns(CacheWarning, match="reduced dynamics do not match"):
        _same(analyze(spec, 2), fresh)


def test_a_cache_file_of_another_spec_is_refused(example2, tmp_path):
    spec, fresh = example2
    other, _ = BUILTIN_PLANTS["example1"]()
    analyze(other, 2)
    cache_path(spec, 2).write_text(cache_path(other, 2).read_text())  # a valid file, for another plant
    clear_memory_cache()
    with pytest.warns(CacheWarning, match="another spec"):
        _same(analyze(spec, 2), fresh)


@pytest.mark.parametrize("text", ["not json", "[1, 2, 3]", '{"version": 2}'])
def test_unreadable_cache_files_are_recomputed(example2, text):
    spec, fresh = example2
    cache_path(spec, 2).write_text(text)
    with pytest.warns(CacheWarning, match="not used"):
        _same(analyze(spec, 2), fresh)
