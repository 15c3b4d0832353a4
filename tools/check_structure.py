"""The package's structure rules, checked on its source (CI runs this with the layer contract):

* no cycle of imports between etc-gym's modules, counting every import (at the top, inside a
  function, under ``TYPE_CHECKING``);
* no private name (``_name``) imported from another etc-gym module;
* every import names the module that defines the name: not an ordinary module that only imports
  it (a package's ``__init__`` may collect its public names), and a module imports no name it does
  not use (a silent re-export).

    python tools/check_structure.py            # exit 1 and one line per breach
    python tools/check_structure.py --stats    # also the module sizes (lines) and the largest modules

A breach in a file that another change is rewriting may wait in :data:`WAITING`, with the fix it
needs: it is counted on stderr, not failed; an entry that no longer occurs fails (delete it).
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"etc_gym": ROOT / "etc_gym", "etc_gym.agents": ROOT / "agents", "etc_gym.baselines": ROOT / "baselines"}

WAITING: dict[str, str] = {}
"""Breaches waiting for a file under another change, by ``path: message`` (no line number), with the fix."""


def modules() -> dict[str, Path]:
    """Every module of the package, by its dotted name."""
    out: dict[str, Path] = {}
    for package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            relative = path.relative_to(folder).with_suffix("")
            parts = [p for p in relative.parts if p != "__init__"]
            name = ".".join([package, *parts])
            if package == "etc_gym" and parts and parts[0] in ("agents", "baselines"):
                continue  # (not a folder of etc_gym in the checkout)
            out[name] = path
    return out


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(name: str, path: Path, known: dict[str, Path]) -> list[tuple[str, str | None, int]]:
    """``(imported module, imported name or None, line)`` for every import of etc-gym's modules."""
    tree = ast.parse(path.read_text(), str(path))
    out: list[tuple[str, str | None, int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known:
                    out.append((alias.name, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(name, node, path.name == "__init__.py")
            for alias in node.names:
                full = f"{target}.{alias.name}"
                if full in known:  # a submodule
                    out.append((full, None, node.lineno))
                elif target in known:
                    out.append((target, alias.name, node.lineno))
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _used_names(tree: ast.Module) -> set[str]:
    """Names a module's code uses (loads, annotations), not counting ``__all__`` or docstrings."""
    return {node.id for node in ast.walk(tree) if isinstance(node, ast.Name) and not isinstance(node.ctx, ast.Store)}


def defined_names(tree: ast.Module) -> set[str]:
    """Names a module defines at its top level (functions, classes, assignments), also in ``if``/``try`` blocks."""
    names: set[str] = set()

    def collect(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, ast.Assign):
                for target in node.targets:
                    for sub in ast.walk(target):
                        if isinstance(sub, ast.Name):
                            names.add(sub.id)
            elif isinstance(node, (ast.AnnAssign, ast.AugAssign)) and isinstance(node.target, ast.Name):
                names.add(node.target.id)
            elif isinstance(node, (ast.If, ast.Try)):
                collect(node.body)
                collect(getattr(node, "orelse", []))
                for handler in getattr(node, "handlers", []):
                    collect(handler.body)

    collect(tree.body)
    return names


def _without_line(problem: str) -> str:
    """``path:line: message`` as ``path: message`` (the key of :data:`WAITING`)."""
    path, sep, rest = problem.partition(":")
    line, sep2, message = rest.partition(": ")
    return f"{path}: {message}" if sep and sep2 and line.isdigit() else problem


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stats", action="store_true", help="print the module sizes too")
    args = parser.parse_args()
    known = modules()
    problems: list[str] = []
    graph: dict[str, set[str]] = {}
    trees = {name: ast.parse(path.read_text(), str(path)) for name, path in known.items()}
    defined = {name: defined_names(tree) for name, tree in trees.items()}
    for name, path in known.items():
        found = imports(name, path, known)
        graph[name] = {target for target, _, _ in found if target != name}
        tree = ast.parse(path.read_text(), str(path))
        used = _used_names(tree)
        for target, imported, line in found:
            if imported is None:
                continue
            if imported.startswith("_") and not imported.startswith("__"):
                problems.append(f"{path.relative_to(ROOT)}:{line}: imports the private name {imported} of {target}")
            elif known[target].name != "__init__.py" and imported not in defined[target] and imported != "*":
                problems.append(
                    f"{path.relative_to(ROOT)}:{line}: imports {imported} from {target}, which does not define it"
                )
        if path.name != "__init__.py":
            for node in tree.body:
                if isinstance(node, ast.ImportFrom):
                    target = _resolve(name, node, False)
                    if target not in known:
                        continue
                    for alias in node.names:
                        local = alias.asname or alias.name
                        if local not in used:
                            problems.append(
                                f"{path.relative_to(ROOT)}:{node.lineno}: {local} is imported from {target} "
                                "but not used here (a re-export: import it from where it is defined)"
                            )
    for component in cycles(graph):
        problems.append("import cycle: " + " <-> ".join(component))
    waiting = [p for p in problems if _without_line(p) in WAITING]
    problems = [p for p in problems if _without_line(p) not in WAITING]
    found = {_without_line(p) for p in waiting}
    problems += [
        f"stale WAITING entry (fixed: delete it from tools/check_structure.py): {key}"
        for key in WAITING
        if key not in found
    ]
    for problem in problems:
        print(problem)
    if waiting:
        print(
            f"note: {len(waiting)} breaches wait for files under another change (WAITING in {Path(__file__).name})",
            file=sys.stderr,
        )
        for problem in waiting if args.stats else []:
            print(f"  waiting: {problem}  -- fix: {WAITING[_without_line(problem)]}", file=sys.stderr)
    if args.stats:
        sizes = sorted(((len(p.read_text().splitlines()), n) for n, p in known.items()), reverse=True)
        print(f"{len(sizes)} modules, {sum(s for s, _ in sizes)} lines; largest:")
        for size, name in sizes[:10]:
            print(f"  {size:5d}  {name}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
