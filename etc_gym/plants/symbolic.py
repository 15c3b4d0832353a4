"""From a symbolic plant to everything the environments and triggering rules need.

This module is the single code path for every plant, built-in or user-defined:

1. :class:`PlantSpec` holds the plant as sympy expressions (state and input symbols, the vector
   field ``f(x, u)``, the fixed controller ``u = K(x)``) plus the facts an environment needs (its
   domain, initial states, defaults).
2. :func:`analyze` computes the paper's theory from those equations: the linearization, the
   split ``x = T (y; z)`` into center and stable parts (eq. ``nocenter``), ``E`` (eq. ``finde``),
   the center-manifold series (eq. ``partial``), the reduced dynamics and its exponent ``p``,
   ``P`` from the Lyapunov equation, and the admissible thresholds (eqs. ``trig_4_simple`` and
   ``sigma_sf``).  Each check of the paper's standing assumptions raises a clear error.
3. :class:`etc_gym.plants.numeric.Plant` wraps the analysis with fast numeric functions on
   batched arrays of shape ``(..., n)``, generated once from the same expressions.

Analyses are cached in memory and on disk (``$ETC_GYM_CACHE`` or ``~/.cache/etc_gym``), so that
making an environment for a plant already analysed is fast.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
import sympy as sp

from etc_gym.theory.bounds import (
    sigma_bound_sigma_sf,
    sigma_bound_trig_4_simple,
    solve_finde,
    solve_lyapunov,
)
from etc_gym.theory.center_manifold import (
    CenterManifoldSeries,
    ReducedDynamicsDegenerate,
    homogeneous_part,
    solve_center_manifold,
)

__all__ = [
    "PlantSpec",
    "PlantAnalysis",
    "PlantError",
    "NoCenterManifoldError",
    "NotHurwitzError",
    "UncontrollableError",
    "ReducedDynamicsDegenerate",
    "NonPolynomialWarning",
    "analyze",
]

_CENTER_TOL = 1e-9


class PlantError(ValueError):
    """A plant that does not satisfy the paper's standing assumptions."""


class NoCenterManifoldError(PlantError):
    """The closed loop has no eigenvalue on the imaginary axis, so there is no center manifold."""


class NotHurwitzError(PlantError):
    """``A_K`` (the closed-loop stable part) has an eigenvalue with non-negative real part."""


class UncontrollableError(PlantError):
    """The center part is driven by the input, or ``(A2, B2)`` is not controllable."""


class NonPolynomialWarning(UserWarning):
    """The plant is not polynomial; its Taylor series is used to the order named in the message."""


InitialSampler = Callable[[np.random.Generator], np.ndarray]


@dataclass(frozen=True, eq=False)
class PlantSpec:
    """A plant with a center manifold, as sympy expressions, plus the facts an environment needs.

    :param name: short identifier (used in ids, cache files and messages).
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
    :param s_f: the constant ``s_f`` of eq. ``sigma_sf``.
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

    def __post_init__(self) -> None:
        n = len(self.states)
        f = sp.Matrix(self.vector_field)
        k = sp.Matrix(self.controller)
        object.__setattr__(self, "vector_field", f)
        object.__setattr__(self, "controller", k)
        if f.shape != (n, 1):
            raise PlantError(f"vector_field must have one expression per state ({n}), got shape {f.shape}")
        if k.shape != (len(self.inputs), 1):
            raise PlantError(f"controller must have one expression per input ({len(self.inputs)}), got shape {k.shape}")
        allowed = set(self.states) | set(self.inputs)
        extra = f.free_symbols - allowed
        if extra:
            raise PlantError(f"vector_field uses symbols {sorted(map(str, extra))} that are neither states nor inputs")
        extra = k.free_symbols - set(self.states)
        if extra:
            raise PlantError(f"controller uses symbols {sorted(map(str, extra))} that are not states")
        if len(self.domain_low) != n or len(self.domain_high) != n:
            raise PlantError(f"domain_low and domain_high need {n} entries each")
        if any(lo >= 0 or hi <= 0 for lo, hi in zip(self.domain_low, self.domain_high)):
            raise PlantError("the domain box must contain the origin in its interior")
        if self.manifold_order < 2:
            raise PlantError(f"manifold_order must be at least 2, got {self.manifold_order}")
        if self.dt <= 0 or not math.isfinite(self.dt):
            raise PlantError(f"dt must be positive and finite, got {self.dt}")
        if self.horizon <= 0 or not math.isfinite(self.horizon):
            raise PlantError(f"horizon must be positive and finite, got {self.horizon}")

    @staticmethod
    def linear_controller(gains: np.ndarray | list, states: tuple[sp.Symbol, ...]) -> sp.Matrix:
        """``u = K x`` as sympy expressions, from an ``m x n`` gain matrix."""
        gains = sp.Matrix(gains)
        return gains * sp.Matrix(states)

    def fingerprint(self) -> str:
        """A hash of the equations and analysis settings (the cache key)."""
        text = "|".join(
            [
                self.name,
                sp.srepr(self.vector_field),
                sp.srepr(self.controller),
                sp.srepr(tuple(self.states)),
                sp.srepr(tuple(self.inputs)),
                repr(self.lyapunov_q),
                sp.srepr(self.exact_manifold(_center_symbols(1))) if self.exact_manifold else "none",
            ]
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _center_symbols(k: int) -> tuple[sp.Symbol, ...]:
    return sp.symbols("y1:%d" % (k + 1)) if k > 1 else (sp.Symbol("y"),)


def _stable_symbols(count: int) -> tuple[sp.Symbol, ...]:
    return sp.symbols("v1:%d" % (count + 1))


def _to_sympy_number(value: float) -> sp.Expr:
    """Exact rational when ``value`` is a simple fraction, else a sympy Float."""
    if abs(value) < 1e-13:
        return sp.Integer(0)
    frac = Fraction(value).limit_denominator(1000)
    if abs(float(frac) - value) <= 1e-12 * max(1.0, abs(value)):
        return sp.Rational(frac.numerator, frac.denominator)
    return sp.Float(value, 17)


def _to_sympy_matrix(array: np.ndarray) -> sp.Matrix:
    array = np.atleast_2d(array)
    return sp.Matrix(array.shape[0], array.shape[1], [_to_sympy_number(float(a)) for a in array.ravel()])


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
    closed_loop_yv: sp.Matrix
    series: CenterManifoldSeries
    exact_manifold: sp.Matrix | None
    reduced_exponent: int
    reduced_leading: np.ndarray
    is_polynomial: bool

    @property
    def B2K1(self) -> np.ndarray:
        """Gain with which the error ``e = (e_y; e_v)`` enters the ``w`` dynamics (eq. ``final``)."""
        return self.B2 @ self.K1

    def sigma_bound_trig_4_simple(self) -> float:
        """Admissible ``sigma`` of eq. ``trig_4_simple`` for this plant's ``P`` and ``Q``."""
        return sigma_bound_trig_4_simple(self.P, self.Q, self.B2K1)

    def sigma_bound_sigma_sf(self, s_f: float) -> float:
        """Admissible ``sigma`` of eq. ``sigma_sf`` for this plant's ``P``, ``Q`` and a given ``s_f``."""
        return sigma_bound_sigma_sf(self.P, self.Q, self.B2K1, s_f)

    def manifold(self, order: int | None = None) -> sp.Matrix:
        """``h`` (exact if known and ``order is None``) or ``h^a`` truncated at ``order``."""
        if order is None and self.exact_manifold is not None:
            return self.exact_manifold
        return self.series.manifold(order)

    @property
    def reduced_stable(self) -> bool:
        """True when the leading term ``c y^p`` of the 1-D reduced dynamics is stabilizing (Assumption 2)."""
        if self.k != 1:
            return False
        return self.reduced_exponent % 2 == 1 and float(self.reduced_leading[0]) < 0


def _linearize(spec: PlantSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    origin = {s: 0 for s in (*spec.states, *spec.inputs)}
    x = sp.Matrix(spec.states)
    u = sp.Matrix(spec.inputs)
    a = np.array(spec.vector_field.jacobian(x).subs(origin).evalf(), dtype=float)
    b = np.array(spec.vector_field.jacobian(u).subs(origin).evalf(), dtype=float)
    k = np.array(spec.controller.jacobian(x).subs(origin).evalf(), dtype=float)
    f0 = np.array(spec.vector_field.subs(origin).evalf(), dtype=float)
    u0 = np.array(spec.controller.subs(origin).evalf(), dtype=float)
    if np.any(np.abs(f0) > 1e-12) or np.any(np.abs(u0) > 1e-12):
        raise PlantError("the origin must be an equilibrium: f(0, 0) = 0 and K(0) = 0")
    return a, b, k


def _split(a: np.ndarray, b: np.ndarray, k_gain: np.ndarray) -> dict[str, np.ndarray]:
    n = a.shape[0]
    a_cl = a + b @ k_gain
    eigenvalues = np.linalg.eigvals(a_cl)
    center = np.abs(eigenvalues.real) < _CENTER_TOL
    if not center.any():
        raise NoCenterManifoldError(
            f"the closed-loop linearization has no eigenvalue on the imaginary axis (eigenvalues "
            f"{np.round(eigenvalues, 6).tolist()}): there is no center manifold to analyse"
        )
    unstable = eigenvalues[~center]
    if np.any(unstable.real >= 0):
        raise NotHurwitzError(
            f"A_K is not Hurwitz: closed-loop eigenvalues off the imaginary axis must have negative "
            f"real part, got {np.round(unstable, 6).tolist()}"
        )
    k = int(center.sum())
    w_center = _left_invariant_rows(a_cl, lambda lam: abs(lam.real) < _CENTER_TOL)
    if w_center.shape[0] != k:
        raise PlantError("could not separate the center subspace of the closed loop")
    if np.max(np.abs(w_center @ b)) > 1e-9:
        raise UncontrollableError(
            "the center modes are driven by the input at first order (W_c B != 0): the paper needs "
            "uncontrollable modes on the imaginary axis (eq. nocenter)"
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
    a1, a21, a2 = a_new[:k, :k], a_new[k:, :k], a_new[k:, k:]
    b2 = b_new[k:]
    if not _controllable(a2, b2):
        raise UncontrollableError("the stable part (A2, B2) is not controllable, as the paper assumes (eq. nocenter)")
    k12, k11 = k_new[:, :k], k_new[:, k:]
    a_k = a2 + b2 @ k11
    # Generalization of eq. finde to an open-loop coupling A21 (zero in the paper's form).
    e = solve_finde(a_k, a1, a21 + b2 @ k12)
    m = t @ np.block([[np.eye(k), np.zeros((k, n - k))], [e, np.eye(n - k)]])
    return dict(k=k, eigenvalues=eigenvalues, T=t, A1=a1, A21=a21, A2=a2, B2=b2, K11=k11, K12=k12, A_K=a_k, E=e, M=m)


def _analyze_uncached(spec: PlantSpec, order: int, series: CenterManifoldSeries | None = None) -> PlantAnalysis:
    a, b, k_gain = _linearize(spec)
    parts = _split(a, b, k_gain)
    k = parts["k"]
    n = len(spec.states)
    y_sym = _center_symbols(k)
    v_sym = _stable_symbols(n - k)
    m_sym = _to_sympy_matrix(parts["M"])
    m_inv_sym = m_sym.inv()
    s = sp.Matrix([*y_sym, *v_sym])
    x_of_s = m_sym * s
    subs_x = dict(zip(spec.states, x_of_s))
    u_of_s = spec.controller.xreplace(subs_x)
    subs_all = {**subs_x, **dict(zip(spec.inputs, u_of_s))}
    closed = (m_inv_sym * spec.vector_field.xreplace(subs_all)).applyfunc(sp.expand)
    polynomial = all(expr.is_polynomial(*s) for expr in closed)
    if not polynomial:
        warnings.warn(
            f"plant {spec.name!r} is not polynomial: its closed loop is expanded in Taylor series to "
            f"degree {order + 1} for the center manifold (order {order}) and reduced dynamics",
            NonPolynomialWarning,
            stacklevel=3,
        )
    jac = closed.jacobian(s).subs({si: 0 for si in s})
    a1_sym = jac[:k, :k]
    a_k_sym = jac[k:, k:]
    if series is None:
        series = solve_center_manifold(y_sym, v_sym, closed[:k, :], closed[k:, :], a1_sym, a_k_sym, order)
    exact = None
    if spec.exact_manifold is not None:
        exact = sp.Matrix(spec.exact_manifold(y_sym))
        residual = closed[k:, :].xreplace(dict(zip(v_sym, exact))) - exact.jacobian(sp.Matrix(y_sym)) * closed[
            :k, :
        ].xreplace(dict(zip(v_sym, exact)))
        for d in range(1, order + 3):
            if any(homogeneous_part(r, y_sym, d) != 0 for r in residual):
                raise PlantError(
                    f"the exact_manifold given for {spec.name!r} does not satisfy the invariance "
                    f"equation (eq. partial) at degree {d}"
                )
        reduced_expr = closed[:k, :].xreplace(dict(zip(v_sym, exact)))
        reduced_parts = {
            d: sp.Matrix([homogeneous_part(r, y_sym, d) for r in reduced_expr]) for d in range(1, order + 2)
        }
        series_for_p = CenterManifoldSeries(y=y_sym, parts=series.parts, order=order, reduced_parts=reduced_parts)
    else:
        series_for_p = series
    p = series_for_p.exponent  # raises ReducedDynamicsDegenerate
    lead = series_for_p.reduced_parts[p]
    leading = np.array([float(sp.Poly(c, *y_sym).coeffs()[0]) if c != 0 else 0.0 for c in lead], dtype=float)
    q = np.eye(n - k) if spec.lyapunov_q is None else np.array(spec.lyapunov_q, dtype=float)
    p_mat = solve_lyapunov(parts["A_K"], q)
    k1 = k_gain @ parts["M"]
    return PlantAnalysis(
        spec_name=spec.name,
        k=k,
        A=a,
        B=b,
        K=k_gain,
        closed_loop_eigenvalues=parts["eigenvalues"],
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
        y_symbols=y_sym,
        v_symbols=v_sym,
        closed_loop_yv=closed,
        series=series,
        exact_manifold=exact,
        reduced_exponent=p,
        reduced_leading=leading,
        is_polynomial=polynomial,
    )


_MEMORY_CACHE: dict[tuple[str, int], PlantAnalysis] = {}


def cache_dir() -> Path:
    """Directory of the on-disk analysis cache (``$ETC_GYM_CACHE`` or ``~/.cache/etc_gym``)."""
    return Path(os.environ.get("ETC_GYM_CACHE", Path.home() / ".cache" / "etc_gym"))


def _series_to_json(series: CenterManifoldSeries) -> str:
    return json.dumps(
        {
            "order": series.order,
            "parts": {str(d): sp.srepr(m) for d, m in series.parts.items()},
            "reduced": {str(d): sp.srepr(m) for d, m in series.reduced_parts.items()},
        }
    )


def _series_from_json(text: str, y: tuple[sp.Symbol, ...]) -> CenterManifoldSeries:
    data = json.loads(text)
    return CenterManifoldSeries(
        y=y,
        parts={int(d): sp.sympify(s) for d, s in data["parts"].items()},
        order=int(data["order"]),
        reduced_parts={int(d): sp.sympify(s) for d, s in data["reduced"].items()},
    )


def analyze(spec: PlantSpec, order: int | None = None) -> PlantAnalysis:
    """The paper's theory for ``spec`` with a center-manifold series of degree ``order``.

    Cached in memory and on disk (only the sympy series is stored on disk; the linear algebra is
    recomputed, which takes milliseconds).

    :raises NoCenterManifoldError: no closed-loop eigenvalue on the imaginary axis.
    :raises NotHurwitzError: ``A_K`` not Hurwitz.
    :raises UncontrollableError: the center part is driven by ``u``, or ``(A2, B2)`` uncontrollable.
    :raises ReducedDynamicsDegenerate: the reduced dynamics vanish to the requested order.
    """
    order = spec.manifold_order if order is None else int(order)
    if order < 2:
        raise PlantError(f"manifold order must be at least 2, got {order}")
    key = (spec.fingerprint(), order)
    if key in _MEMORY_CACHE:
        return _MEMORY_CACHE[key]
    path = cache_dir() / f"{spec.name}-{key[0]}-order{order}.json"
    cached_series = None
    if path.exists():
        try:
            a, b, k_gain = _linearize(spec)
            k = _split(a, b, k_gain)["k"]
            cached_series = _series_from_json(path.read_text(), _center_symbols(k))
        except Exception:  # corrupt or stale cache file: recompute and overwrite
            cached_series = None
    if cached_series is not None:
        analysis = _analyze_uncached(spec, order, cached_series)
    else:
        analysis = _analyze_uncached(spec, order)
        _atomic_write(path, _series_to_json(analysis.series))
    _MEMORY_CACHE[key] = analysis
    return analysis


def _atomic_write(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as handle:
            handle.write(text)
            tmp = handle.name
        os.replace(tmp, path)
    except OSError:  # read-only home: the in-memory cache still works
        pass
