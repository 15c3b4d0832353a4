"""The built-in plants without sympy: each one's snapshot (plain spec fields, fingerprint, kernel source).

Building a built-in plant from its equations takes sympy: importing it (about half a second) and
generating the kernels' source from the expressions.  The first build of a plant writes a
*snapshot* into ``<cache>/snapshots/`` (:func:`etc_gym.plants.cache.trusted_folder`); later builds
whose analysis is cached read it and need neither: the plant's spec is a :class:`SnapshotSpec`
whose plain fields (domain, parameters, labels, ...) are at hand and whose symbolic fields are
built by the plant's own factory on first use (and must then have the snapshot's fingerprint).

A snapshot is generated code, so it is checked before it is used:

* it belongs to one version of the code: its name carries a hash of every source file of
  :mod:`etc_gym.plants` and :mod:`etc_gym.theory`, of etc-gym's and sympy's versions
  (:func:`code_key`); after any change the plant is built from its equations and a new snapshot
  written;
* it is bound to the analysis file it was written with (the file's SHA-256), and that file is
  read with :func:`etc_gym.plants.cache.data_from_text`'s checks;
* its kernel source is arithmetic only (:func:`check_kernel_source`): function definitions,
  assignments, returns, ``+ - * /``, comparisons, ``&`` and calls of the generated functions and
  of the numpy functions it declares; no attribute, import, loop or other name;
* it is a regular file of the user's in a folder only the user can write, opened without
  following a link, with a checksum of its content.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from etc_gym._version import __version__
from etc_gym.atomic import atomic_write_text
from etc_gym.errors import InvalidInputError
from etc_gym.plants import cache
from etc_gym.plants.analysis import analysis_from_data
from etc_gym.plants.codegen import Source, numpy_function
from etc_gym.plants.errors import PlantError
from etc_gym.plants.numeric import Plant
from etc_gym.plants.record import PlantAnalysis
from etc_gym.plants.spec import SPEC_VERSION, PlantSpec
from etc_gym.plants.task import TaskDefaults

__all__ = ["SNAPSHOT_FORMAT", "SnapshotSpec", "builtin_plant", "check_kernel_source", "code_key", "snapshot_path"]

SNAPSHOT_FORMAT = 1
"""Version of the snapshot files' layout (part of :func:`code_key`)."""

PLAIN_FIELDS = (
    "name",
    "domain_low",
    "domain_high",
    "yw_domain",
    "observation_bound",
    "lyapunov_q",
    "manifold_order",
    "parameters",
    "state_labels",
    "description",
)
"""The fields of a :class:`~etc_gym.plants.spec.PlantSpec` a snapshot keeps (plain data)."""


@functools.lru_cache(maxsize=1)
def code_key() -> str:
    """A hash of what a built-in plant's snapshot is made by: the source files of
    :mod:`etc_gym.plants` (with the built-in plants' modules) and :mod:`etc_gym.theory`, etc-gym's and sympy's versions, the formats."""
    digest = hashlib.sha256(f"{SNAPSHOT_FORMAT}|{SPEC_VERSION}|{__version__}|sympy {_sympy_version()}".encode())
    package = Path(__file__).resolve().parent.parent
    for folder in ("plants", "theory"):
        for path in sorted((package / folder).rglob("*.py")):
            digest.update(f"|{folder}/{path.relative_to(package / folder).as_posix()}|".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def _sympy_version() -> str:
    """sympy's version without importing sympy (its ``release.py``; the distribution's metadata if absent)."""
    import importlib.util

    found = importlib.util.find_spec("sympy")
    if found is not None and found.origin is not None:
        match = re.search(r"__version__\s*=\s*['\"]([^'\"]+)", _read(Path(found.origin).parent / "release.py"))
        if match:
            return match.group(1)
    import importlib.metadata

    return importlib.metadata.version("sympy")


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def snapshot_path(folder: Path, name: str) -> Path:
    """The snapshot file of the built-in plant ``name`` for this code (:func:`code_key`)."""
    return folder / f"{name}-{code_key()[:24]}.json"


class _FromBuilt:
    """A symbolic field of a :class:`SnapshotSpec`: read from the spec built on first use."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        return getattr(obj.built(), self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{self.name} of a plant's spec cannot be changed")


class SnapshotSpec(PlantSpec):
    """The spec of a built-in plant read from its snapshot.

    Its plain fields (:data:`PLAIN_FIELDS`) and its fingerprint are the snapshot's; the symbolic
    ones (``states``, ``inputs``, ``vector_field``, ``controller``, ``exact_manifold``,
    ``rebuild``) and every method that needs them come from the spec built by ``factory`` on first
    use (:meth:`built`), which must have the same fingerprint.
    """

    states = _FromBuilt()  # type: ignore[assignment]
    inputs = _FromBuilt()  # type: ignore[assignment]
    vector_field = _FromBuilt()  # type: ignore[assignment]
    controller = _FromBuilt()  # type: ignore[assignment]
    exact_manifold = _FromBuilt()  # type: ignore[assignment]
    rebuild = _FromBuilt()  # type: ignore[assignment]

    def __init__(self, fields: Mapping[str, Any], fingerprint: str, factory: Callable[[], PlantSpec]) -> None:
        namespace = self.__dict__  # frozen: set directly, as the dataclass does
        namespace.update(fields)
        namespace["_fingerprint"] = fingerprint
        namespace["_factory"] = factory
        namespace["_built"] = None

    def built(self) -> PlantSpec:
        """The plant's spec from its equations (built once, on first use: sympy work).

        :raises PlantError: if its fingerprint is not the snapshot's.
        """
        spec = self.__dict__["_built"]
        if spec is None:
            spec = self.__dict__["_factory"]()
            if spec.fingerprint() != self.__dict__["_fingerprint"]:
                raise PlantError(
                    f"plant {self.name!r}: its equations do not give the fingerprint of its snapshot "
                    f"({spec.fingerprint()} against {self.__dict__['_fingerprint']}); remove the snapshots in "
                    f"{cache.cache_dir() / 'snapshots'}"
                )
            self.__dict__["_built"] = spec
        return spec

    @property
    def is_polynomial(self) -> bool:
        return self.built().is_polynomial

    def with_parameters(self, factors: Mapping[str, float]) -> PlantSpec:
        return self.built().with_parameters(factors)

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[Any, ...]]:
        return self.built().__reduce__()

    def __getattr__(self, name: str) -> Any:  # the spec's other private state (e.g. its parametric field)
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.built(), name)


def builtin_plant(name: str, spec: Callable[[], PlantSpec], task: Callable[[], TaskDefaults]) -> Plant:
    """The built-in plant ``name`` at its default manifold order: from its snapshot when a valid one
    is cached (no sympy), else from ``spec()`` (and a snapshot is written for the next process).

    :param spec: makes the plant's model (sympy work).
    :param task: makes the plant's task defaults.
    """
    defaults = task()
    folder = cache.code_folder("snapshots")
    path = None if folder is None else snapshot_path(folder, name)
    if path is not None:
        plant = _read_snapshot(path, name, spec, defaults)
        if plant is not None:
            return plant
    plant = Plant(spec(), defaults)
    if path is not None:
        _write_snapshot(path, name, plant)
    return plant


def _analysis_key(fingerprint: str, n: int, m: int) -> Any:
    """What :func:`etc_gym.plants.cache.data_from_text` reads of a spec."""
    return SimpleNamespace(fingerprint=lambda: fingerprint, states=range(n), inputs=range(m))


def _read_snapshot(path: Path, name: str, factory: Callable[[], PlantSpec], task: TaskDefaults) -> Plant | None:
    """The plant from the snapshot at ``path``, or None if there is none or it does not pass its checks."""
    text = cache.read_owned_text(path)
    if text is None:
        return None
    try:
        raw = json.loads(text)
        checksum = raw.pop("checksum")
        if checksum != cache.content_checksum(raw) or raw["code"] != code_key() or raw["plant"] != name:
            return None
        fields = _plain_fields(raw["spec"])
        spec = SnapshotSpec(fields, raw["fingerprint"], factory)
        order = spec.manifold_order
        analysis_text = cache.read_owned_text(cache.cache_path(spec, order))
        if analysis_text is None or hashlib.sha256(analysis_text.encode()).hexdigest() != raw["analysis_sha256"]:
            return None
        data = cache.data_from_text(_analysis_key(raw["fingerprint"], raw["n"], raw["m"]), order, analysis_text)
        analysis = analysis_from_data(spec, order, data, bool(raw["has_exact_manifold"]))
        lines, names = list(raw["kernels"]["lines"]), set(raw["kernels"]["names"])
        check_kernel_source(lines, names)
        return Plant.assembled(spec, task, analysis, Source.from_text(lines, names), tuple(raw["state_labels"]))
    except (ValueError, KeyError, TypeError, AttributeError, IndexError, OverflowError, RecursionError):
        # not a snapshot of this code (nested too deeply to parse, numbers no float holds, ...): the plant
        # is built from its equations
        return None


def _plain_fields(stored: Mapping[str, Any]) -> dict[str, Any]:
    """The plain fields as a :class:`~etc_gym.plants.spec.PlantSpec` holds them (tuples, floats)."""

    def floats(value: Any) -> tuple[float, ...] | None:
        return None if value is None else tuple(float(v) for v in value)

    q = stored["lyapunov_q"]
    labels = stored["state_labels"]
    return {
        "name": str(stored["name"]),
        "domain_low": floats(stored["domain_low"]),
        "domain_high": floats(stored["domain_high"]),
        "yw_domain": floats(stored["yw_domain"]),
        "observation_bound": floats(stored["observation_bound"]),
        "lyapunov_q": None if q is None else tuple(tuple(float(v) for v in row) for row in q),
        "manifold_order": int(stored["manifold_order"]),
        "parameters": {str(k): float(v) for k, v in dict(stored["parameters"]).items()},
        "state_labels": None if labels is None else tuple(str(s) for s in labels),
        "description": str(stored["description"]),
    }


def _same_numbers(data: Mapping[str, Any], analysis: PlantAnalysis) -> bool:
    """Whether the analysis file's data is the analysis the plant was built with."""
    if int(data["k"]) != analysis.k or int(data["reduced_exponent"]) != analysis.reduced_exponent:
        return False
    return all(np.array_equal(np.asarray(data[key]), getattr(analysis, key)) for key in cache.ARRAY_KEYS)


def _write_snapshot(path: Path, name: str, plant: Plant) -> None:
    """Write the snapshot of ``plant`` (just built from its equations), bound to its analysis file."""
    spec, order = plant.spec, plant.manifold_order
    analysis_text = cache.read_owned_text(cache.cache_path(spec, order))
    if analysis_text is None:
        return  # no analysis file (a read-only cache): nothing to bind a snapshot to
    try:
        if not _same_numbers(cache.data_from_text(spec, order, analysis_text), plant.analysis):
            return
        source = plant.kernels.scalar_source()
        lines, names = list(source.lines), sorted(source.names)
        check_kernel_source(lines, set(names))
    except (ValueError, KeyError):
        return
    content: dict[str, Any] = {
        "format": SNAPSHOT_FORMAT,
        "code": code_key(),
        "plant": name,
        "fingerprint": spec.fingerprint(),
        "n": plant.n,
        "m": plant.m,
        "spec": {field: _plain(getattr(spec, field)) for field in PLAIN_FIELDS},
        "has_exact_manifold": plant.analysis.has_exact_manifold,
        "state_labels": list(plant.state_labels),
        "analysis_sha256": hashlib.sha256(analysis_text.encode()).hexdigest(),
        "kernels": {"lines": lines, "names": names},
    }
    content["checksum"] = cache.content_checksum(content)
    try:
        atomic_write_text(path, json.dumps(content))
    except OSError:
        pass  # a read-only cache: the next process builds the plant from its equations again


def _plain(value: Any) -> Any:
    """A spec field as JSON data."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


_ALLOWED_NODES = (
    ast.Module,
    ast.FunctionDef,
    ast.arguments,
    ast.arg,
    ast.Assign,
    ast.Return,
    ast.Tuple,
    ast.Name,
    ast.Load,
    ast.Store,
    ast.Constant,
    ast.BinOp,
    ast.UnaryOp,
    ast.Compare,
    ast.Call,
    ast.Subscript,
    ast.Starred,
    ast.Add,
    ast.Sub,
    ast.Mult,
    ast.Div,
    ast.USub,
    ast.UAdd,
    ast.BitAnd,
    ast.Lt,
    ast.Gt,
    ast.LtE,
    ast.GtE,
    ast.Eq,
)
_BUILTIN_CALLS = frozenset({"abs", "float", "_const"})


def check_kernel_source(lines: list[str], names: set[str]) -> None:
    """Check that generated kernel source is arithmetic only, as :class:`~etc_gym.plants.codegen.Source` writes it.

    Allowed: top-level ``def`` of functions named ``_...`` (no decorators, defaults or
    annotations) made of assignments and a return of ``+ - * /``, unary ``-``, comparisons, ``&``,
    subscripts by an integer, ``*`` unpacking, numbers, ``float("inf")``, and calls of the source's
    own functions, ``abs``, ``_const`` and the numpy functions in ``names`` (as ``_numpy_sin`` for
    ``"numpy.sin"``); every name read is an argument, an assigned local or one of those functions.

    :raises ValueError: naming the first construct that is not allowed.
    """
    for fqn in names:
        if not re.fullmatch(r"numpy\.[a-z0-9_]+", fqn) or not isinstance(numpy_function(fqn), np.ufunc):
            raise InvalidInputError(f"kernel source calls {fqn!r}, which is not a numpy ufunc")
    try:
        module = ast.parse("\n".join(lines))
    except SyntaxError as exc:
        raise InvalidInputError(f"kernel source does not parse: {exc}") from exc
    functions = set()
    for node in module.body:
        if not isinstance(node, ast.FunctionDef) or not re.fullmatch(r"_[A-Za-z0-9_]+", node.name):
            raise InvalidInputError(
                f"kernel source line {getattr(node, 'lineno', '?')}: only function definitions are allowed"
            )
        functions.add(node.name)
    callable_names = functions | _BUILTIN_CALLS | {"_" + fqn.replace(".", "_") for fqn in names | {"numpy.sqrt"}}
    for function in module.body:
        assert isinstance(function, ast.FunctionDef)
        arguments = function.args
        if function.decorator_list or function.returns or arguments.defaults or arguments.vararg or arguments.kwarg:
            raise InvalidInputError(
                f"kernel function {function.name}: decorators, annotations and defaults are not allowed"
            )
        if arguments.posonlyargs or arguments.kwonlyargs or any(a.annotation for a in arguments.args):
            raise InvalidInputError(f"kernel function {function.name}: only plain arguments are allowed")
        known = {a.arg for a in arguments.args} | callable_names
        known |= {n.id for n in ast.walk(function) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
        for part in ast.walk(function):
            _check_node(part, function.name, known, callable_names)


def _check_node(node: ast.AST, function: str, known: set[str], callable_names: set[str]) -> None:
    where = f"kernel function {function}, line {getattr(node, 'lineno', '?')}"
    if not isinstance(node, _ALLOWED_NODES):
        raise InvalidInputError(f"{where}: {type(node).__name__} is not allowed")
    if isinstance(node, ast.Name) and node.id not in known:
        raise InvalidInputError(f"{where}: unknown name {node.id!r}")
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in callable_names or node.keywords:
            raise InvalidInputError(f"{where}: only calls of the generated and numpy functions are allowed")
        if node.func.id == "float" and not (
            len(node.args) == 1
            and isinstance(node.args[0], ast.Constant)
            and node.args[0].value in ("inf", "-inf", "nan")
        ):
            raise InvalidInputError(f"{where}: float() only of 'inf', '-inf' or 'nan'")
    if isinstance(node, ast.Constant) and not (
        type(node.value) in (int, float) or node.value in ("inf", "-inf", "nan")
    ):
        raise InvalidInputError(f"{where}: constant {node.value!r} is not a number")
    if isinstance(node, ast.Subscript) and not (isinstance(node.slice, ast.Constant) and type(node.slice.value) is int):
        raise InvalidInputError(f"{where}: only subscripts by an integer are allowed")
