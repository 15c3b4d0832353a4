"""The tutorials' files, taken from the tutorial pages and put in place in a copy of the checkout.

A tutorial page (``docs/tutorials/*.md``) asks for each file it adds with a sentence
"Create `path` ..." followed by a ```python block (the whole file), and lists the files a newcomer
touches in a plain block under the heading "What the newcomer's change touches".  This tool reads
both, refuses a page whose two lists differ, and writes the files::

    python tools/apply_tutorials.py --copy-to DEST     # copy the checkout to DEST, then add the files
    python tools/apply_tutorials.py --list             # the files of each page, written nowhere

CI (``.ci/run``) runs the whole test suite in such a copy: a plant and a rule added exactly as the
tutorials say must leave every test green.  The checkout itself is never written to.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = ("docs/tutorials/add_a_plant.md", "docs/tutorials/add_a_rule.md")
"""The tutorial pages that add files, in the order they are applied."""

_CREATE = re.compile(r"Create `([\w./-]+)`")
_BLOCK = re.compile(r"^```python\n(.*?)^```$", re.S | re.M)
_TOUCHED = re.compile(r"^## What the newcomer's change touches\n\n```\n(.*?)^```$", re.S | re.M)
_SKIP = {".git", ".ci-venv", ".ci-cache", ".venv", "build", "runs", "reproduction", "__pycache__", ".pytest_cache"}
"""Folders never copied when the checkout is not a git work tree (besides ``*.egg-info`` and ``docs/_build``)."""


class TutorialError(ValueError):
    """A page whose files cannot be told, or a destination that must not be written."""


def tutorial_files(page: str | Path, root: Path = ROOT) -> dict[str, str]:
    """The files a tutorial page creates: path (relative to the repository) -> content.

    Each "Create `path`" takes the first ```python block after it.

    :raises TutorialError: a page that creates no file, a "Create" without a block after it, a
        path created twice, or files other than those the page lists as touched.
    """
    text = (root / page).read_text()
    files: dict[str, str] = {}
    for match in _CREATE.finditer(text):
        block = _BLOCK.search(text, match.end())
        if block is None:
            raise TutorialError(f"{page}: no ```python block follows 'Create `{match.group(1)}`'")
        path = match.group(1)
        if path in files:
            raise TutorialError(f"{page} creates {path} twice")
        files[path] = block.group(1)
    if not files:
        raise TutorialError(f"{page} creates no file ('Create `path` ...' before a ```python block)")
    touched = touched_files(page, root)
    if sorted(touched) != sorted(files):
        raise TutorialError(f"{page} lists {sorted(touched)} as touched but creates {sorted(files)}")
    return files


def touched_files(page: str | Path, root: Path = ROOT) -> list[str]:
    """The paths listed under the page's heading "What the newcomer's change touches"."""
    text = (root / page).read_text()
    block = _TOUCHED.search(text)
    if block is None:
        raise TutorialError(f"{page} has no block under '## What the newcomer's change touches'")
    return [line.split()[0] for line in block.group(1).splitlines() if line.strip()]


def _tracked(root: Path) -> list[str] | None:
    """The files git would put in a clone of ``root`` plus the untracked ones it does not ignore
    (None: not a git work tree)."""
    git = shutil.which("git")
    if git is None or not (root / ".git").exists():
        return None
    out = subprocess.run(
        [git, "-C", str(root), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        capture_output=True,
        check=True,
    )
    return [name for name in out.stdout.decode().split("\0") if name and (root / name).is_file()]


def copy_checkout(dest: Path, root: Path = ROOT) -> None:
    """Copy the checkout to ``dest`` (which must not exist, or be an empty folder): in a git work
    tree its tracked and untracked-but-not-ignored files, else every file outside the build, run and
    environment folders.  The copy has no ``.git``."""
    dest = Path(dest)
    if dest.exists() and any(dest.iterdir()):
        raise TutorialError(f"{dest} is not empty")
    if dest.resolve().is_relative_to(root.resolve()):
        raise TutorialError(f"{dest} is inside the checkout {root}: copy it elsewhere (e.g. under /tmp)")
    names = _tracked(root)
    if names is None:

        def ignore(folder: str, entries: list[str]) -> set[str]:
            skip = {e for e in entries if e in _SKIP or e.endswith(".egg-info")}
            return skip | ({"_build"} if Path(folder).name == "docs" else set())

        shutil.copytree(root, dest, ignore=ignore, symlinks=True, dirs_exist_ok=True)
        return
    for name in names:
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / name, target, follow_symlinks=False)


def apply(dest: Path, pages: tuple[str, ...] = TUTORIALS, root: Path = ROOT) -> list[str]:
    """Write the files of ``pages`` (read in ``root``) into the copy ``dest``; the paths written (a
    file already there with the page's text is left as it is: applying twice changes nothing).

    :raises TutorialError: ``dest`` is the checkout itself, a file of another text is there already
        (the tutorials add new files only), or a page's files cannot be told.
    """
    dest = Path(dest)
    if dest.resolve() == root.resolve():
        raise TutorialError(f"{dest} is the checkout itself: apply the tutorials to a copy (--copy-to)")
    files = {path: text for page in pages for path, text in tutorial_files(page, root).items()}
    other = [path for path, text in files.items() if (dest / path).exists() and (dest / path).read_text() != text]
    if other:
        raise TutorialError(f"{dest} has {other} already, not as the tutorials write them: they add new files only")
    written = []
    for path, text in files.items():
        target = dest / path
        if target.exists():
            continue  # in place already (the checkout copied had the tutorials applied)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--copy-to", type=Path, metavar="DEST", help="copy the checkout to DEST and add the files")
    action.add_argument("--list", action="store_true", help="print the files of each tutorial page")
    args = parser.parse_args(argv)
    try:
        if args.list:
            for page in TUTORIALS:
                print(f"{page}: {', '.join(tutorial_files(page))}")
            return 0
        for page in TUTORIALS:
            tutorial_files(page)  # every page readable before anything is copied
        copy_checkout(args.copy_to)
        written = apply(args.copy_to)
        for page in TUTORIALS:
            for path in tutorial_files(page):
                print(f"{'wrote' if path in written else 'in place:'} {args.copy_to / path}")
    except TutorialError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
