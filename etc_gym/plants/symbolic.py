"""From a symbolic plant to everything the environments and triggering rules need.

This module is the single code path for every plant, built-in or user-defined:

1. :class:`PlantSpec` holds the plant as sympy expressions (state and input symbols, the vector
   field ``f(x, u)``, the fixed controller ``u = K(x)``) plus the facts an environment needs (its
   domain, initial states, defaults).  Bad input raises :class:`PlantError` naming the field.
2. :func:`analyze` computes the paper's theory from those equations: the linearization, the
   split ``x = T (y; z)`` into center and stable parts (eq. ``nocenter``), ``E`` (eq. ``finde``),
   the center-manifold series (eq. ``partial``), the reduced dynamics and its exponent ``p``,
   ``P`` from the Lyapunov equation, and the admissible thresholds (eqs. ``trig_4_simple`` and
   ``sigma_sf``).  Each check of the paper's standing assumptions raises a clear error.
3. :class:`etc_gym.plants.numeric.Plant` wraps the analysis with fast numeric functions on
   batched arrays of shape ``(..., n)``, generated once from the same expressions.

Analyses are cached in memory and on disk (``$ETC_GYM_CACHE`` or ``~/.cache/etc_gym``): a cache
file holds every number and polynomial coefficient of the analysis, so a cache hit does no
symbolic work at all (no linearization, no series, no sympy parsing).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from functools import cached_property
from pathlib import Path

import numpy as np
import sympy as sp

from etc_gym.theory.center_manifold import (
    CenterManifoldSeries,
    Coefficient,
    NotAnalyticError,
    PolynomialSeries,
    ReducedDynamicsDegenerate,
    TruncatedRing,
    _compose,
    _jacobian_times,
    coefficient_to_sympy,
    solve_center_manifold_polynomial,
    taylor_polynomials,
)

__all__ = [
    "PlantSpec",
    "PlantAnalysis",
    "PlantError",
    "NoCenterManifoldError",
    "NotHurwitzError",
    "UncontrollableError",
    "ReducedDynamicsDegenerate",
    "NotAnalyticError",
    "NonPolynomialWarning",
    "ReducedDynamicsWarning",
    "analyze",
    "cache_dir",
    "clear_memory_cache",
]

_CENTER_TOL = 1e-6  # |Re lambda| below this (times max|A_cl|, at least 1) is on the imaginary axis
_CACHE_VERSION = 2  # bump when the analysis or the cache format changes
_NAME_PATTERN = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


class PlantError(ValueError):
    """A plant specification that is malformed or does not satisfy the paper's standing assumptions."""


class NoCenterManifoldError(PlantError):
    """The closed loop has no eigenvalue on the imaginary axis, so there is no center manifold."""


class NotHurwitzError(PlantError):
    """``A_K`` (the closed-loop stable part) has an eigenvalue with positive real part."""


class UncontrollableError(PlantError):
    """The center part is driven by the input, or ``(A2, B2)`` is not controllable."""


class NonPolynomialWarning(UserWarning):
    """The plant is not polynomial; its Taylor series is used to the degree named in the message."""


class ReducedDynamicsWarning(UserWarning):
    """The leading term of the reduced dynamics does not make the origin asymptotically stable."""


InitialSampler = Callable[[np.random.Generator], np.ndarray]


def _as_column(value: object, length: int, what: str, allowed: str) -> sp.Matrix:
    """A sympy column of ``length`` entries from a sequence, column or row, or a clear error."""
    if isinstance(value, sp.MatrixBase):
        matrix = sp.Matrix(value)
    elif isinstance(value, np.ndarray):
        matrix = sp.Matrix(value.tolist()) if value.ndim else sp.Matrix([value.item()])
    elif isinstance(value, (list, tuple)):
        try:
            matrix = sp.Matrix(list(value))
        except (TypeError, ValueError) as err:
            raise PlantError(f"{what} must be a list of {length} sympy expressions ({allowed}); got {value!r}") from err
    else:
        matrix = sp.Matrix([sp.sympify(value)]) if length == 1 else None
        if matrix is None:
            raise PlantError(f"{what} must be a list of {length} sympy expressions ({allowed}); got {value!r}")
    if matrix.shape not in ((length, 1), (1, length)):
        raise PlantError(
            f"{what} must have exactly {length} entries, one per {allowed}; got an array of shape {matrix.shape}"
        )
    return matrix.reshape(length, 1)


@dataclass(frozen=True, eq=False)
class PlantSpec:
    """A plant with a center manifold, as sympy expressions, plus the facts an environment needs.

    :param name: short identifier: a letter, then letters, digits or ``_`` (used in ids, cache
        files and messages).
    :param states: the state symbols ``x``.
    :param inputs: the input symbols ``u``.
    :param vector_field: ``f(x, u)``, one expression per state.
    :param controller: the fixed controller ``u = K(x)``, one expression per input (use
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
    :param s_f: the constant ``s_f`` of eq. ``sigma_sf``, in ``(0, 1)``.
    :param paper_sigma: the threshold the paper uses for this plant (``None`` if none).
    :param manifold_order: default order of the center-manifold approximation ``h^a``.
    :param dt: default check period in seconds.
    :param horizon: default episode length in seconds.
    :param initial_sets: named sets of initial states (rows), e.g. the paper's.
    :param sample_initial_state: draws one random initial state from a generator.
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
    s_f: float = 0.5
    paper_sigma: float | None = None
    manifold_order: int = 4
    dt: float = 0.01
    horizon: float = 10.0
    initial_sets: Mapping[str, np.ndarray] = field(default_factory=dict)
    sample_initial_state: InitialSampler | None = None
    state_labels: tuple[str, ...] | None = None
    description: str = ""

    def __post_init__(self) -> None:  # noqa: C901 - one check per field, in order
        if not isinstance(self.name, str) or not _NAME_PATTERN.match(self.name):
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
        f = _as_column(self.vector_field, n, "vector_field", "state")
        k = _as_column(self.controller, m, "controller", "input")
        object.__setattr__(self, "vector_field", f)
        object.__setattr__(self, "controller", k)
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
        if not isinstance(self.s_f, (int, float)) or not 0.0 < self.s_f < 1.0:
            raise PlantError(f"s_f must lie in (0, 1) (eq. sigma_sf), got {self.s_f!r}")
        if self.paper_sigma is not None and not (
            isinstance(self.paper_sigma, (int, float)) and math.isfinite(self.paper_sigma) and self.paper_sigma > 0
        ):
            raise PlantError(f"paper_sigma must be a positive number or None, got {self.paper_sigma!r}")
        if not isinstance(self.manifold_order, (int, np.integer)) or self.manifold_order < 2:
            raise PlantError(f"manifold_order must be an integer of at least 2, got {self.manifold_order!r}")
        if not isinstance(self.dt, (int, float)) or self.dt <= 0 or not math.isfinite(self.dt):
            raise PlantError(f"dt must be a positive finite number of seconds, got {self.dt!r}")
        if not isinstance(self.horizon, (int, float)) or self.horizon <= 0 or not math.isfinite(self.horizon):
            raise PlantError(f"horizon must be a positive finite number of seconds, got {self.horizon!r}")
        if self.horizon < self.dt:
            raise PlantError(f"horizon ({self.horizon}) must be at least one check period dt ({self.dt})")
        sets = {}
        for set_name, rows in dict(self.initial_sets).items():
            arr = np.atleast_2d(np.asarray(rows, dtype=float))
            if arr.ndim != 2 or arr.shape[1] != n:
                raise PlantError(f"initial_sets[{set_name!r}] must be an array of shape (N, {n}), got {arr.shape}")
            outside = ~np.all((arr > np.array(low)) & (arr < np.array(high)), axis=1) | ~np.all(np.isfinite(arr), 1)
            if outside.any():
                raise PlantError(f"initial_sets[{set_name!r}] has rows outside the domain box: {arr[outside].tolist()}")
            sets[set_name] = arr
        object.__setattr__(self, "initial_sets", sets)
        if self.sample_initial_state is not None and not callable(self.sample_initial_state):
            raise PlantError("sample_initial_state must be a function of a numpy Generator")
        if self.exact_manifold is not None and not callable(self.exact_manifold):
            raise PlantError("exact_manifold must be a function of the center symbols y returning h(y)")
        if self.state_labels is not None:
            labels = tuple(str(s) for s in self.state_labels)
            if len(labels) != n:
                raise PlantError(f"state_labels needs {n} entries, got {len(labels)}")
            object.__setattr__(self, "state_labels", labels)

    @staticmethod
    def _symbols(value: object, what: str) -> tuple[sp.Symbol, ...]:
        items = tuple(value) if isinstance(value, (list, tuple, sp.MatrixBase)) else (value,)
        if not items:
            raise PlantError(f"{what} must list at least one sympy Symbol")
        bad = [s for s in items if not isinstance(s, sp.Symbol)]
        if bad:
            raise PlantError(f"{what} must be sympy Symbols (e.g. sympy.symbols('x1:3')), got {bad!r}")
        if len(set(items)) != len(items):
            raise PlantError(f"{what} contains a symbol twice: {[str(s) for s in items]}")
        return items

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
    def linear_controller(gains: np.ndarray | list, states: tuple[sp.Symbol, ...]) -> sp.Matrix:
        """``u = K x`` as sympy expressions, from an ``m x n`` gain matrix."""
        gains = sp.Matrix(gains)
        if gains.shape[1] != len(states):
            raise PlantError(f"gains must have one column per state ({len(states)}), got shape {gains.shape}")
        return gains * sp.Matrix(states)

    @property
    def is_polynomial(self) -> bool:
        """True when ``f`` and ``K`` are polynomials in the states and inputs."""
        symbols = (*self.states, *self.inputs)
        return all(e.is_polynomial(*symbols) for e in (*self.vector_field, *self.controller))

    def fingerprint(self) -> str:
        """A hash of the equations and analysis settings (the cache key)."""
        cached = self.__dict__.get("_fingerprint")
        if cached is not None:
            return cached
        if self.exact_manifold is None:
            exact = "none"
        else:
            try:
                exact = sp.srepr(sp.Matrix(self.exact_manifold(_center_symbols(len(self.states)))))
            except Exception as err:  # analysis reports the problem; the key only needs to be stable
                exact = f"error {type(err).__name__}"
        text = "|".join(
            [
                str(_CACHE_VERSION),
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


def _center_symbols(k: int) -> tuple[sp.Symbol, ...]:
    return sp.symbols("y1:%d" % (k + 1)) if k > 1 else (sp.Symbol("y"),)


def _stable_symbols(count: int) -> tuple[sp.Symbol, ...]:
    return sp.symbols("v1:%d" % (count + 1))


def _to_coefficient(value: float) -> Coefficient:
    """Exact fraction when ``value`` is a simple fraction (denominator <= 1000), else the float."""
    if abs(value) < 1e-13:
        return Fraction(0)
    frac = Fraction(value).limit_denominator(1000)
    if abs(float(frac) - value) <= 1e-12 * max(1.0, abs(value)):
        return frac
    return float(value)


def _to_sympy_matrix(array: np.ndarray) -> sp.Matrix:
    array = np.atleast_2d(array)
    return sp.Matrix(
        array.shape[0], array.shape[1], [coefficient_to_sympy(_to_coefficient(float(a))) for a in array.ravel()]
    )


def _rref_rows(rows: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    """Reduced row echelon form: a canonical basis of the row space (identity rows where possible)."""
    r = np.array(rows, dtype=float, copy=True)
    n_rows, n_cols = r.shape
    pivot_row = 0
    for col in range(n_cols):
        if pivot_row == n_rows:
            break
        best = pivot_row + int(np.argmax(np.abs(r[pivot_row:, col])))
        if abs(r[best, col]) < tol:
            continue
        r[[pivot_row, best]] = r[[best, pivot_row]]
        r[pivot_row] /= r[pivot_row, col]
        for other in range(n_rows):
            if other != pivot_row:
                r[other] -= r[other, col] * r[pivot_row]
        pivot_row += 1
    r[np.abs(r) < tol] = 0.0
    return r


def _left_invariant_rows(matrix: np.ndarray, select: Callable[[complex], bool]) -> np.ndarray:
    """Rows spanning the left invariant subspace of ``matrix`` for the selected eigenvalues."""
    from scipy import linalg

    _, vectors, count = linalg.schur(matrix.T, output="real", sort=lambda re, im: select(complex(re, im)))
    return _rref_rows(vectors[:, :count].T)


def _controllable(a: np.ndarray, b: np.ndarray) -> bool:
    n = a.shape[0]
    blocks = [b]
    for _ in range(n - 1):
        blocks.append(a @ blocks[-1])
    return np.linalg.matrix_rank(np.hstack(blocks), tol=1e-9) == n


@dataclass(frozen=True, eq=False)
class PlantAnalysis:
    """The paper's theory for one plant, as plain numbers and sympy polynomials.

    Coordinates: ``x = T (y; z)`` (eq. ``nocenter``), ``v = z - E y`` (eq. ``finde``), so
    ``x = M (y; v)`` with ``M = T [[I, 0], [E, I]]``; ``w = v - h(y)``.

    :param taylor_degree: degree to which a non-polynomial closed loop was expanded (``None`` for
        a polynomial plant).
    :param reduced_exponent: ``p``: the lowest degree ``>= 2`` of the reduced dynamics.
    :param reduced_leading: for ``k = 1`` the ``c`` of the leading term ``c y^p``; for ``k > 1``
        the leading coefficient (lexicographic order) of each component of the degree-``p`` part.
    """

    spec_name: str
    k: int
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    closed_loop_eigenvalues: np.ndarray
    T: np.ndarray
    A1: np.ndarray
    A2: np.ndarray
    B2: np.ndarray
    K11: np.ndarray
    K12: np.ndarray
    A21: np.ndarray
    A_K: np.ndarray
    E: np.ndarray
    M: np.ndarray
    M_inv: np.ndarray
    K1: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    y_symbols: tuple[sp.Symbol, ...]
    v_symbols: tuple[sp.Symbol, ...]
    series: CenterManifoldSeries
    exact_manifold: sp.Matrix | None
    reduced_exponent: int
    reduced_leading: np.ndarray
    is_polynomial: bool
    taylor_degree: int | None
    spec: PlantSpec = field(repr=False)

    @property
    def B2K1(self) -> np.ndarray:
        """Gain with which the error ``e = (e_y; e_v)`` enters the ``w`` dynamics (eq. ``final``)."""
        return self.B2 @ self.K1

    def sigma_bound_trig_4_simple(self) -> float:
        """Admissible ``sigma`` of eq. ``trig_4_simple`` for this plant's ``P`` and ``Q``."""
        from etc_gym.theory.bounds import sigma_bound_trig_4_simple

        return sigma_bound_trig_4_simple(self.P, self.Q, self.B2K1)

    def sigma_bound_sigma_sf(self, s_f: float) -> float:
        """Admissible ``sigma`` of eq. ``sigma_sf`` for this plant's ``P``, ``Q`` and a given ``s_f``."""
        from etc_gym.theory.bounds import sigma_bound_sigma_sf

        return sigma_bound_sigma_sf(self.P, self.Q, self.B2K1, s_f)

    def manifold(self, order: int | None = None) -> sp.Matrix:
        """``h`` (exact if known and ``order is None``) or ``h^a`` truncated at ``order``."""
        if order is None and self.exact_manifold is not None:
            return self.exact_manifold
        return self.series.manifold(order)

    @cached_property
    def closed_loop_yv(self) -> sp.Matrix:
        """The closed loop ``(y'; v') = M^{-1} f(M (y; v), K(M (y; v)))`` as sympy expressions (built on demand)."""
        m_sym = _to_sympy_matrix(self.M)
        s = sp.Matrix([*self.y_symbols, *self.v_symbols])
        subs_x = dict(zip(self.spec.states, m_sym * s))
        u_of_s = self.spec.controller.xreplace(subs_x)
        subs_all = {**subs_x, **dict(zip(self.spec.inputs, u_of_s))}
        return (m_sym.inv() * self.spec.vector_field.xreplace(subs_all)).applyfunc(sp.expand)

    @property
    def a1_is_zero(self) -> bool:
        """True when ``A1 = 0`` (the first condition of the paper's Assumption 2)."""
        return bool(np.all(self.A1 == 0))

    @property
    def k1_has_paper_structure(self) -> bool:
        """True when ``K1 = [K12 + E K11, K11] = [0, K11]`` (the controller condition of Assumption 2)."""
        return bool(np.max(np.abs(self.K1[:, : self.k]), initial=0.0) <= 1e-9 * max(1.0, np.max(np.abs(self.K1))))

    @property
    def reduced_stable(self) -> bool:
        """True when the leading part ``g_p`` of the reduced dynamics is stabilizing (Assumption 2).

        For ``k = 1``: ``p`` odd and ``c < 0``.  For ``k > 1``: ``y . g_p(y) < 0`` at 2000 points
        of the unit sphere (a numerical check of ``y' g_1 <= -k_6 |y|^(p+1)``).
        """
        if self.k == 1:
            return self.reduced_exponent % 2 == 1 and float(self.reduced_leading[0]) < 0
        lead = self.series.reduced_parts[self.reduced_exponent]
        fn = sp.lambdify(self.y_symbols, list(lead), modules="numpy")
        directions = np.random.default_rng(0).normal(size=(2000, self.k))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        values = np.stack([np.broadcast_to(np.asarray(c, float), (2000,)) for c in fn(*directions.T)], axis=1)
        return bool(np.all(np.sum(values * directions, axis=1) < 0))

    @property
    def satisfies_assumption_2(self) -> bool:
        """The paper's Assumption 2: ``A1 = 0``, a stabilizing leading term with ``p > 1``, ``K1 = [0 K11]``."""
        return self.a1_is_zero and self.reduced_stable and self.k1_has_paper_structure


# ---------------------------------------------------------------------------------------------
# Analysis steps


def _coefficient_matrix(array: np.ndarray) -> list[list[Coefficient]]:
    return [[_to_coefficient(float(v)) for v in row] for row in np.atleast_2d(array)]


def _linearize(spec: PlantSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``A = df/dx``, ``B = df/du``, ``K = dK/dx`` at the origin, from degree-1 Taylor polynomials."""
    n, m = len(spec.states), len(spec.inputs)
    ring = TruncatedRing((1,) * (n + m), 1)
    leaves = {s: ring.variable(i) for i, s in enumerate((*spec.states, *spec.inputs))}
    try:
        f_polys = taylor_polynomials(spec.vector_field, ring, leaves)
        k_polys = taylor_polynomials(spec.controller, ring, leaves)
    except NotAnalyticError as err:
        raise PlantError(f"plant {spec.name!r}: {err}") from err

    def unit(i: int) -> tuple[int, ...]:
        mono = [0] * (n + m)
        mono[i] = 1
        return tuple(mono)

    zero = (0,) * (n + m)
    f0 = [float(p.get(zero, 0)) for p in f_polys]
    u0 = [float(p.get(zero, 0)) for p in k_polys]
    if any(abs(v) > 1e-12 for v in f0) or any(abs(v) > 1e-12 for v in u0):
        raise PlantError(
            f"the origin must be an equilibrium of the closed loop: f(0, 0) = {f0} and K(0) = {u0} must be "
            "zero; shift the state and input so that the equilibrium of interest is at the origin"
        )
    a = np.array([[float(p.get(unit(j), 0)) for j in range(n)] for p in f_polys])
    b = np.array([[float(p.get(unit(n + j), 0)) for j in range(m)] for p in f_polys]).reshape(n, m)
    k = np.array([[float(p.get(unit(j), 0)) for j in range(n)] for p in k_polys]).reshape(m, n)
    return a, b, k


def _split(a: np.ndarray, b: np.ndarray, k_gain: np.ndarray, name: str) -> dict[str, np.ndarray]:
    n = a.shape[0]
    a_cl = a + b @ k_gain
    eigenvalues = np.linalg.eigvals(a_cl)
    # Relative tolerance: a nilpotent block of size j computed in floats has eigenvalues ~ eps^(1/j).
    tol = _CENTER_TOL * max(1.0, float(np.max(np.abs(a_cl))))
    center = np.abs(eigenvalues.real) < tol
    shown = np.round(eigenvalues, 6).tolist()
    if not center.any():
        if np.all(eigenvalues.real < 0):
            hint = (
                "the controller makes the linearization Hurwitz, so the origin is exponentially stable and "
                "there is no center manifold: this package is for closed loops with modes the input cannot "
                "move (uncontrollable eigenvalues on the imaginary axis)"
            )
        else:
            hint = "the closed loop is unstable; no center manifold to analyse"
        raise NoCenterManifoldError(
            f"plant {name!r}: the closed-loop linearization A + B K has no eigenvalue on the imaginary axis "
            f"(eigenvalues {shown}): {hint}"
        )
    unstable = eigenvalues[~center]
    if np.any(unstable.real >= 0):
        raise NotHurwitzError(
            f"plant {name!r}: A_K is not Hurwitz: the closed-loop eigenvalues off the imaginary axis must have "
            f"negative real part, got {np.round(unstable, 6).tolist()} (all eigenvalues {shown}); change the "
            "controller gains on the stable part (K11 in u = K11 z + K12 y) to place them in the open left "
            "half-plane"
        )
    k = int(center.sum())
    if k == n:
        raise NoCenterManifoldError(
            f"plant {name!r}: every closed-loop eigenvalue is on the imaginary axis ({shown}); the paper needs a "
            "stable part z of dimension at least 1 for its triggering rules"
        )
    w_center = _left_invariant_rows(a_cl, lambda lam: abs(lam.real) < tol)
    if w_center.shape[0] != k:
        raise PlantError(f"plant {name!r}: could not separate the center subspace of the closed loop")
    driven = np.max(np.abs(w_center @ b))
    if driven > 1e-9:
        raise UncontrollableError(
            f"plant {name!r}: the center modes (closed-loop eigenvalues on the imaginary axis) are driven by the "
            f"input at first order (|W_c B| = {driven:.3g}); the paper's form (eq. nocenter) needs them "
            "uncontrollable. Controllable modes should be moved into the left half-plane by the gains instead"
        )
    # z coordinates: columns spanning ker(W_c), an A-invariant subspace since W_c A = A1 W_c.
    _, _, vh = np.linalg.svd(w_center)
    t_z = _rref_rows(vh[k:]).T
    t_y = np.linalg.pinv(w_center)
    t = np.hstack([t_y, t_z])
    t_inv = np.linalg.inv(t)
    a_new = t_inv @ a @ t
    b_new = t_inv @ b
    k_new = k_gain @ t
    scale = max(1.0, float(np.max(np.abs(a_cl))))
    a1, a21, a2 = a_new[:k, :k], a_new[k:, :k], a_new[k:, k:]
    a1 = np.where(np.abs(a1) <= 1e-10 * scale, 0.0, a1)
    b2 = b_new[k:]
    if not _controllable(a2, b2):
        raise UncontrollableError(
            f"plant {name!r}: the stable part (A2, B2) is not controllable, as the paper assumes (eq. nocenter); "
            "a stable mode the input cannot move is still allowed by center-manifold theory but not by the "
            "paper's construction: remove it from the model or make it reachable through u"
        )
    k12, k11 = k_new[:, :k], k_new[:, k:]
    a_k = a2 + b2 @ k11
    from scipy import linalg

    # Generalization of eq. finde to an open-loop coupling A21 (zero in the paper's form):
    # A_K E - E A1 + A21 + B2 K12 = 0 (scipy solves a X + X b = q).
    e = linalg.solve_sylvester(a_k, -a1, -(a21 + b2 @ k12))
    m = t @ np.block([[np.eye(k), np.zeros((k, n - k))], [e, np.eye(n - k)]])
    return dict(k=k, eigenvalues=eigenvalues, T=t, A1=a1, A21=a21, A2=a2, B2=b2, K11=k11, K12=k12, A_K=a_k, E=e, M=m)


def _closed_loop_taylor(
    spec: PlantSpec, m: np.ndarray, k: int, degree: int
) -> tuple[list[dict], list[list[Coefficient]], list[list[Coefficient]]]:
    """Closed loop in ``(y; v)`` as truncated Taylor polynomials (weights 1 for y, 2 for v).

    :returns: the polynomials with their linear part set to exactly ``diag(A1, A_K)``, and those
        two blocks as coefficient matrices.
    """
    n = len(spec.states)
    m_c = _coefficient_matrix(m)
    if all(isinstance(v, Fraction) for row in m_c for v in row):
        inv = sp.Matrix([[coefficient_to_sympy(v) for v in row] for row in m_c]).inv()
        m_inv_c: list[list[Coefficient]] = [[Fraction(int(v.p), int(v.q)) for v in inv.row(i)] for i in range(n)]
    else:
        m_inv_c = [[float(v) for v in row] for row in np.linalg.inv(np.array(m_c, dtype=float))]
    ring = TruncatedRing((1,) * k + (2,) * (n - k), degree)
    leaves = {x: ring.linear(m_c[i]) for i, x in enumerate(spec.states)}
    try:
        u_polys = taylor_polynomials(spec.controller, ring, leaves)
        leaves.update(zip(spec.inputs, u_polys))
        f_polys = taylor_polynomials(spec.vector_field, ring, leaves)
    except NotAnalyticError as err:
        raise PlantError(f"plant {spec.name!r}: {err}") from err
    closed = []
    for i in range(n):
        total: dict = {}
        for j in range(n):
            if m_inv_c[i][j] != 0:
                total = ring.add(total, f_polys[j], m_inv_c[i][j])
        closed.append(total)
    # Linear part: exactly block diagonal in (y; v) up to rounding; make it exact.
    scale = max([1.0, *(abs(float(c)) for p in closed for mono, c in p.items() if sum(mono) == 1)])
    linear = [[Fraction(0)] * n for _ in range(n)]
    for i, p in enumerate(closed):
        for j in range(n):
            mono = tuple(int(t == j) for t in range(n))
            c = p.pop(mono, Fraction(0))
            off_block = (i < k) != (j < k)
            if off_block:
                if abs(float(c)) > 1e-8 * scale:
                    raise PlantError(
                        f"plant {spec.name!r}: internal error: the closed loop in (y; v) is not block diagonal "
                        f"at first order (entry {i},{j} = {float(c):.3g})"
                    )
                continue
            if abs(float(c)) <= 1e-10 * scale and i < k:
                c = Fraction(0)  # A1 from rounding (eigenvalue 0 computed in floats)
            linear[i][j] = c
            if c != 0:
                p[mono] = c
    a1 = [row[:k] for row in linear[:k]]
    a_k = [row[k:] for row in linear[k:]]
    return closed, a1, a_k


def _warn(message: str, category: type[Warning]) -> None:
    warnings.warn(message, category, stacklevel=4)


def _analyze_uncached(spec: PlantSpec, order: int) -> tuple[PlantAnalysis, dict]:
    a, b, k_gain = _linearize(spec)
    parts = _split(a, b, k_gain, spec.name)
    k = parts["k"]
    n = len(spec.states)
    y_sym = _center_symbols(k)
    polynomial = spec.is_polynomial
    taylor_degree = None if polynomial else order + 1
    if not polynomial:
        _warn(
            f"plant {spec.name!r} is not polynomial: its closed loop is expanded in a Taylor series to degree "
            f"{order + 1} (weighted: y counts 1, v counts 2) for the center manifold of order {order} and the "
            f"reduced dynamics to degree {order + 1}; the environment itself integrates the exact equations",
            NonPolynomialWarning,
        )
    closed, a1_c, a_k_c = _closed_loop_taylor(spec, parts["M"], k, order + 1)
    raw = solve_center_manifold_polynomial(closed, k, a1_c, a_k_c, order)
    exact_coeffs = all(isinstance(c, Fraction) for p in closed for c in p.values())
    scale = max([1.0, *(abs(float(c)) for p in closed for c in p.values())])
    tolerance = 0.0 if exact_coeffs else 1e-9 * scale
    reduced_raw = raw.reduced_parts
    exact_manifold = None
    if spec.exact_manifold is not None:
        exact_manifold, reduced_raw = _check_exact_manifold(spec, closed, k, y_sym, order, tolerance)
    analysis_series = raw.to_sympy(y_sym, tolerance)
    series_for_p = PolynomialSeries(k=k, order=order, parts=raw.parts, reduced_parts=reduced_raw).to_sympy(
        y_sym, tolerance
    )
    p = series_for_p.exponent  # raises ReducedDynamicsDegenerate
    lead = series_for_p.reduced_parts[p]
    leading = np.array([float(sp.Poly(c, *y_sym).coeffs()[0]) if c != 0 else 0.0 for c in lead], dtype=float)
    q = np.eye(n - k) if spec.lyapunov_q is None else np.array(spec.lyapunov_q, dtype=float)
    if q.shape != (n - k, n - k):
        raise PlantError(
            f"plant {spec.name!r}: lyapunov_q must be ({n - k}, {n - k}) (the stable part has dimension {n - k}), "
            f"got {q.shape}"
        )
    from scipy import linalg

    p_mat = linalg.solve_continuous_lyapunov(parts["A_K"].T, -q)
    p_mat = 0.5 * (p_mat + p_mat.T)
    k1 = k_gain @ parts["M"]
    data = dict(
        k=k,
        A=a,
        B=b,
        K=k_gain,
        eigenvalues=parts["eigenvalues"],
        T=parts["T"],
        A1=parts["A1"],
        A2=parts["A2"],
        B2=parts["B2"],
        K11=parts["K11"],
        K12=parts["K12"],
        A21=parts["A21"],
        A_K=parts["A_K"],
        E=parts["E"],
        M=parts["M"],
        M_inv=np.linalg.inv(parts["M"]),
        K1=k1,
        Q=q,
        P=p_mat,
        reduced_exponent=p,
        reduced_leading=leading,
        is_polynomial=polynomial,
        taylor_degree=taylor_degree,
        zero_tolerance=tolerance,
        series_parts=raw.parts,
        series_reduced=raw.reduced_parts,
    )
    analysis = _build_analysis(spec, order, data, analysis_series, exact_manifold)
    _check_stability(analysis, order)
    return analysis, data


def _check_exact_manifold(
    spec: PlantSpec, closed: list[dict], k: int, y_sym: tuple[sp.Symbol, ...], order: int, tolerance: float
) -> tuple[sp.Matrix, dict[int, list[dict]]]:
    """Validate a user-given manifold against eq. ``partial`` to degree ``order + 1``; its reduced dynamics."""
    n = len(closed)
    try:
        exact = sp.Matrix(spec.exact_manifold(y_sym))
    except Exception as err:
        raise PlantError(
            f"plant {spec.name!r}: exact_manifold(y) failed for y = {y_sym}: {err!r}; it must take the tuple of "
            f"{k} center symbols and return the {n - k} components of h(y)"
        ) from err
    if exact.shape not in ((n - k, 1), (1, n - k)):
        raise PlantError(
            f"plant {spec.name!r}: exact_manifold must return {n - k} expressions (one per stable coordinate v), "
            f"got shape {exact.shape}"
        )
    exact = exact.reshape(n - k, 1)
    extra = exact.free_symbols - set(y_sym)
    if extra:
        raise PlantError(
            f"plant {spec.name!r}: exact_manifold uses symbols {sorted(map(str, extra))}; it may use only the "
            f"center symbols {[str(s) for s in y_sym]} it is given"
        )
    ring_y = TruncatedRing((1,) * k, order + 1)
    try:
        h = taylor_polynomials(exact, ring_y, {s: ring_y.variable(i) for i, s in enumerate(y_sym)})
    except NotAnalyticError as err:
        raise PlantError(f"plant {spec.name!r}: exact_manifold: {err}") from err
    if any(sum(mono) < 2 and abs(float(c)) > tolerance for p in h for mono, c in p.items()):
        raise PlantError(
            f"plant {spec.name!r}: exact_manifold must satisfy h(0) = 0 and Dh(0) = 0 (eq. center_quad), "
            f"got h(y) = {list(exact)}"
        )
    h = [{mono: c for mono, c in p.items() if sum(mono) >= 2} for p in h]
    sub_y = _compose(closed[:k], k, h, ring_y)
    sub_v = _compose(closed[k:], k, h, ring_y)
    dh_fy = _jacobian_times(h, sub_y, ring_y)
    for d in range(2, order + 2):
        for i in range(n - k):
            residual = ring_y.homogeneous(ring_y.add(sub_v[i], dh_fy[i], -1), d)
            worst = max((abs(float(c)) for c in residual.values()), default=0.0)
            if worst > tolerance:
                raise PlantError(
                    f"plant {spec.name!r}: the exact_manifold given does not satisfy the invariance equation "
                    f"(eq. partial) at degree {d} (component v{i + 1}, residual coefficient {worst:.3g}); note it "
                    "must be written in the (y; v) coordinates of analyze(spec).M, not in the plant's x"
                )
    reduced = {d: [ring_y.homogeneous(r, d) for r in sub_y] for d in range(1, order + 2)}
    return exact, reduced


def _check_stability(analysis: PlantAnalysis, order: int) -> None:
    if not analysis.a1_is_zero:
        _warn(
            f"plant {analysis.spec_name!r}: A1 = {analysis.A1.tolist()} is not zero (the center part has linear "
            "dynamics y' = A1 y); the manifold and the reduced dynamics are computed, and p is the degree of their "
            "leading nonlinear term, but the paper's Assumption 2 needs A1 = 0: its thresholds are not certified "
            "and the leading term alone does not decide stability",
            ReducedDynamicsWarning,
        )
        return
    if analysis.reduced_stable:
        return
    shown = [f"{c:.6g} y^{analysis.reduced_exponent}" for c in analysis.reduced_leading]
    if analysis.k > 1:
        shown = [str(c) for c in analysis.series.reduced_parts[analysis.reduced_exponent]]
    _warn(
        f"plant {analysis.spec_name!r}: the leading term of the reduced dynamics y' = {shown} (degree "
        f"{analysis.reduced_exponent}) does not make y = 0 asymptotically stable (Assumption 2 needs an odd p with "
        "y' g_p(y) < 0): the closed loop is not locally asymptotically stable and the paper's thresholds are "
        "not certified; change K12 or add a nonlinear term Kn(y) to the controller (section 'Choice of a "
        "controller')",
        ReducedDynamicsWarning,
    )


def _build_analysis(
    spec: PlantSpec,
    order: int,
    data: dict,
    series: CenterManifoldSeries,
    exact_manifold: sp.Matrix | None,
) -> PlantAnalysis:
    k = int(data["k"])
    n = len(spec.states)
    return PlantAnalysis(
        spec_name=spec.name,
        k=k,
        A=data["A"],
        B=data["B"],
        K=data["K"],
        closed_loop_eigenvalues=data["eigenvalues"],
        T=data["T"],
        A1=data["A1"],
        A2=data["A2"],
        B2=data["B2"],
        K11=data["K11"],
        K12=data["K12"],
        A21=data["A21"],
        A_K=data["A_K"],
        E=data["E"],
        M=data["M"],
        M_inv=data["M_inv"],
        K1=data["K1"],
        Q=data["Q"],
        P=data["P"],
        y_symbols=_center_symbols(k),
        v_symbols=_stable_symbols(n - k),
        series=series,
        exact_manifold=exact_manifold,
        reduced_exponent=int(data["reduced_exponent"]),
        reduced_leading=np.asarray(data["reduced_leading"], dtype=float),
        is_polynomial=bool(data["is_polynomial"]),
        taylor_degree=data["taylor_degree"],
        spec=spec,
    )


# ---------------------------------------------------------------------------------------------
# Caching

_MEMORY_CACHE: dict[tuple[str, int], PlantAnalysis] = {}
_ARRAY_KEYS = ("A", "B", "K", "T", "A1", "A2", "B2", "K11", "K12", "A21", "A_K", "E", "M", "M_inv", "K1", "Q", "P")


def cache_dir() -> Path:
    """Directory of the on-disk analysis cache (``$ETC_GYM_CACHE`` or ``~/.cache/etc_gym``)."""
    return Path(os.environ.get("ETC_GYM_CACHE", Path.home() / ".cache" / "etc_gym"))


def clear_memory_cache() -> None:
    """Forget the analyses held in memory (the disk cache is left alone)."""
    _MEMORY_CACHE.clear()


def _encode_coefficient(c: Coefficient) -> str | float:
    return f"{c.numerator}/{c.denominator}" if isinstance(c, Fraction) else float(c)


def _decode_coefficient(c: str | float) -> Coefficient:
    return Fraction(c) if isinstance(c, str) else float(c)


def _encode_parts(parts: dict[int, list[dict]]) -> dict[str, list[list]]:
    return {
        str(d): [[[list(mono), _encode_coefficient(c)] for mono, c in sorted(p.items())] for p in ps]
        for d, ps in parts.items()
    }


def _decode_parts(data: dict[str, list[list]]) -> dict[int, list[dict]]:
    return {int(d): [{tuple(mono): _decode_coefficient(c) for mono, c in p} for p in ps] for d, ps in data.items()}


def _to_json(data: dict) -> str:
    out = {key: np.asarray(data[key], dtype=float).tolist() for key in _ARRAY_KEYS}
    eig = np.asarray(data["eigenvalues"], dtype=complex)
    out.update(
        version=_CACHE_VERSION,
        k=int(data["k"]),
        eigenvalues_real=eig.real.tolist(),
        eigenvalues_imag=eig.imag.tolist(),
        reduced_exponent=int(data["reduced_exponent"]),
        reduced_leading=np.asarray(data["reduced_leading"], dtype=float).tolist(),
        is_polynomial=bool(data["is_polynomial"]),
        taylor_degree=data["taylor_degree"],
        zero_tolerance=float(data["zero_tolerance"]),
        series_parts=_encode_parts(data["series_parts"]),
        series_reduced=_encode_parts(data["series_reduced"]),
    )
    return json.dumps(out)


def _from_json(spec: PlantSpec, order: int, text: str) -> PlantAnalysis:
    raw = json.loads(text)
    if raw.get("version") != _CACHE_VERSION:
        raise ValueError("stale cache format")
    data = {key: np.array(raw[key], dtype=float) for key in _ARRAY_KEYS}
    data.update(
        k=int(raw["k"]),
        eigenvalues=np.array(raw["eigenvalues_real"]) + 1j * np.array(raw["eigenvalues_imag"]),
        reduced_exponent=raw["reduced_exponent"],
        reduced_leading=raw["reduced_leading"],
        is_polynomial=raw["is_polynomial"],
        taylor_degree=raw["taylor_degree"],
    )
    k = data["k"]
    data["A"] = data["A"].reshape(len(spec.states), len(spec.states))
    data["B"] = data["B"].reshape(len(spec.states), len(spec.inputs))
    data["K"] = data["K"].reshape(len(spec.inputs), len(spec.states))
    y_sym = _center_symbols(k)
    series = PolynomialSeries(
        k=k, order=order, parts=_decode_parts(raw["series_parts"]), reduced_parts=_decode_parts(raw["series_reduced"])
    ).to_sympy(y_sym, float(raw["zero_tolerance"]))
    exact = None
    if spec.exact_manifold is not None:  # validated when the cache file was written
        exact = sp.Matrix(spec.exact_manifold(y_sym)).reshape(len(spec.states) - k, 1)
    return _build_analysis(spec, order, data, series, exact)


def analyze(spec: PlantSpec, order: int | None = None, *, use_cache: bool = True) -> PlantAnalysis:
    """The paper's theory for ``spec`` with a center-manifold series of degree ``order``.

    Cached in memory and on disk (every number and coefficient is stored, so a cache hit does no
    symbolic work).  The warnings below are issued when the analysis is computed, once per process.

    :param spec: the plant.
    :param order: degree of the center-manifold series (default ``spec.manifold_order``); the
        reduced dynamics is then correct to degree ``order + 1``.
    :param use_cache: read and write the caches (``False`` always recomputes).
    :raises NoCenterManifoldError: no closed-loop eigenvalue on the imaginary axis.
    :raises NotHurwitzError: ``A_K`` not Hurwitz.
    :raises UncontrollableError: the center part is driven by ``u``, or ``(A2, B2)`` uncontrollable.
    :raises ReducedDynamicsDegenerate: the reduced dynamics vanish to the requested order (ask
        for a higher one).
    :raises PlantError: the origin is not an equilibrium, the plant is not smooth at the origin,
        or a given exact manifold does not solve eq. ``partial``.
    :warns NonPolynomialWarning: the plant is not polynomial; the message names the Taylor degree.
    :warns ReducedDynamicsWarning: the leading term of the reduced dynamics is not stabilizing.
    """
    if not isinstance(spec, PlantSpec):
        raise TypeError(f"analyze needs a PlantSpec, got {type(spec).__name__}")
    order = spec.manifold_order if order is None else order
    if not isinstance(order, (int, np.integer)) or isinstance(order, bool) or order < 2:
        raise PlantError(f"manifold order must be an integer of at least 2, got {order!r}")
    order = int(order)
    key = (spec.fingerprint(), order)
    if use_cache and key in _MEMORY_CACHE:
        return _MEMORY_CACHE[key]
    path = cache_dir() / f"{spec.name}-{key[0]}-order{order}.json"
    analysis = None
    if use_cache and path.exists():
        try:
            analysis = _from_json(spec, order, path.read_text())
        except Exception:  # corrupt or stale cache file: recompute and overwrite
            analysis = None
    if analysis is None:
        analysis, data = _analyze_uncached(spec, order)
        if use_cache:
            _atomic_write(path, _to_json(data))
    if use_cache:
        _MEMORY_CACHE[key] = analysis
    return analysis


def _atomic_write(path: Path, text: str) -> None:
    from etc_gym.atomic import atomic_write_text

    try:
        atomic_write_text(path, text)
    except OSError:  # read-only home: the in-memory cache still works
        pass
