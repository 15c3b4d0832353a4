"""The symbolic model of a plant: :class:`PlantSpec` (equations, domain, analysis choices).

A :class:`PlantSpec` holds the plant as sympy expressions: the state and input symbols, the vector
field ``f(x, u)``, the fixed controller ``u = K(x)``, the domain where the model is valid and the
choices of the paper's analysis (``Q`` of the Lyapunov equation, a known exact manifold, the
default order of ``h^a``).  Task settings (check period, horizon, initial states, reference
thresholds) are not part of the model: they live in :class:`etc_gym.plants.task.TaskDefaults`.
Bad input raises :class:`~etc_gym.plants.errors.PlantError` naming the field.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.checks import integer
from etc_gym.errors import InvalidInputError
from etc_gym.moved import module_getattr
from etc_gym.plants.errors import PlantError

__all__ = [
    "PlantSpec",
    "SPEC_VERSION",
    "center_symbols",
    "stable_symbols",
]

SPEC_VERSION = 2  # part of every fingerprint: bump when the analysis or its cache format changes
_NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_]*")  # whole names only (fullmatch: no trailing newline)


def _expression_entries(value: object, symbols: Sequence[sp.Symbol], what: str, depth: int = 0) -> Any:
    """``value`` with every entry a sympy expression (strings read by the safe parser, never
    ``sympify``); lists, tuples and arrays of at most two levels keep their nesting."""
    if isinstance(value, np.ndarray):
        value = value.tolist() if value.ndim else value.item()
    if isinstance(value, (list, tuple)):
        if depth >= 2:
            raise PlantError(f"{what} must be a list of expressions (a column or a row), got deeper nesting")
        return [_expression_entries(v, symbols, f"{what}[{i}]", depth + 1) for i, v in enumerate(value)]
    from etc_gym.plants.expressions import to_expression  # imports sympy: only where a field is given

    return to_expression(value, symbols, what)


def _as_column(value: object, length: int, what: str, allowed: str, symbols: Sequence[sp.Symbol] = ()) -> sp.Matrix:
    """A sympy column of ``length`` entries from a sequence, column or row, or a clear error.

    Entries are sympy expressions, numbers or strings; strings are read by
    :func:`etc_gym.plants.expressions.parse_expression` with ``symbols`` (no Python is run).
    """
    if isinstance(value, sp.MatrixBase):
        matrix = sp.Matrix(value)
    elif isinstance(value, (list, tuple, np.ndarray)):
        entries = _expression_entries(value, symbols, what)
        try:
            matrix = sp.Matrix(entries) if entries != [] else sp.Matrix(0, 1, [])
        except (TypeError, ValueError) as err:
            raise PlantError(f"{what} must be a list of {length} sympy expressions ({allowed}); got {value!r}") from err
    elif length == 1:
        matrix = sp.Matrix([_expression_entries(value, symbols, what)])
    else:
        raise PlantError(f"{what} must be a list of {length} sympy expressions ({allowed}); got {value!r}")
    if matrix.shape not in ((length, 1), (1, length)):
        raise PlantError(
            f"{what} must have exactly {length} entries, one per {allowed}; got an array of shape {matrix.shape}"
        )
    return matrix.reshape(length, 1)


@dataclass(frozen=True, eq=False)
class PlantSpec:
    """A plant with a center manifold, as sympy expressions: the model and the analysis choices.

    :param name: short identifier: a letter, then letters, digits or ``_`` (used in ids, cache
        files and messages).
    :param states: the state symbols ``x``.
    :param inputs: the input symbols ``u``.
    :param vector_field: ``f(x, u)``, one expression per state: sympy expressions, numbers, or
        strings read by :func:`etc_gym.plants.expressions.parse_expression` (which runs no Python).
    :param controller: the fixed controller ``u = K(x)``, one expression (or string) per input (use
        :meth:`linear_controller` for gains).
    :param domain_low: lower corner of the open box of ``x`` in which the model is valid.
    :param domain_high: upper corner of that box.
    :param yw_domain: optional ``(|y| max, |w| max)``: a further validity region stated in the
        paper's ``(y; w)`` coordinates (Example 1's set ``S_1``).
    :param observation_bound: half-widths of the box used for the state part of observations;
        must contain the domain (default: twice the domain's largest corner, per component).
    :param exact_manifold: optional known center manifold, a function of the center symbols
        ``y`` returning ``h(y)`` in the ``(y; v)`` coordinates :func:`analyze` reports.
    :param lyapunov_q: ``Q`` of the Lyapunov equation (default identity).
    :param manifold_order: default order of the center-manifold approximation ``h^a``.
    :param parameters: named physical parameters and their nominal values.  Symbols of these
        names in ``vector_field`` are replaced by the values (the analysis, the controller and the
        environments use the nominal model); :meth:`with_parameters` makes the perturbed model a
        mismatch scenario integrates.
    :param rebuild: for a spec built from its parameters by a function (the MIP's
        ``mip_spec(**constants)``), that function: :meth:`with_parameters` calls it.
    :param state_labels: human-readable names of the states.
    :param description: one-paragraph description for docs and messages.
    """

    name: str
    states: tuple[sp.Symbol, ...]
    inputs: tuple[sp.Symbol, ...]
    vector_field: sp.Matrix
    controller: sp.Matrix
    domain_low: tuple[float, ...]
    domain_high: tuple[float, ...]
    yw_domain: tuple[float, float] | None = None
    observation_bound: tuple[float, ...] | None = None
    exact_manifold: Callable[[tuple[sp.Symbol, ...]], sp.Matrix] | None = None
    lyapunov_q: tuple[tuple[float, ...], ...] | None = None
    manifold_order: int = 4
    parameters: Mapping[str, float] = field(default_factory=dict)
    rebuild: Callable[..., PlantSpec] | None = None
    state_labels: tuple[str, ...] | None = None
    description: str = ""

    def __post_init__(self) -> None:  # noqa: C901 - one check per field, in order
        if not isinstance(self.name, str) or not _NAME_PATTERN.fullmatch(self.name):
            raise PlantError(
                f"name must start with a letter and contain only letters, digits and '_', got {self.name!r}"
            )
        states = self._symbols(self.states, "states")
        inputs = self._symbols(self.inputs, "inputs")
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "inputs", inputs)
        clash = set(states) & set(inputs)
        if clash:
            raise PlantError(f"symbols {sorted(map(str, clash))} are both states and inputs; use distinct symbols")
        n, m = len(states), len(inputs)
        parameter_symbols = [sp.Symbol(k) for k in dict(self.parameters) if isinstance(k, str)]
        f = _as_column(self.vector_field, n, "vector_field", "state", (*states, *inputs, *parameter_symbols))
        k = _as_column(self.controller, m, "controller", "input", (*states, *inputs))
        object.__setattr__(self, "vector_field", f)
        object.__setattr__(self, "controller", k)
        params = dict(self.parameters)
        bad = [k for k, v in params.items() if not isinstance(k, str) or not isinstance(v, (int, float))]
        if bad or not all(math.isfinite(float(v)) for v in params.values()):
            raise PlantError(f"parameters must map names to finite numbers, got {self.parameters!r}")
        object.__setattr__(self, "parameters", {k: float(v) for k, v in params.items()})
        by_symbol = {sp.Symbol(k): sp.Float(v, 17) for k, v in params.items()}
        if f.free_symbols & set(by_symbol):
            object.__setattr__(self, "_parametric_field", f)
            f = f.xreplace(by_symbol)
            object.__setattr__(self, "vector_field", f)
        allowed = set(states) | set(inputs)
        extra = f.free_symbols - allowed
        if extra:
            raise PlantError(
                f"vector_field uses symbols {sorted(map(str, extra))} that are neither states "
                f"{[str(s) for s in states]} nor inputs {[str(s) for s in inputs]}; substitute numbers "
                "for parameters (e.g. expr.subs({a: 2.0}))"
            )
        extra = k.free_symbols - set(states)
        if extra:
            raise PlantError(
                f"controller uses symbols {sorted(map(str, extra))} that are not states "
                f"{[str(s) for s in states]}; the controller must be a function of the state only"
            )
        low = self._vector(self.domain_low, n, "domain_low", allow_inf=True)
        high = self._vector(self.domain_high, n, "domain_high", allow_inf=True)
        object.__setattr__(self, "domain_low", low)
        object.__setattr__(self, "domain_high", high)
        bad = [str(s) for s, lo, hi in zip(states, low, high) if not lo < 0 < hi]
        if bad:
            raise PlantError(
                f"the domain box must contain the origin in its interior (domain_low < 0 < domain_high); "
                f"it does not for {bad}: low {list(low)}, high {list(high)}"
            )
        if self.yw_domain is not None:
            yw = self._vector(self.yw_domain, 2, "yw_domain")
            if min(yw) <= 0:
                raise PlantError(f"yw_domain = (|y| max, |w| max) must be positive, got {yw}")
            object.__setattr__(self, "yw_domain", yw)
        if self.observation_bound is not None:
            bound = self._vector(self.observation_bound, n, "observation_bound")
            too_small = [str(s) for s, b, lo, hi in zip(states, bound, low, high) if b < max(-lo, hi)]
            if too_small:
                raise PlantError(f"observation_bound must contain the domain box; it does not for {too_small}")
            object.__setattr__(self, "observation_bound", bound)
        elif not all(map(math.isfinite, (*low, *high))):
            raise PlantError("an unbounded domain needs an explicit finite observation_bound")
        if self.lyapunov_q is not None:
            q = np.asarray(self.lyapunov_q, dtype=float)
            if q.ndim != 2 or q.shape[0] != q.shape[1] or not np.allclose(q, q.T) or not np.all(np.isfinite(q)):
                raise PlantError(f"lyapunov_q must be a symmetric square matrix, got {self.lyapunov_q!r}")
            if np.min(np.linalg.eigvalsh(q)) <= 0:
                raise PlantError("lyapunov_q must be positive definite")
            object.__setattr__(self, "lyapunov_q", tuple(tuple(float(v) for v in row) for row in q))
        integer(self.manifold_order, "manifold_order", minimum=2, error=PlantError)
        if self.exact_manifold is not None and not callable(self.exact_manifold):
            raise PlantError("exact_manifold must be a function of the center symbols y returning h(y)")
        if self.state_labels is not None:
            labels = tuple(str(s) for s in self.state_labels)
            if len(labels) != n:
                raise PlantError(f"state_labels needs {n} entries, got {len(labels)}")
            object.__setattr__(self, "state_labels", labels)

    @staticmethod
    def _symbols(value: object, what: str) -> tuple[sp.Symbol, ...]:
        """The symbols of ``value`` (sympy ``Symbol`` objects only: a string is refused, never parsed)."""
        from etc_gym.plants.expressions import to_symbol  # imports sympy: only where a field is given

        items = tuple(value) if isinstance(value, (list, tuple, sp.MatrixBase)) else (value,)
        if not items:
            raise PlantError(f"{what} must list at least one sympy Symbol")
        symbols = tuple(to_symbol(s, what) for s in items)
        if len(set(symbols)) != len(symbols):
            raise PlantError(f"{what} contains a symbol twice: {[str(s) for s in symbols]}")
        return symbols

    @staticmethod
    def _vector(value: object, length: int, what: str, allow_inf: bool = False) -> tuple[float, ...]:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as err:
            raise PlantError(f"{what} must be {length} numbers, got {value!r}") from err
        if arr.shape != (length,):
            raise PlantError(f"{what} must have {length} entries (one per state), got shape {arr.shape}")
        if np.any(np.isnan(arr)) or (not allow_inf and not np.all(np.isfinite(arr))):
            raise PlantError(f"{what} must be finite numbers, got {arr.tolist()}")
        return tuple(float(a) for a in arr)

    @staticmethod
    def linear_controller(gains: Any, states: Sequence[sp.Symbol]) -> sp.Matrix:
        """``u = K x`` as sympy expressions, from an ``m x n`` gain matrix (numbers, sympy numbers or
        number strings; see :mod:`etc_gym.plants.expressions`)."""
        symbols = PlantSpec._symbols(states, "states")
        matrix = gains if isinstance(gains, sp.MatrixBase) else sp.Matrix(_expression_entries(gains, (), "gains"))
        if matrix.shape[1] != len(symbols):
            raise PlantError(f"gains must have one column per state ({len(symbols)}), got shape {matrix.shape}")
        return matrix * sp.Matrix(list(symbols))

    def with_parameters(self, factors: Mapping[str, float]) -> PlantSpec:
        """The same plant with its parameters multiplied by ``factors`` (a model-mismatch scenario).

        :raises ValueError: for a name that is not one of :attr:`parameters`.
        """
        unknown = sorted(set(factors) - set(self.parameters))
        if unknown:
            raise InvalidInputError(
                f"plant {self.name!r} has no parameter(s) {unknown}; its parameters: {sorted(self.parameters)}"
            )
        values = {k: v * float(factors.get(k, 1.0)) for k, v in self.parameters.items()}
        if self.rebuild is not None:
            return self.rebuild(**values)
        parametric = self.__dict__.get("_parametric_field", self.vector_field)
        fields = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        return PlantSpec(**{**fields, "vector_field": parametric, "parameters": values})

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[Any, ...]]:
        return reduce_by_value(self)

    def __copy__(self) -> PlantSpec:
        return self  # immutable

    def __deepcopy__(self, memo: dict[int, Any]) -> PlantSpec:
        return self  # immutable (gymnasium.make deep-copies an id's kwargs)

    @property
    def is_polynomial(self) -> bool:
        """True when ``f`` and ``K`` are polynomials in the states and inputs."""
        symbols = (*self.states, *self.inputs)
        return all(e.is_polynomial(*symbols) for e in (*self.vector_field, *self.controller))

    def exact_manifold_matrix(self, y_symbols: tuple[sp.Symbol, ...]) -> sp.Matrix:
        """What :attr:`exact_manifold` returns for the center symbols, as a sympy matrix (its
        entries read as plant expressions: a string is parsed safely, never evaluated).

        :raises PlantError: no exact manifold, or entries that are not expressions.
        """
        if self.exact_manifold is None:
            raise PlantError(f"plant {self.name!r} has no exact manifold")
        value = self.exact_manifold(y_symbols)
        if isinstance(value, sp.MatrixBase):
            return sp.Matrix(value)
        return sp.Matrix(_expression_entries(value, y_symbols, "exact_manifold(y)"))

    def fingerprint(self) -> str:
        """A hash of the equations and analysis settings (the cache key)."""
        cached = self.__dict__.get("_fingerprint")
        if cached is not None:
            return cached
        if self.exact_manifold is None:
            exact = "none"
        else:
            try:
                exact = sp.srepr(self.exact_manifold_matrix(center_symbols(len(self.states))))
            except Exception as err:  # analysis reports the problem; the key only needs to be stable
                exact = f"error {type(err).__name__}"
        text = "|".join(
            [
                str(SPEC_VERSION),
                self.name,
                sp.srepr(self.vector_field),
                sp.srepr(self.controller),
                sp.srepr(tuple(self.states)),
                sp.srepr(tuple(self.inputs)),
                repr(self.lyapunov_q),
                exact,
            ]
        )
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        object.__setattr__(self, "_fingerprint", digest)
        return digest


def center_symbols(k: int) -> tuple[sp.Symbol, ...]:
    return sp.symbols("y1:%d" % (k + 1)) if k > 1 else (sp.Symbol("y"),)


def stable_symbols(count: int) -> tuple[sp.Symbol, ...]:
    return sp.symbols("v1:%d" % (count + 1))


def _restore(cls: type, fields: dict[str, Any]) -> Any:
    obj: Any = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(obj, name, value)
    return obj


def reduce_by_value(obj: Any) -> tuple[Callable[..., Any], tuple[Any, ...]]:
    """``__reduce__`` of a frozen spec object: its validated fields, with callables by value.

    Functions (an exact manifold, an initial-state sampler) may be lambdas or closures defined in
    a user's script; cloudpickle serializes them by value, so the object crosses into spawned and
    Ray worker processes whatever the function is.
    """
    import cloudpickle

    fields = {k: v for k, v in obj.__dict__.items() if k != "_fingerprint"}  # a cache, recomputed
    return _from_blob, (cloudpickle.dumps((type(obj), fields)),)


def _from_blob(blob: bytes) -> Any:
    import pickle

    cls, fields = pickle.loads(blob)
    return _restore(cls, fields)


__getattr__ = module_getattr(__name__)  # the names that moved away warn and resolve (etc_gym.moved.MOVED)
