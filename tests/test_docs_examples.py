"""The documentation's examples run: docstring ``>>>`` examples, the site's doctest blocks, the README's code.

* every module of the installed package whose source has a ``>>>`` example is run through
  :mod:`doctest` (so a new example is collected without a list to keep);
* every ```` ```{doctest} ```` block of ``docs/**/*.md`` runs, the blocks of one page in order in
  one namespace (as ``sphinx.ext.doctest`` runs a page's default group);
* every ```` ```python ```` block of ``README.md`` runs, in a temporary folder, except one marked
  ``<!-- docs-test: skip (...) -->`` on the line before (it says why, e.g. minutes of training).
"""

from __future__ import annotations

import doctest
import importlib
import re
from pathlib import Path

import pytest

import etc_gym

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
OPTIONS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE

SKIP_MARK = "<!-- docs-test: skip"


def _package_dirs() -> dict[str, Path]:
    """Import name -> folder of each top-level part of the installed package."""
    import etc_gym.agents
    import etc_gym.baselines

    return {
        "etc_gym": Path(etc_gym.__file__).parent,
        "etc_gym.agents": Path(etc_gym.agents.__file__).parent,
        "etc_gym.baselines": Path(etc_gym.baselines.__file__).parent,
    }


def _modules_with_examples() -> list[str]:
    found: set[str] = set()
    dirs = _package_dirs()
    for prefix, folder in dirs.items():
        for path in sorted(folder.rglob("*.py")):
            relative = path.relative_to(folder)
            if prefix == "etc_gym" and relative.parts[0] in ("agents", "baselines"):
                continue  # an installed wheel nests them; they are scanned under their own names
            if ">>>" not in path.read_text(encoding="utf-8"):
                continue
            parts = list(relative.with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found.add(".".join([prefix, *parts]))
    return sorted(found)


MODULES = _modules_with_examples()


def _fenced_blocks(text: str, info: str) -> list[tuple[int, str, str]]:
    """``(line, preceding line, body)`` of each fenced block whose info string is ``info``."""
    lines = text.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].strip() == f"```{info}":
            start = i
            i += 1
            body = []
            while i < len(lines) and lines[i].strip() != "```":
                body.append(lines[i])
                i += 1
            previous = lines[start - 1] if start > 0 else ""
            blocks.append((start + 1, previous, "\n".join(body) + "\n"))
        i += 1
    return blocks


DOC_PAGES = sorted(
    p for p in DOCS.rglob("*.md") if "_build" not in p.parts and _fenced_blocks(p.read_text(), "{doctest}")
)


def test_examples_are_found() -> None:
    """The collection is not vacuous: the baselines' example and the site's pages are there."""
    assert "etc_gym.baselines" in MODULES
    names = {p.relative_to(DOCS).as_posix() for p in DOC_PAGES}
    assert {"environments.md", "rules.md", "evaluation.md", "scenarios.md", "theory.md"} <= names
    assert {"plants/example1.md", "plants/example2.md", "plants/mip.md"} <= names


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name: str) -> None:
    module = importlib.import_module(name)
    tests = doctest.DocTestFinder(exclude_empty=True).find(module, name)
    runner = doctest.DocTestRunner(optionflags=OPTIONS)
    for test in tests:
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0, f"{name} has '>>>' in its source but doctest found no example"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (output above)"


@pytest.mark.parametrize("page", DOC_PAGES, ids=lambda p: p.relative_to(DOCS).as_posix())
def test_site_doctest_blocks_run(page: Path) -> None:
    parser = doctest.DocTestParser()
    runner = doctest.DocTestRunner(optionflags=OPTIONS)
    namespace: dict[str, object] = {"__name__": "docs_page"}
    attempted = 0
    for line, _previous, body in _fenced_blocks(page.read_text(), "{doctest}"):
        test = parser.get_doctest(body, namespace, f"{page.name}:{line}", str(page), line)
        result = runner.run(test, clear_globs=False)
        namespace = test.globs  # DocTest copies its globals: carry them to the page's next block
        attempted += result.attempted
        assert result.failed == 0, (
            f"{page.name}, block at line {line}: {result.failed} example(s) failed (output above)"
        )
    assert attempted > 0


README_BLOCKS = _fenced_blocks(README.read_text(), "python")


def test_readme_has_python_blocks() -> None:
    runnable = [b for b in README_BLOCKS if not b[1].strip().startswith(SKIP_MARK)]
    assert len(runnable) >= 2, "the README's gym.make loop and its rule + evaluate snippet run in the tests"
    for _line, previous, _body in README_BLOCKS:
        if previous.strip().startswith(SKIP_MARK):
            assert re.match(r"<!-- docs-test: skip \(.+\) -->", previous.strip()), "a skipped block says why"


@pytest.mark.parametrize(
    "line,body",
    [
        pytest.param(line, body, id=f"README.md:{line}")
        for line, previous, body in README_BLOCKS
        if not previous.strip().startswith(SKIP_MARK)
    ],
)
def test_readme_python_blocks_run(line: int, body: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # whatever a block writes stays out of the checkout
    code = compile(body, f"README.md:{line}", "exec")
    exec(code, {"__name__": "readme_block"})


def test_readme_loop_is_the_papers_rule() -> None:
    """The README's hand-written loop (update when ``|e_v|`` reaches the threshold) makes the
    updates of the ``sigma_sf`` rule from the same start: the loop is what its comment says."""
    import gymnasium as gym

    from etc_gym.baselines import make_rule
    from etc_gym.evaluation import evaluate
    from etc_gym.plants import get_plant

    loop = next(body for _line, _previous, body in README_BLOCKS if "while not (terminated or truncated)" in body)
    action_line = next(ln.strip() for ln in loop.splitlines() if ln.strip().startswith("action = "))
    env = gym.make("etc_gym:etc_gym/CenterManifoldExample1-v0")
    obs, info = env.reset(seed=0, options={"initial_set": "paper", "index": 0})
    terminated = truncated = False
    updates = 0
    namespace: dict[str, object] = {}
    while not (terminated or truncated):
        namespace["info"] = info
        exec(action_line, namespace)
        action = namespace["action"]
        updates += int(action)
        obs, reward, terminated, truncated, info = env.step(action)
    plant = get_plant("example1")
    first_start = plant.initial_set("paper")[:1]
    rule = evaluate(make_rule("sigma_sf", plant), first_start)
    # reset's own update at t_0 is counted by the evaluator, not by the loop's actions
    assert rule.episodes[0].updates in (updates, updates + 1)
    assert etc_gym.ENV_IDS  # the ids the README uses are registered by importing etc_gym
