"""The tutorials "add a rule" and "add a plant" run as written: each page's code blocks are taken
from the markdown, the module is put where the page says (a folder added to the package's
``__path__``, found by the same discovery that runs at import), and the page's own test is run."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import gymnasium as gym

import etc_gym.baselines
import etc_gym.plants.builtin
from etc_gym.baselines.registry import RULE_CLASSES, unregister_rule
from etc_gym.envs import registration

TUTORIALS = Path(__file__).resolve().parent.parent / "docs" / "tutorials"


def _python_blocks(page: str) -> list[str]:
    """The ```python blocks of a tutorial page, in order."""
    text = (TUTORIALS / page).read_text()
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def _module_path(page: str) -> str:
    """The file the page asks to create first ("Create `path` with this content")."""
    match = re.search(r"Create `([\w/]+\.py)` with this content", (TUTORIALS / page).read_text())
    assert match, f"{page} names no file to create"
    return match.group(1)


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


def test_add_a_rule_tutorial(tmp_path):
    module_src, test_src = _python_blocks("add_a_rule.md")
    target = _module_path("add_a_rule.md")
    assert target.startswith("baselines/"), "a rule's file goes into baselines/ (etc_gym.baselines)"
    module_name = Path(target).stem
    (tmp_path / f"{module_name}.py").write_text(module_src)
    path = etc_gym.baselines.__path__
    path.append(str(tmp_path))
    try:
        rules = etc_gym.baselines.discover()
        assert rules[-1] == "mixed_sigma_sf" and etc_gym.baselines.RULES == rules  # the new module, found
        cls = RULE_CLASSES["mixed_sigma_sf"]
        # declared once, read everywhere: its parameters and the docs' table
        assert etc_gym.baselines.rule_parameters(cls) == ("sigma", "manifold", "order", "eta")
        assert "``mixed_sigma_sf``" in etc_gym.baselines.rules_table()
        # its condition is compiled by continuous monitoring (no second definition)
        from etc_gym.evaluation.fast_terms import compiles
        from etc_gym.plants import get_plant

        assert compiles(etc_gym.baselines.make_rule("mixed_sigma_sf", get_plant("example1")))
        _run_test_block(test_src, "add_a_rule")
    finally:
        path.remove(str(tmp_path))
        if "mixed_sigma_sf" in RULE_CLASSES:
            unregister_rule("mixed_sigma_sf")
        _forget_modules(f"etc_gym.baselines.{module_name}")
        etc_gym.baselines.discover()


def test_add_a_plant_tutorial(tmp_path, monkeypatch):
    module_src, test_src = _python_blocks("add_a_plant.md")
    target = _module_path("add_a_plant.md")
    assert target.startswith("etc_gym/plants/builtin/"), "a plant's module goes into etc_gym/plants/builtin/"
    module_name = Path(target).stem
    monkeypatch.setenv("ETC_GYM_CACHE", str(tmp_path / "cache"))  # its analysis is cached here
    (tmp_path / f"{module_name}.py").write_text(module_src)
    from etc_gym.agents import hyperparams
    from etc_gym.plants.builtin import _FOUND, _MODULES
    from etc_gym.plants.registry import REGISTRY

    path = etc_gym.plants.builtin.__path__
    path.append(str(tmp_path))
    before = set(gym.registry)
    try:
        found = etc_gym.plants.builtin.discover()
        assert "cubic_decay" in found and REGISTRY.is_builtin("cubic_decay")
        registration.register_envs()
        added = set(gym.registry) - before
        assert added == {
            "etc_gym/CubicDecay-v0",
            "etc_gym/CubicDecay-Train-v0",
            "etc_gym/CubicDecay-Events-v0",
        }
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
