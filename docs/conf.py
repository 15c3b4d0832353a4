"""Sphinx configuration of the etc-gym documentation (furo theme, MyST Markdown pages).

Build: ``python -m sphinx -W --keep-going -b html docs docs/_build/html`` (warnings are errors).
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

project = "etc-gym"
author = "the etc-gym authors"
copyright = "the etc-gym authors, MIT License"

try:
    from etc_gym import __version__ as release
except ImportError:  # pragma: no cover - the docs need the package installed (pip install -e ".[docs]")
    release = "unknown"
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.doctest",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# The tutorials folder is included by a glob (tutorials/index.md); a folder with no tutorial yet
# must not fail the build.
suppress_warnings = ["toc.empty_glob"]

myst_enable_extensions = ["dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

html_theme = "furo"
html_title = f"etc-gym {release}"
html_static_path: list[str] = ["_static"]
html_css_files = ["etc_gym.css"]  # long ids in tables wrap instead of widening the page
html_show_sourcelink = False

autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_preserve_defaults = True
# Methods inherited from Gymnasium and SB3 keep their own (Google-style) documentation there.
autodoc_inherit_docstrings = False
napoleon_google_docstring = False
napoleon_numpy_docstring = False

doctest_global_setup = "import numpy as np"


_MD_HEADING = re.compile(r"^(#{2,4}) +(.+?) *$")
_MD_TABLE_RULE = re.compile(r"^\|(\s*:?-{3,}:?\s*\|)+\s*$")


def _md_cells(line: str) -> list[str]:
    """The cells of a Markdown table row; a ``|`` inside a ``literal`` does not split."""
    cells, cell, literal = [], "", False
    body = line.strip()[1:]
    body = body[:-1] if body.endswith("|") else body
    k = 0
    while k < len(body):
        if body.startswith("``", k):
            literal = not literal
            cell += "``"
            k += 2
            continue
        if body[k] == "|" and not literal:
            cells.append(cell.strip())
            cell = ""
        else:
            cell += body[k]
        k += 1
    cells.append(cell.strip())
    return cells


def _markdown_docstring_to_rst(lines: list[str]) -> list[str]:
    """Markdown headings (``## Title``) and pipe tables in a docstring, as reStructuredText.

    A few docstrings (the environments' manuals, written as Gymnasium writes its environments'
    pages) use Markdown sections and tables; everything else is reStructuredText already.
    """
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        heading = _MD_HEADING.match(line)
        if heading:
            out += [f".. rubric:: {heading.group(2)}", ""]
            i += 1
            continue
        if line.lstrip().startswith("|") and i + 1 < len(lines) and _MD_TABLE_RULE.match(lines[i + 1].strip()):
            indent = line[: len(line) - len(line.lstrip())]
            rows = [_md_cells(line)]
            i += 2
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                rows.append(_md_cells(lines[i]))
                i += 1
            out += [f"{indent}.. list-table::", f"{indent}   :header-rows: 1", ""]
            for row in rows:
                for k, cell in enumerate(row):
                    out.append(f"{indent}   {'* -' if k == 0 else '  -'} {cell or ' '}")
            out.append("")
            continue
        out.append(line)
        i += 1
    return out


def _process_docstring(app, what, name, obj, options, lines):  # noqa: ANN001 - Sphinx's hook signature
    converted = _markdown_docstring_to_rst(list(lines))
    lines[:] = converted


def setup(app):  # noqa: ANN001
    app.connect("autodoc-process-docstring", _process_docstring)
    return {"parallel_read_safe": True}
