"""The table of moved names (etc_gym.moved): every old path warns with its new home and gives the
same object; a removed name says what to use instead; any other name is an AttributeError naming
the module."""

from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import pytest

from etc_gym.moved import MOVED, REMOVED, MovedNameWarning, moved_attribute


def _resolve(path: str) -> object:
    module, _, name = path.rpartition(".")
    return getattr(importlib.import_module(module), name)


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_path_warns_with_the_new_home_and_gives_the_same_object(old):
    module, _, name = old.rpartition(".")
    imported = importlib.import_module(module)
    with pytest.warns(MovedNameWarning, match=f"^{old} moved to {MOVED[old]}; import it from there$"):
        got = getattr(imported, name)
    assert got is _resolve(MOVED[old])


@pytest.mark.parametrize("new", sorted(set(MOVED.values())))
def test_every_new_home_exists(new):
    _resolve(new)


def test_from_import_of_an_old_path_warns_at_the_importing_line():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        from etc_gym.baselines.events import EventLevelEnv  # noqa: F401 - the old path, on purpose
    from etc_gym.envs.event_env import EventLevelEnv as new

    assert EventLevelEnv is new
    (warning,) = caught
    assert issubclass(warning.category, DeprecationWarning) and warning.filename == __file__


@pytest.mark.parametrize("old", sorted(REMOVED))
def test_a_removed_name_says_what_to_use_instead(old):
    module, _, name = old.rpartition(".")
    with pytest.raises(AttributeError, match=f"^{old} was removed: "):
        getattr(importlib.import_module(module), name)


def test_an_unknown_old_name_raises_attribute_error_naming_the_module():
    import etc_gym.baselines.events as old

    with pytest.raises(AttributeError, match=r"module 'etc_gym\.baselines\.events' has no attribute 'Nothing'"):
        old.Nothing  # noqa: B018 - the attribute access is the test
    assert not hasattr(old, "Nothing")
    with pytest.raises(AttributeError, match="names moved from it to etc_gym.envs.event_env"):
        moved_attribute("etc_gym.baselines.events", "Nothing")
    with pytest.raises(AttributeError, match=r"module 'etc_gym\.plants\.spec' has no attribute 'Nothing'"):
        importlib.import_module("etc_gym.plants.spec").Nothing  # noqa: B018


def test_a_moved_name_that_a_module_still_has_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from etc_gym.plants.spec import PlantSpec  # noqa: F401 - defined there


def test_a_script_that_uses_an_old_path_shows_the_warning():
    """A DeprecationWarning attributed to the line that used the old path: Python shows it in a script."""
    code = "import etc_gym.envs.reward as r; r.REWARD_TERMS"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "etc_gym.envs.reward.REWARD_TERMS moved to etc_gym.envs.step.REWARD_TERMS" in out.stderr
