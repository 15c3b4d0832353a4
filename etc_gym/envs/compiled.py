"""A plant's compiled step: :mod:`etc_gym.envs.step`, :mod:`etc_gym.envs.step_observation` and
:mod:`etc_gym.envs.loops` compiled by numba
with the plant's generated kernels, one module per plant.

:func:`compiled_plant` returns the loops of :mod:`etc_gym.envs.loops` (numba dispatchers) for a
plant (and, under a model mismatch, the plant it integrates).  The module's text is the source of
the three modules, written once, followed by the plant's kernel source
(:meth:`~etc_gym.plants.kernels.PlantKernels.scalar_source`: the vector field ``_f``, the
controller ``_control``, ``_lyapunov``, ``_diagnostics``, ``_inside``), which replaces the stand-ins
of :mod:`etc_gym.envs.step`; the integrated plant's vector field becomes ``_true_f`` (the plant's
own ``_f`` without a mismatch).  numba compiles each function at its first call, the calls
between them resolving to the compiled ones; every printed numpy function is libm's
(:func:`~etc_gym.plants.codegen.compiled_function_source`), as on Python floats, so the results
are the same on every CPU (numba does not reassociate or fuse operations without ``fastmath``,
and etc-gym asks numba not to use Intel's SVML: ``NUMBA_DISABLE_INTEL_SVML``).

Compiled once per machine, not per process: the module's text is written to
``<cache>/jit/etc_gym_jit_<hash of its text>.py`` (a folder only the user can write) and compiled
with numba's ``cache=True``, so a second process loads the machine code instead of compiling
(:mod:`etc_gym.envs.jit_module`).  ``NUMBA_DISABLE_JIT=1`` runs the same functions interpreted
(slow; for debugging and for the tests that compare the two).

Every function is compiled with ``nogil=True``: ``ETC_GYM_JIT_THREADS=k``
(:func:`etc_gym.variables.jit_threads`) has the core run a large batch's step
(:func:`~etc_gym.envs.loops.step_rows`) in ``k`` blocks of rows on ``k`` threads at once: the same
operations per row, on more cores.  Off by default: a parallel step waits for its slowest thread.
"""

from __future__ import annotations

import ast
import inspect
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from etc_gym.envs import loops, step, step_observation
from etc_gym.envs.jit_module import run_module
from etc_gym.plants.codegen import compiled_function_source

if TYPE_CHECKING:
    from etc_gym.plants.numeric import Plant

__all__ = ["CompiledPlant", "compiled_plant", "entry_point", "module_text", "NUMBA_OPTIONS"]

NUMBA_OPTIONS: dict[str, Any] = {"nogil": True, "error_model": "numpy"}
"""numba's options for every compiled function (``error_model="numpy"``: ``x / 0`` is inf, as in numpy)."""

INLINED = frozenset({"check_period", "advance", "rk4", "hold_test", "allowed_hold", "members_hold", "members_update"})
"""Functions numba inlines into their callers (``inline="always"``, in numba's own IR: the same
operations in the same order).  LLVM leaves these large functions as calls, and a call passes the
settings (:class:`~etc_gym.envs.step.StepSettings`) and the episode by value, on every row of
every loop: inlined, the batched step of Example 1 takes about a tenth less time."""

_NOT_COMPILED = {"tuple_setitem"}
"""Functions of the module text that numba does not compile (numba's own intrinsic replaces it)."""


@dataclass
class CompiledPlant:
    """The compiled loops of one plant (the functions of :mod:`etc_gym.envs.loops`, by name) and
    the module they live in."""

    functions: dict[str, Any]
    on_disk: bool
    """Whether numba caches the machine code on disk (the module's file is in the trusted cache)."""
    namespace: dict[str, Any]

    def __getattr__(self, name: str) -> Any:
        try:
            return self.functions[name]
        except KeyError:
            raise AttributeError(name) from None


def entry_point(function: Any, arguments: tuple[Any, ...]) -> Any:
    """The compiled entry of a numba ``function`` for ``arguments``' types (compiled or loaded from
    numba's cache now): calling it skips the dispatcher's typing of every argument (about 2 us for
    the 28 arguments of :func:`~etc_gym.envs.loops.step_rows`), for a caller that passes
    arguments of those very types on every call (the single env).  Under ``NUMBA_DISABLE_JIT``,
    the function itself."""
    import numba

    if not hasattr(function, "overloads"):
        return function
    signature = tuple(numba.typeof(value) for value in arguments)
    function.compile(signature)
    return function.overloads[signature].entry_point


_COMPILED: dict[tuple[str, ...], CompiledPlant] = {}


def _source(module: Any) -> str:
    """A module's source without its ``from __future__`` import (the generated text has its own),
    its classes imported from the module instead of defined again.

    numba types a named tuple by its class and pickles that type into its cache by the class's
    module and name: the classes of :mod:`etc_gym.envs.step` (``StepSettings``, ``Episode``,
    ``PeriodInfo``) must be the importable ones, shared by every plant's module (a class defined
    in one generated module would be looked up in it when another process loads a cache entry).
    The text keeps their source as comments, so that a change to them still changes the module's
    text, and with it its name and numba's cache."""
    source = inspect.getsource(module)
    lines = source.splitlines()
    tree = ast.parse(source)
    classes = [node for node in tree.body if isinstance(node, ast.ClassDef)]
    drop: set[int] = set()
    for node in classes:
        drop.update(range(node.lineno - 1, node.end_lineno or node.lineno))
    first = classes[0].lineno - 1 if classes else -1
    kept = []
    for i, line in enumerate(lines):
        if i == first:
            names = ", ".join(node.name for node in classes)
            kept.append(f"from {module.__name__} import {names}  # the classes below, shared by every plant's module")
        if not line.startswith("from __future__"):
            kept.append("# " + line if i in drop else line)
    return "\n".join(kept)


def _renamed(lines: list[str], prefix: str) -> str:
    """Kernel source with every function it defines renamed ``<prefix><name>`` (and its calls)."""
    tree = ast.parse("\n".join(lines))
    defined = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}

    class Rename(ast.NodeTransformer):
        def visit_FunctionDef(self, node: ast.FunctionDef) -> ast.AST:
            node.name = prefix + node.name
            self.generic_visit(node)
            return node

        def visit_Name(self, node: ast.Name) -> ast.AST:
            if node.id in defined:
                node.id = prefix + node.id
            return node

    return ast.unparse(Rename().visit(tree))


def module_text(plant: Plant, true_plant: Plant | None = None) -> str:
    """The text of ``plant``'s compiled module (``true_plant``: the plant it integrates, if another)."""
    src = plant.kernels.scalar_source()
    names = set(src.names) | {"numpy.sqrt"}
    true_lines: list[str] = []
    if true_plant is not None:
        true_src = true_plant.kernels.scalar_source()
        names |= set(true_src.names)
        true_lines = [
            "# -- the integrated (mismatched) plant's kernels: its vector field is _true_f",
            _renamed(true_src.lines, "_true"),
        ]
    return "\n".join(
        [
            f'"""The compiled step of plant {plant.name!r}, generated by etc_gym.envs.compiled (rewritten when it differs)."""',
            "",
            "from __future__ import annotations",
            "",
            "# -- the step (etc_gym/envs/step.py) and its loops (etc_gym/envs/loops.py), as written there",
            _source(step),
            "",
            _source(step_observation),
            "",
            _source(loops),
            "",
            "# -- the plant's kernels (etc_gym.plants.kernels), libm's functions for numpy's",
            *(f"_{fqn.replace('.', '_')} = {compiled_function_source(fqn)}" for fqn in sorted(names)),
            "",
            "",
            "def _const(_ref, value):",
            "    return value",
            "",
            *src.lines,
            "",
            *true_lines,
            "",
        ]
    )


def compiled_plant(plant: Plant, true_plant: Plant | None = None) -> CompiledPlant:
    """The compiled loops of ``plant`` (integrating ``true_plant`` where it is another plant: a
    model mismatch), built once per process and cached on disk (see the module docstring).

    :raises ImportError: without numba (a required dependency).
    """
    if true_plant is not None and true_plant.fingerprint == plant.fingerprint:
        true_plant = None
    key = (plant.fingerprint,) if true_plant is None else (plant.fingerprint, true_plant.fingerprint)
    if key not in _COMPILED:
        _COMPILED[key] = _compile(plant, true_plant)
    return _COMPILED[key]


def _compile(plant: Plant, true_plant: Plant | None) -> CompiledPlant:
    os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")  # libm's functions, on every machine
    import numba

    text = module_text(plant, true_plant)
    namespace, on_disk = run_module(text)
    if not numba.config.DISABLE_JIT:  # type: ignore[attr-defined]
        from numba.cpython.unsafe.tuple import tuple_setitem

        namespace["tuple_setitem"] = tuple_setitem
    tree = ast.parse(text)
    defined = [node.name for node in tree.body if isinstance(node, ast.FunctionDef)]
    python = {name: namespace[name] for name in defined if name not in _NOT_COMPILED}
    if true_plant is None:
        python["_true_f"] = namespace["_f"]
    namespace["__python_functions__"] = python
    compiled: dict[str, Any] = {}
    for name, function in python.items():
        if name == "_true_f" and true_plant is None:
            continue
        # numba's own inlining (inline="always"): LLVM's (forceinline=True) keeps the hold loop's
        # member tuples on the stack, a fifth slower for the schedule search
        inline: Literal["always", "never"] = "always" if name in INLINED else "never"
        compiled[name] = numba.njit(cache=on_disk, inline=inline, **NUMBA_OPTIONS)(function)
    if true_plant is None:
        compiled["_true_f"] = compiled["_f"]
    namespace.update(compiled)
    return CompiledPlant(functions=compiled, on_disk=on_disk, namespace=namespace)
