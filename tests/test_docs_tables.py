"""The tables of plants, ids and rules in the README and the docs are what the registries give
(``tools/docs_tables.py``), and a plant or a rule added as the tutorials say leaves them right,
whether the tables are regenerated or not."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from tool_modules import load_tool

from etc_gym.baselines.registry import register_rule, unregister_rule
from etc_gym.baselines.rules import SigmaSF
from etc_gym.plants.builtin import BuiltinPlant
from etc_gym.plants.registry import BUILTIN_PLANTS

ROOT = Path(__file__).resolve().parents[1]


docs_tables = load_tool("docs_tables")


@pytest.fixture
def newcomers(monkeypatch):
    """A built-in plant and a rule more than the committed tables list, as the tutorials add them."""
    example1 = BUILTIN_PLANTS["example1"]
    plant = BuiltinPlant(name="aa_newcomer", env_name="Newcomer", spec=example1.spec, task=example1.task)
    monkeypatch.setitem(BUILTIN_PLANTS, plant.name, plant)  # the live mapping discovery fills

    @register_rule
    class Newcomer(SigmaSF):
        """``|e_v| >= sigma (|w| + |y|^(p+1))`` again, under :class:`another` name."""

        name = "newcomer_rule"

    yield plant.name, Newcomer.name
    unregister_rule(Newcomer.name)


@pytest.mark.parametrize("name", list(docs_tables.TABLES))
def test_each_table_is_what_the_registries_give(name):
    assert docs_tables.problems(name) == [], "run: python tools/docs_tables.py --write"


def test_the_tables_list_the_papers_plants_and_the_package_rules():
    for name, table in docs_tables.TABLES.items():
        listed = table.listed(docs_tables.committed(name))
        assert set(table.required) <= set(listed) <= set(table.registered())


def test_a_newcomer_leaves_the_committed_tables_right(newcomers):
    plant, rule = newcomers
    for name in docs_tables.TABLES:
        assert docs_tables.problems(name) == []
    assert plant not in docs_tables.committed("readme-ids") and rule not in docs_tables.committed("rules")


def test_writing_the_tables_adds_the_newcomer_and_keeps_them_right(newcomers, tmp_path):
    plant, rule = newcomers
    for page in {table.page for table in docs_tables.TABLES.values()}:
        (tmp_path / page).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / page, tmp_path / page)
    assert sorted(docs_tables.write(tmp_path)) == ["README.md", "README.md", "docs/environments.md", "docs/rules.md"]
    for name in docs_tables.TABLES:
        assert docs_tables.problems(name, tmp_path) == []
    ids = docs_tables.committed("environment-ids", tmp_path)
    assert f"| `{plant}` | `etc_gym/Newcomer-v0`: 3 ms / 25 s, no step limit |" in ids  # no page: no link
    rules = docs_tables.committed("rules", tmp_path)
    row = rules.splitlines()[-1]
    assert row.startswith(
        f"| `{rule}` | ``\\|e_v\\| >= sigma (\\|w\\| + \\|y\\|^(p+1))`` again, under ``another`` name."
    )
    assert f"`{rule}`." in docs_tables.committed("readme-rules", tmp_path)
    assert docs_tables.write(tmp_path) == []  # written once, nothing changes


def test_a_table_with_an_unknown_entry_or_other_text_is_wrong(tmp_path):
    page = tmp_path / "docs" / "rules.md"
    page.parent.mkdir()
    text = (ROOT / "docs" / "rules.md").read_text()
    page.write_text(text.replace("| `never` | Never update", "| `never_ever` | Never update"))
    assert docs_tables.problems("rules", tmp_path) == [
        "rules (docs/rules.md) lists ['never_ever'], which are not registered",
        "rules (docs/rules.md) lacks ['never']",
    ]
    page.write_text(text.replace("| `period` (required) |", "| `period` |"))
    assert docs_tables.problems("rules", tmp_path) == [
        f"rules (docs/rules.md) is not what the registries give for {list(docs_tables.PACKAGE_RULES)}"
    ]


def test_the_command_checks_and_says_how_to_fix(capsys):
    assert docs_tables.main([]) == 0
    assert "4 tables are what the registries give" in capsys.readouterr().out
