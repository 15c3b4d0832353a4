"""The README and the documentation say what the code does, and only what belongs in them.

The README's test command is the one CI runs; every page the site lists exists and every plant
page shows its picture; no tracker references and no commit hashes outside ``CHANGELOG.md``.  The
tables of plants, ids and rules are generated from the registries: ``tests/test_docs_tables.py``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
TEST_COMMAND = "python -m pytest -n 2 tests"


def _pages() -> list[Path]:
    return sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)


def _texts() -> dict[str, str]:
    texts = {"README.md": README.read_text()}
    texts.update({p.relative_to(ROOT).as_posix(): p.read_text() for p in _pages()})
    return texts


def test_readme_is_short_and_starts_with_the_two_commands() -> None:
    lines = README.read_text().splitlines()
    assert 100 <= len(lines) <= 200, f"the README has {len(lines)} lines (about 150 wanted)"
    first_block = lines[lines.index("```bash") + 1 : lines.index("```")]
    assert lines.index("```bash") < 5, "the commands come first"
    assert len(first_block) == 2
    assert first_block[0].endswith("python train.py") and '".[fast]"' in first_block[0]
    assert first_block[1].endswith(f"&& {TEST_COMMAND}")
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert TEST_COMMAND in [line.strip() for line in ci], ".ci/run runs the README's test command"
    # the same extras as CI (the docs extra too), so a fresh machine skips nothing CI runs for a package
    extras = re.compile(r'pip install (?:--quiet )?-e "\.\[([a-z,]+)\]"')
    readme_extras = set(extras.search(first_block[1]).group(1).split(","))  # type: ignore[union-attr]
    ci_extras = {e for line in ci if (m := extras.search(line)) for e in m.group(1).split(",")}
    assert readme_extras == ci_extras, (readme_extras, ci_extras)


def test_every_page_is_in_a_toctree_and_exists() -> None:
    index = (DOCS / "index.md").read_text()
    entries = []
    for block in re.findall(r"```\{toctree\}\n(.*?)```", index, re.S):
        entries += [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.startswith(":")]
    assert "tutorials/*" in entries, "the tutorials are included by a glob"
    listed = {e for e in entries if "*" not in e}
    for entry in listed:
        assert (DOCS / f"{entry}.md").is_file(), entry
    reached = listed | {"index"} | {f"tutorials/{p.stem}" for p in (DOCS / "tutorials").glob("*.md")}
    for sub in ("api/index",):
        block = re.search(r"```\{toctree\}\n(.*?)```", (DOCS / f"{sub}.md").read_text(), re.S)
        assert block
        reached |= {f"api/{ln.strip()}" for ln in block.group(1).splitlines() if ln.strip() and ":" not in ln}
    for page in _pages():
        name = page.relative_to(DOCS).with_suffix("").as_posix()
        assert name in reached, f"docs/{name}.md is in no toctree"


@pytest.mark.parametrize("plant", sorted(p.stem for p in (DOCS / "plants").glob("*.md")))
def test_each_plant_page_shows_its_picture(plant: str) -> None:
    text = (DOCS / "plants" / f"{plant}.md").read_text()
    assert f"](../render_{plant}.png)" in text
    assert (DOCS / f"render_{plant}.png").stat().st_size > 10_000


def test_relative_links_and_images_resolve() -> None:
    for name, text in _texts().items():
        base = (ROOT / name).parent
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target) or target.startswith("#"):
                continue
            path = target.split("#", 1)[0]
            assert (base / path).exists(), f"{name} links to {target}, which does not exist"


TRACKER = re.compile(r"\bissues? \d+\b|(?<![\w&/#])#\d+\b", re.I)


def test_no_tracker_references() -> None:
    for name, text in _texts().items():
        found = TRACKER.findall(text)
        assert not found, f"{name} refers to the tracker: {found}"


def test_no_commit_hashes_outside_the_changelog() -> None:
    git = shutil.which("git")
    if git is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: commit hashes cannot be told from other hex words")
    candidates: dict[str, str] = {}
    for name, text in _texts().items():
        for word in re.findall(r"\b[0-9a-f]{7,40}\b", text):
            if re.search(r"[a-f]", word) and re.search(r"[0-9]", word):
                candidates.setdefault(word, name)
    for word, name in candidates.items():
        resolved = subprocess.run(
            [git, "-C", str(ROOT), "rev-parse", "--verify", "--quiet", f"{word}^{{commit}}"],
            capture_output=True,
            text=True,
        )
        assert resolved.returncode != 0, f"{name} names commit {word}: commit hashes belong in CHANGELOG.md"


def test_docs_say_the_jit_is_the_default() -> None:
    """``ETC_GYM_JIT=1`` is not what turns the JIT on: it is on where numba is installed."""
    for name, text in {**_texts(), "pyproject.toml": (ROOT / "pyproject.toml").read_text()}.items():
        for line in text.splitlines():
            if "ETC_GYM_JIT=1" in line and "optional" in line.lower():
                pytest.fail(f"{name} says the JIT is optional behind ETC_GYM_JIT=1: {line.strip()}")
