"""One error base: every exception etc-gym raises on purpose is an EtcGymError (keeping its built-in
base), every warning an EtcGymWarning; the command line turns exactly those errors (and the
operating system's refusal of a path the user named) into one ``error:`` line and exit 2, while
any other exception, i.e. a bug, keeps its traceback."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import subprocess
import sys
import textwrap

import pytest
from cli_helpers import assert_user_error

from etc_gym.cli import main
from etc_gym.errors import EtcGymError, EtcGymWarning, InvalidInputError, InvalidTypeError
from etc_gym.plants import registry

pytestmark = pytest.mark.faults

# Modules whose import needs an optional extra or starts a process: their classes are checked where importable.
_OPTIONAL = ("etc_gym.experiments.sweep.reaper",)


def _project_modules():
    import etc_gym.agents
    import etc_gym.baselines

    infos = [
        info
        for package in (etc_gym, etc_gym.agents, etc_gym.baselines)
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
    ]
    for info in infos:
        if info.name in _OPTIONAL:
            continue
        try:
            yield importlib.import_module(info.name)
        except ImportError:  # an optional dependency (e.g. Ray) that is not installed
            continue


def _project_exception_classes() -> list[type[BaseException]]:
    found = {}
    for module in _project_modules():
        for _, obj in inspect.getmembers(module, inspect.isclass):
            # (an Exception: etc_gym.interrupts.Interrupted is a KeyboardInterrupt, a signal and not an error)
            if issubclass(obj, Exception) and obj.__module__.startswith("etc_gym."):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [found[name] for name in sorted(found)]


def test_every_exception_class_of_the_project_has_the_common_base():
    classes = _project_exception_classes()
    errors = [c for c in classes if not issubclass(c, Warning)]
    warnings_ = [c for c in classes if issubclass(c, Warning)]
    # the classes the project defines, counted in every package (etc_gym, agents, baselines)
    assert len(errors) >= 25 and len(warnings_) >= 6, [c.__name__ for c in classes]
    assert [c.__name__ for c in errors if not issubclass(c, EtcGymError)] == []
    assert [c.__name__ for c in warnings_ if not issubclass(c, EtcGymWarning)] == []
    assert all(issubclass(c, UserWarning) for c in warnings_)


def test_the_common_base_keeps_the_built_in_bases():
    """``except ValueError`` (or PermissionError, RuntimeError) still catches what it caught before."""
    from etc_gym.agents.serialization import PickleRefusedError, SchemaError, TriggerFileError
    from etc_gym.atomic import OutputFolderError
    from etc_gym.locks import FolderLockedError, UnsafeLockFileError
    from etc_gym.plants.cache import UntrustedCacheError
    from etc_gym.plants.errors import NotHurwitzError, PlantError

    expected = {
        PlantError: ValueError,
        NotHurwitzError: ValueError,
        TriggerFileError: ValueError,
        SchemaError: ValueError,
        PickleRefusedError: ValueError,
        OutputFolderError: ValueError,
        FolderLockedError: RuntimeError,
        UnsafeLockFileError: RuntimeError,
        UntrustedCacheError: PermissionError,
        InvalidInputError: ValueError,
        InvalidTypeError: TypeError,
    }
    for cls, builtin in expected.items():
        assert issubclass(cls, EtcGymError) and issubclass(cls, builtin), cls
    with pytest.raises(ValueError, match="unknown plant"):
        registry.get_plant("no_such_plant")
    with pytest.raises(TypeError, match="must be a string"):
        registry.get_plant(3)  # type: ignore[arg-type]


def test_the_library_raises_project_errors_for_bad_values():
    from etc_gym.envs.config import EnvConfig
    from etc_gym.envs.vector_env import EventTriggeredVectorEnv

    with pytest.raises(EtcGymError):
        registry.get_plant("no_such_plant")
    with pytest.raises(EtcGymError):
        EventTriggeredVectorEnv("example1", num_envs=0)
    with pytest.raises(EtcGymError):
        EnvConfig(dt=-1.0)


def test_a_user_error_is_one_error_line_and_exit_2(cli):
    assert_user_error(cli("train", "--plant", "pendulum"), "unknown plant 'pendulum'")
    assert_user_error(cli("evaluate", "--model", "missing.zip"), "missing.zip")


def test_a_project_error_from_deep_inside_is_a_user_error(cli, monkeypatch):
    def refuse(*args, **kwargs):
        raise InvalidInputError("a value the user gave is out of range")

    monkeypatch.setattr(registry.REGISTRY, "get", refuse)
    assert_user_error(cli("train", "--plant", "example1"), "out of range")


def test_a_bug_is_not_reported_as_a_user_error(cli, monkeypatch):
    """A plain ValueError from inside (not an EtcGymError) leaves main() with its traceback."""

    def bug(*args, **kwargs):
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr(registry.REGISTRY, "get", bug)
    with pytest.raises(ValueError, match="internal inconsistency") as caught:
        cli("train", "--plant", "example1")
    assert not isinstance(caught.value, EtcGymError)


@pytest.mark.slow  # a fresh interpreter that imports the training stack
def test_a_bug_prints_its_traceback_and_exits_with_a_code_other_than_2(tmp_path):
    code = textwrap.dedent(
        """
        import sys
        from etc_gym.cli import main
        from etc_gym.plants import registry

        def bug(*args, **kwargs):
            raise ValueError("an internal inconsistency")

        registry.REGISTRY.get = bug
        sys.exit(main(["train", "--plant", "example1"]))
        """
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode not in (0, 2), (proc.returncode, proc.stderr[-2000:])
    assert "Traceback (most recent call last)" in proc.stderr
    assert "ValueError: an internal inconsistency" in proc.stderr
    assert not proc.stderr.startswith("error: ")


def test_main_names_what_it_reports_as_user_errors():
    from etc_gym.cli import USER_ERRORS

    assert EtcGymError in USER_ERRORS and FileNotFoundError in USER_ERRORS
    assert ValueError not in USER_ERRORS and TypeError not in USER_ERRORS and RuntimeError not in USER_ERRORS
    assert main(["--version"]) == 0
