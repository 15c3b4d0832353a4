"""``tools/apply_tutorials.py``: the files of the tutorial pages, put in place in a copy of the checkout
(what CI runs the whole suite in), never in the checkout itself."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from tool_modules import load_tool

ROOT = Path(__file__).resolve().parents[1]


tool = load_tool("apply_tutorials")


def test_each_page_gives_the_files_it_lists_as_touched():
    plant = tool.tutorial_files("docs/tutorials/add_a_plant.md")
    rule = tool.tutorial_files("docs/tutorials/add_a_rule.md")
    assert list(plant) == ["etc_gym/plants/builtin/cubic_decay.py", "tests/test_cubic_decay.py"]
    assert list(rule) == ["baselines/mixed_threshold.py", "tests/test_mixed_threshold.py"]
    assert plant["etc_gym/plants/builtin/cubic_decay.py"].startswith('"""A 2-state plant')
    assert "PLANT = BuiltinPlant(" in plant["etc_gym/plants/builtin/cubic_decay.py"]
    assert rule["tests/test_mixed_threshold.py"].lstrip().startswith("import numpy as np")
    for text in (*plant.values(), *rule.values()):
        compile(text, "<tutorial>", "exec")  # whole files, not fragments


def _page(tmp_path: Path, body: str) -> str:
    (tmp_path / "page.md").write_text(body)
    return "page.md"


TOUCHED = "## What the newcomer's change touches\n\n```\na.py   (new)\n```\n"


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("Nothing to create.\n\n" + TOUCHED, "creates no file"),
        ("Create `a.py` with this content.\n\nno block\n" + TOUCHED, r"no ```python block follows 'Create `a.py`'"),
        ("Create `a.py`:\n\n```python\nx = 1\n```\n", "has no block under"),
        (
            "Create `b.py`:\n\n```python\nx = 1\n```\n\n" + TOUCHED,
            r"lists \['a.py'\] as touched but creates \['b.py'\]",
        ),
        ("Create `a.py`:\n\n```python\nx = 1\n```\nCreate `a.py`:\n\n```python\ny = 1\n```\n" + TOUCHED, "twice"),
    ],
)
def test_a_page_whose_files_cannot_be_told_is_refused(tmp_path, body, message):
    with pytest.raises(tool.TutorialError, match=message):
        tool.tutorial_files(_page(tmp_path, body), root=tmp_path)


def test_the_files_go_into_a_copy_and_never_into_the_checkout(tmp_path):
    before = {path: (ROOT / path).exists() for page in tool.TUTORIALS for path in tool.tutorial_files(page)}
    with pytest.raises(tool.TutorialError, match="the checkout itself"):
        tool.apply(ROOT)
    with pytest.raises(tool.TutorialError, match="inside the checkout"):
        tool.copy_checkout(ROOT / "runs" / "copy")
    copy = tmp_path / "copy"
    tool.copy_checkout(copy)
    assert (copy / "pyproject.toml").read_text() == (ROOT / "pyproject.toml").read_text()
    assert (copy / "tests" / "test_tutorials.py").is_file() and (copy / "tools" / "apply_tutorials.py").is_file()
    assert not (copy / ".git").exists() and not (copy / ".ci-venv").exists()
    files = {path: text for page in tool.TUTORIALS for path, text in tool.tutorial_files(page).items()}
    written = tool.apply(copy)
    # all four, unless this checkout is CI's copy with the tutorials in place (then copied with it)
    assert written == [path for path, there in before.items() if not there]
    for path, text in files.items():
        assert (copy / path).read_text() == text
    assert tool.apply(copy) == []  # applied twice: nothing changes
    (copy / "baselines" / "mixed_threshold.py").write_text("# another rule of the same name\n")
    with pytest.raises(tool.TutorialError, match=r"\['baselines/mixed_threshold.py'\] already, not as the tutorials"):
        tool.apply(copy)  # new files only
    with pytest.raises(tool.TutorialError, match="not empty"):
        tool.copy_checkout(copy)
    assert {path: (ROOT / path).exists() for path in before} == before  # the checkout is as it was


def test_the_command_copies_applies_and_lists(tmp_path):
    copy = tmp_path / "copy"
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "apply_tutorials.py"), "--copy-to", str(copy)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    paths = ["etc_gym/plants/builtin/cubic_decay.py", "tests/test_cubic_decay.py", "baselines/mixed_threshold.py"]
    paths.append("tests/test_mixed_threshold.py")
    in_place = (ROOT / paths[0]).exists()  # CI's copy: the checkout has them, the copy of it too
    assert lines == [f"{'in place:' if in_place else 'wrote'} {copy / path}" for path in paths]
    assert (copy / "baselines" / "mixed_threshold.py").is_file()
    again = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "apply_tutorials.py"), "--copy-to", str(copy)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert again.returncode == 2 and again.stderr.startswith("error: ") and "not empty" in again.stderr
    listed = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "apply_tutorials.py"), "--list"], capture_output=True, text=True
    )
    assert listed.stdout.splitlines() == [
        "docs/tutorials/add_a_plant.md: etc_gym/plants/builtin/cubic_decay.py, tests/test_cubic_decay.py",
        "docs/tutorials/add_a_rule.md: baselines/mixed_threshold.py, tests/test_mixed_threshold.py",
    ]
