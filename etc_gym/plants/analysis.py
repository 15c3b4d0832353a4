"""The paper's analysis of a plant, computed from its equations: :func:`analyze`.

From a :class:`~etc_gym.plants.spec.PlantSpec` to a :class:`~etc_gym.plants.record.PlantAnalysis`:
the linearization, the split ``x = T (y; z)`` into center and stable parts (eq. ``nocenter``),
``E`` (eq. ``finde``), the center-manifold series (eq. ``partial``), the reduced dynamics and its
exponent ``p``, ``P`` from the Lyapunov equation.  Each check of the paper's standing assumptions
raises a clear error.  Results are kept in memory (keyed by the spec's fingerprint, i.e. its
content) and on disk (:mod:`etc_gym.plants.cache`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from fractions import Fraction
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym._lazy import scipy_linalg as linalg
from etc_gym._lazy import sympy as sp
from etc_gym.plants import cache
from etc_gym.plants.record import PlantAnalysis
from etc_gym.plants.spec import (
    NoCenterManifoldError,
    NonPolynomialWarning,
    NotHurwitzError,
    PlantError,
    PlantSpec,
    ReducedDynamicsWarning,
    UncontrollableError,
    center_symbols,
)

if TYPE_CHECKING:
    from etc_gym.theory.center_manifold import CenterManifoldSeries

from etc_gym.theory.center_manifold import (
    Coefficient,
    NotAnalyticError,
    PolynomialSeries,
    TruncatedRing,
    coefficient_to_sympy,
    compose,
    jacobian_times,
    solve_center_manifold_polynomial,
    taylor_polynomials,
    to_coefficient,
)

__all__ = [
    "analyze",
    "analysis_from_data",
    "clear_memory_cache",
    "quiet_expansion",
    "verify_analysis",
    "MAX_MANIFOLD_ORDER",
]

MAX_MANIFOLD_ORDER = 30
"""Highest order of the center-manifold series (the work grows fast with the order: order 8 of the
MIP takes a fraction of a second, order 30 minutes)."""

_CENTER_TOL = 1e-6  # |Re lambda| below this (times max|A_cl|, at least 1) is on the imaginary axis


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
    _, vectors, count = linalg.schur(matrix.T, output="real", sort=lambda re, im: select(complex(re, im)))
    return _rref_rows(vectors[:, :count].T)


def _controllable(a: np.ndarray, b: np.ndarray) -> bool:
    n = a.shape[0]
    blocks = [b]
    for _ in range(n - 1):
        blocks.append(a @ blocks[-1])
    return np.linalg.matrix_rank(np.hstack(blocks), tol=1e-9) == n


# ---------------------------------------------------------------------------------------------
# Analysis steps


def _coefficient_matrix(array: np.ndarray) -> list[list[Coefficient]]:
    return [[to_coefficient(float(v)) for v in row] for row in np.atleast_2d(array)]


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


def _split(a: np.ndarray, b: np.ndarray, k_gain: np.ndarray, name: str) -> dict[str, Any]:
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
    linear: list[list[Coefficient]] = [[Fraction(0)] * n for _ in range(n)]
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


_QUIET_EXPANSIONS: set[str] = set()
"""Fingerprints of the specs whose Taylor expansion is documented (the built-in plants): no warning."""


def quiet_expansion(spec: PlantSpec) -> None:
    """Issue no :class:`NonPolynomialWarning` for ``spec`` at any order (a built-in plant, whose
    expansion is documented); user plants keep the warning."""
    _QUIET_EXPANSIONS.add(spec.fingerprint())


def _leading_term(series: CenterManifoldSeries) -> tuple[int, np.ndarray]:
    """``p`` and the leading coefficients of the reduced dynamics of ``series`` (see :class:`PlantAnalysis`).

    :raises ReducedDynamicsDegenerate: the reduced dynamics vanish to the series' degree.
    """
    p = series.exponent
    y_sym = series.y
    leading = [float(sp.Poly(c, *y_sym).coeffs()[0]) if c != 0 else 0.0 for c in series.reduced_parts[p]]
    return p, np.array(leading, dtype=float)


def _lyapunov_q(spec: PlantSpec, stable: int) -> np.ndarray:
    """``Q`` of the Lyapunov equation for a stable part of dimension ``stable`` (identity unless the spec sets it)."""
    q = np.eye(stable) if spec.lyapunov_q is None else np.array(spec.lyapunov_q, dtype=float)
    if q.shape != (stable, stable):
        raise PlantError(
            f"plant {spec.name!r}: lyapunov_q must be ({stable}, {stable}) (the stable part has dimension {stable}), "
            f"got {q.shape}"
        )
    return q


def _warn(message: str, category: type[Warning]) -> None:
    warnings.warn(message, category, stacklevel=4)


def _analyze_uncached(spec: PlantSpec, order: int) -> tuple[PlantAnalysis, dict]:
    a, b, k_gain = _linearize(spec)
    parts = _split(a, b, k_gain, spec.name)
    k = int(parts["k"])
    n = len(spec.states)
    y_sym = center_symbols(k)
    polynomial = spec.is_polynomial
    taylor_degree = None if polynomial else order + 1
    if not polynomial and spec.fingerprint() not in _QUIET_EXPANSIONS:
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
    series_for_p = PolynomialSeries(k=k, order=order, parts=raw.parts, reduced_parts=reduced_raw).to_sympy(
        y_sym, tolerance
    )
    p, leading = _leading_term(series_for_p)  # raises ReducedDynamicsDegenerate
    q = _lyapunov_q(spec, n - k)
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
    analysis = analysis_from_data(spec, order, data, exact_manifold is not None)
    _check_stability(analysis, order)
    return analysis, data


def _check_exact_manifold(
    spec: PlantSpec, closed: list[dict], k: int, y_sym: tuple[sp.Symbol, ...], order: int, tolerance: float
) -> tuple[sp.Matrix, dict[int, list[dict]]]:
    """Validate a user-given manifold against eq. ``partial`` to degree ``order + 1``; its reduced dynamics."""
    n = len(closed)
    assert spec.exact_manifold is not None
    try:
        exact = spec.exact_manifold_matrix(y_sym)
    except PlantError:
        raise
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
    sub_y = compose(closed[:k], k, h, ring_y)
    sub_v = compose(closed[k:], k, h, ring_y)
    dh_fy = jacobian_times(h, sub_y, ring_y)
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


def analysis_from_data(spec: PlantSpec, order: int, data: dict[str, Any], has_exact_manifold: bool) -> PlantAnalysis:
    """The analysis of ``spec`` at ``order`` from its data (as :mod:`etc_gym.plants.cache` stores it),
    with no symbolic work and no checks (the sympy forms of the series and the exact manifold are
    made on first use); :func:`analyze` checks what it reads, and so does
    :mod:`etc_gym.plants.snapshot`.

    :param has_exact_manifold: ``spec`` gives an exact manifold (checked when the data was computed).
    """
    k = int(data["k"])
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
        reduced_exponent=int(data["reduced_exponent"]),
        reduced_leading=np.asarray(data["reduced_leading"], dtype=float),
        is_polynomial=bool(data["is_polynomial"]),
        taylor_degree=data["taylor_degree"],
        spec=spec,
        series_data=PolynomialSeries(
            k=k, order=order, parts=data["series_parts"], reduced_parts=data["series_reduced"]
        ),
        zero_tolerance=float(data["zero_tolerance"]),
        has_exact_manifold=has_exact_manifold,
    )


_MEMORY: dict[tuple[str, int], PlantAnalysis] = {}


def clear_memory_cache() -> None:
    """Forget the analyses held in memory (the disk cache is left alone)."""
    _MEMORY.clear()


_LINEAR_PARTS = ("T", "A1", "A21", "A2", "B2", "K11", "K12", "A_K", "E", "M")


def _check_linear_parts(spec: PlantSpec, a: PlantAnalysis) -> None:
    """The linear algebra of ``a`` recomputed from ``spec`` (cheap: no series) and compared.

    A cache entry whose checksum was recomputed after an edit still has to agree with the
    equations it claims to come from: gains, split, ``E``, ``M``, ``K1``, ``Q``, the eigenvalues,
    the polynomial flag and the Taylor degree.

    :raises ValueError: naming the first quantity that differs.
    """
    a_lin, b_lin, k_lin = _linearize(spec)
    parts = _split(a_lin, b_lin, k_lin, spec.name)
    n = len(spec.states)
    k = int(parts["k"])
    if a.k != k:
        raise ValueError(f"it has k = {a.k} center coordinates, the equations give {k}")
    expected = {"A": a_lin, "B": b_lin, "K": k_lin, **{name: parts[name] for name in _LINEAR_PARTS}}
    expected.update(M_inv=np.linalg.inv(parts["M"]), K1=k_lin @ parts["M"], Q=_lyapunov_q(spec, n - k))
    for name, value in expected.items():
        stored = np.asarray(getattr(a, name), dtype=float)
        scale = max(1.0, float(np.abs(value).max(initial=0.0)))
        if stored.shape != value.shape or not np.allclose(stored, value, rtol=1e-9, atol=1e-9 * scale):
            raise ValueError(f"its {name} differs from the one the equations give")
    eig = np.sort_complex(np.asarray(a.closed_loop_eigenvalues, dtype=complex))
    if eig.shape != (n,) or not np.allclose(eig, np.sort_complex(parts["eigenvalues"]), rtol=1e-9, atol=1e-9):
        raise ValueError("its closed-loop eigenvalues differ from those of the equations")
    polynomial = spec.is_polynomial
    taylor_degree = None if polynomial else a.series.order + 1
    if a.is_polynomial != polynomial or a.taylor_degree != taylor_degree:
        raise ValueError("its polynomial flag or Taylor degree differs from the equations'")


def _check_leading_term(a: PlantAnalysis) -> None:
    """``p`` and the leading coefficients stored beside the series are the series' own.

    :raises ValueError: if they differ.
    """
    p, leading = _leading_term(a.series)
    if a.reduced_exponent != p or not np.allclose(a.reduced_leading, leading, rtol=1e-9, atol=0.0):
        raise ValueError(f"its reduced exponent p = {a.reduced_exponent} and leading term differ from its series'")


def verify_analysis(spec: PlantSpec, analysis: PlantAnalysis, scale: float = 1e-3) -> None:
    """Check an analysis against the plant's equations; raise ``ValueError`` naming what fails.

    The linear parts are those of the spec (:func:`_check_linear_parts`: ``A``, ``B``, ``K``,
    the split, ``E``, ``M``, ``K1 = K M``, ``Q``, the eigenvalues, ``p`` and the leading term of
    the stored series, the Taylor degree); ``E`` solves eq. ``finde`` and ``P`` the Lyapunov
    equation (symmetric positive definite);
    at ``|y| = scale`` the manifold satisfies the invariance equation (eq. ``partial``) and the
    reduced dynamics match ``y'`` on the manifold, to within 10 % of ``|A_K h|`` and ``|y'|``
    respectively (their truncation errors are of higher order).  Used on every analysis read from the disk cache.
    """
    a = analysis
    size = max(1.0, float(np.abs(a.A_K).max()), float(np.abs(a.A1).max()))
    e_res = a.A_K @ a.E - a.E @ a.A1 + a.A21 + a.B2 @ a.K12
    if np.abs(e_res).max() > 1e-8 * size * max(1.0, float(np.abs(a.E).max())):
        raise ValueError("E does not solve eq. finde (A_K E - E A1 + A21 + B2 K12 = 0)")
    p_res = a.A_K.T @ a.P + a.P @ a.A_K + a.Q
    if np.abs(p_res).max() > 1e-8 * size * max(1.0, float(np.abs(a.P).max())):
        raise ValueError("P does not solve the Lyapunov equation A_K' P + P A_K = -Q")
    if not np.allclose(a.P, a.P.T) or np.linalg.eigvalsh(0.5 * (a.P + a.P.T)).min() <= 0:
        raise ValueError("P is not symmetric positive definite")
    _check_linear_parts(spec, a)
    k, n = a.k, len(spec.states)
    y_sym = a.y_symbols
    h_expr = a.manifold(None if a.exact_manifold is not None else a.series.order)
    f = sp.lambdify([*spec.states, *spec.inputs], list(spec.vector_field), modules="math")
    control = sp.lambdify(list(spec.states), list(spec.controller), modules="math")
    h = sp.lambdify(y_sym, list(h_expr), modules="math")
    dh = sp.lambdify(y_sym, h_expr.jacobian(sp.Matrix(y_sym)).tolist(), modules="math")
    reduced = sp.lambdify(y_sym, list(a.series.reduced(a.series.order + 1)), modules="math")
    directions = np.random.default_rng(0).normal(size=(4, k))
    for direction in directions / np.linalg.norm(directions, axis=1, keepdims=True):
        y = scale * direction
        v = np.array(h(*y), dtype=float).reshape(n - k)
        x = a.M @ np.concatenate([y, v])
        rates = a.M_inv @ np.array(f(*x, *control(*x)), dtype=float)
        y_dot, v_dot = rates[:k], rates[k:]
        invariance = v_dot - np.array(dh(*y), dtype=float).reshape(n - k, k) @ y_dot
        # Each term of the invariance equation is O(|y|^2) (A_K h); its residual is O(|y|^(order+1)).
        if np.linalg.norm(invariance) > 0.1 * np.linalg.norm(a.A_K @ v) + 1e-14:
            raise ValueError(f"the manifold does not satisfy the invariance equation (eq. partial) at |y| = {scale:g}")
        mismatch = y_dot - np.array(reduced(*y), dtype=float).reshape(k)
        if np.linalg.norm(mismatch) > 0.1 * np.linalg.norm(y_dot) + 1e-14:
            raise ValueError(f"the reduced dynamics do not match y' on the manifold at |y| = {scale:g}")
    _check_leading_term(a)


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
    if not isinstance(order, (int, np.integer)) or isinstance(order, bool) or not 2 <= order <= MAX_MANIFOLD_ORDER:
        raise PlantError(
            f"manifold order must be an integer of at least 2 (at most {MAX_MANIFOLD_ORDER}), got {order!r}"
        )
    order = int(order)
    key = (spec.fingerprint(), order)
    if use_cache and key in _MEMORY:
        return _MEMORY[key]
    analysis = None
    if use_cache:
        data = cache.read_data(spec, order)
        if data is not None:
            try:
                analysis = analysis_from_data(spec, order, data, spec.exact_manifold is not None)
                verify_analysis(spec, analysis)
            except Exception as exc:  # noqa: BLE001 - a consistent-looking file that is wrong: recompute
                warnings.warn(
                    f"analysis cache {cache.cache_path(spec, order)} not used: {exc}; recomputing",
                    cache.CacheWarning,
                    stacklevel=2,
                )
                analysis = None
    if analysis is None:
        analysis, data = _analyze_uncached(spec, order)
        if use_cache:
            cache.write_data(spec, order, data)
    if use_cache:
        _MEMORY[key] = analysis
    return analysis
