"""The tutorials "add a rule" and "add a plant" run as written.

Each page's files are taken from the markdown by ``tools/apply_tutorials.py`` (the tool CI uses to
put them in place in a copy of the checkout before it runs the whole suite there).  In a checkout
without them, the module is put where the page says (a folder added to the package's ``__path__``,
found by the same discovery that runs at import) and removed after; in CI's copy, where the files
are in place, the module is the one discovery found at import and must be the page's text.  Then
the page's own test is run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import pytest
from tool_modules import load_tool

import etc_gym.baselines
import etc_gym.plants.builtin
from etc_gym import cli
from etc_gym.baselines.registry import RULE_CLASSES, unregister_rule
from etc_gym.envs import registration
from etc_gym.errors import EtcGymError

ROOT = Path(__file__).resolve().parent.parent
PLANT_PAGE = "docs/tutorials/add_a_plant.md"
RULE_PAGE = "docs/tutorials/add_a_rule.md"


apply_tutorials = load_tool("apply_tutorials")


def _files(page: str) -> tuple[str, str, str]:
    """The page's module path, the module's text and its test's text."""
    files = apply_tutorials.tutorial_files(page)
    (module, module_src), (test, test_src) = files.items()
    assert test.startswith("tests/test_") and Path(test).stem == f"test_{Path(module).stem}"
    return module, module_src, test_src


def _in_place(path: str, text: str) -> bool:
    """Whether the tutorial's file is in place (CI's copy); if so it must be the page's text."""
    target = ROOT / path
    if target.exists():
        assert target.read_text() == text, f"{path} is not the tutorial's file"
        return True
    return False


def _run_test_block(source: str, name: str) -> None:
    namespace: dict = {"__name__": f"tutorial_{name}"}
    exec(compile(source, f"<{name}>", "exec"), namespace)
    tests = [fn for key, fn in namespace.items() if key.startswith("test_") and callable(fn)]
    assert tests, f"the test block of {name} defines no test"
    for test in tests:
        test()


def _forget_modules(prefix: str) -> None:
    for key in [key for key in sys.modules if key == prefix or key.startswith(prefix + ".")]:
        del sys.modules[key]


def test_each_tutorial_names_the_files_it_adds_and_nothing_else():
    assert apply_tutorials.touched_files(PLANT_PAGE) == [
        "etc_gym/plants/builtin/cubic_decay.py",
        "tests/test_cubic_decay.py",
    ]
    assert apply_tutorials.touched_files(RULE_PAGE) == ["baselines/mixed_threshold.py", "tests/test_mixed_threshold.py"]
    for page in (PLANT_PAGE, RULE_PAGE):
        text = (ROOT / page).read_text()
        assert "Nothing else" in text and "regenerate" not in text.split("## What the newcomer's change touches")[1]


def _check_rule(module_name: str, test_src: str, monkeypatch, capsys) -> None:
    from etc_gym.evaluation.fast_terms import compiles
    from etc_gym.plants import get_plant

    cls = RULE_CLASSES["mixed_sigma_sf"]
    assert cls.__module__ == f"etc_gym.baselines.{module_name}"
    # declared once, read everywhere: its parameters and the docs' table
    assert etc_gym.baselines.rule_parameters(cls) == ("sigma", "manifold", "order", "eta")
    assert "``mixed_sigma_sf``" in etc_gym.baselines.rules_table()
    # its condition is compiled by continuous monitoring (no second definition)
    assert compiles(etc_gym.baselines.make_rule("mixed_sigma_sf", get_plant("example1")))
    # its bad input is a user error: the command line prints one line and exits with 2, no traceback
    with pytest.raises(EtcGymError):
        etc_gym.baselines.make_rule("mixed_sigma_sf", get_plant("example1"), eta=-1)

    def evaluate_with_a_bad_floor(argv: list[str], prog: str) -> int:
        etc_gym.baselines.make_rule("mixed_sigma_sf", get_plant("example1"), eta=float(argv[0]))
        return 0

    monkeypatch.setattr(cli, "evaluate_main", evaluate_with_a_bad_floor)
    assert cli.main(["evaluate", "-0.5"]) == 2
    err = capsys.readouterr().err
    assert err == "error: eta must be a non-negative finite number, got -0.5\n"
    _run_test_block(test_src, "add_a_rule")


def test_add_a_rule_tutorial(tmp_path, monkeypatch, capsys):
    target, module_src, test_src = _files(RULE_PAGE)
    assert target.startswith("baselines/"), "a rule's file goes into baselines/ (etc_gym.baselines)"
    module_name = Path(target).stem
    if _in_place(target, module_src):  # found by the discovery at import
        assert "mixed_sigma_sf" in etc_gym.baselines.RULES
        _check_rule(module_name, test_src, monkeypatch, capsys)
        return
    (tmp_path / f"{module_name}.py").write_text(module_src)
    path = etc_gym.baselines.__path__
    path.append(str(tmp_path))
    try:
        rules = etc_gym.baselines.discover()
        assert rules[-1] == "mixed_sigma_sf" and etc_gym.baselines.RULES == rules  # the new module, found
        _check_rule(module_name, test_src, monkeypatch, capsys)
    finally:
        path.remove(str(tmp_path))
        if "mixed_sigma_sf" in RULE_CLASSES:
            unregister_rule("mixed_sigma_sf")
        _forget_modules(f"etc_gym.baselines.{module_name}")
        etc_gym.baselines.discover()


PLANT_IDS = {"etc_gym/CubicDecay-v0", "etc_gym/CubicDecay-Train-v0", "etc_gym/CubicDecay-Events-v0"}


def test_add_a_plant_tutorial(tmp_path, monkeypatch):
    target, module_src, test_src = _files(PLANT_PAGE)
    assert target.startswith("etc_gym/plants/builtin/"), "a plant's module goes into etc_gym/plants/builtin/"
    module_name = Path(target).stem
    from etc_gym.agents import hyperparams
    from etc_gym.plants.builtin import _FOUND, _MODULES
    from etc_gym.plants.registry import REGISTRY

    if _in_place(target, module_src):  # found by the discovery at import, its ids registered with the others
        assert REGISTRY.is_builtin("cubic_decay") and PLANT_IDS <= set(gym.registry)
        assert "cubic_decay" in hyperparams.HYPERPARAMS
        _run_test_block(test_src, "add_a_plant")
        return
    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path / "cache"))  # its analysis is cached here
    (tmp_path / f"{module_name}.py").write_text(module_src)
    path = etc_gym.plants.builtin.__path__
    path.append(str(tmp_path))
    before = set(gym.registry)
    try:
        found = etc_gym.plants.builtin.discover()
        assert "cubic_decay" in found and REGISTRY.is_builtin("cubic_decay")
        registration.register_envs()
        assert set(gym.registry) - before == PLANT_IDS
        _run_test_block(test_src, "add_a_plant")
    finally:
        path.remove(str(tmp_path))
        for env_id in set(gym.registry) - before:
            del gym.registry[env_id]
        for table in registration.BUILTIN_IDS.values():
            for env_id in [k for k, v in table.items() if v == "cubic_decay"]:
                del table[env_id]
        _FOUND.pop("cubic_decay", None)
        if module_name in _MODULES:
            _MODULES.remove(module_name)
        REGISTRY._plants = {k: v for k, v in REGISTRY._plants.items() if k[0] != "cubic_decay"}
        hyperparams.HYPERPARAMS.pop("cubic_decay", None)
        hyperparams.EVENT_HYPERPARAMS.pop("cubic_decay", None)
        _forget_modules(f"etc_gym.plants.builtin.{module_name}")
