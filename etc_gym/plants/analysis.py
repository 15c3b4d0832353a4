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
from fractions import Fraction
from typing import Any

import numpy as np

from etc_gym._lazy import scipy_linalg as linalg
from etc_gym._lazy import sympy as sp
from etc_gym.checks import integer
from etc_gym.errors import InvalidTypeError
from etc_gym.moved import module_getattr
from etc_gym.plants import cache
from etc_gym.plants.analysis_checks import (
    check_exact_manifold,
    check_stability,
    expansion_is_quiet,
    leading_term,
    verify_analysis,
    warn_analysis,
)
from etc_gym.plants.errors import NonPolynomialWarning, PlantError
from etc_gym.plants.linear_split import coefficient_matrix, linearize, lyapunov_q, split_center_stable
from etc_gym.plants.record import PlantAnalysis
from etc_gym.plants.spec import PlantSpec, center_symbols
from etc_gym.theory.center_manifold import PolynomialSeries, solve_center_manifold_polynomial
from etc_gym.theory.taylor import Coefficient, NotAnalyticError, TruncatedRing, coefficient_to_sympy, taylor_polynomials

__all__ = [
    "analyze",
    "analysis_from_data",
    "clear_memory_cache",
    "MAX_MANIFOLD_ORDER",
]

MAX_MANIFOLD_ORDER = 30
"""Highest order of the center-manifold series (the work grows fast with the order: order 8 of the
MIP takes a fraction of a second, order 30 minutes)."""


def _closed_loop_taylor(
    spec: PlantSpec, m: np.ndarray, k: int, degree: int
) -> tuple[list[dict], list[list[Coefficient]], list[list[Coefficient]]]:
    """Closed loop in ``(y; v)`` as truncated Taylor polynomials (weights 1 for y, 2 for v).

    :returns: the polynomials with their linear part set to exactly ``diag(A1, A_K)``, and those
        two blocks as coefficient matrices.
    """
    n = len(spec.states)
    m_c = coefficient_matrix(m)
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


def _analyze_uncached(spec: PlantSpec, order: int) -> tuple[PlantAnalysis, dict]:
    a, b, k_gain = linearize(spec)
    parts = split_center_stable(a, b, k_gain, spec.name)
    k = int(parts["k"])
    n = len(spec.states)
    y_sym = center_symbols(k)
    polynomial = spec.is_polynomial
    taylor_degree = None if polynomial else order + 1
    if not polynomial and not expansion_is_quiet(spec):
        warn_analysis(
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
        exact_manifold, reduced_raw = check_exact_manifold(spec, closed, k, y_sym, order, tolerance)
    series_for_p = PolynomialSeries(k=k, order=order, parts=raw.parts, reduced_parts=reduced_raw).to_sympy(
        y_sym, tolerance
    )
    p, leading = leading_term(series_for_p)  # raises ReducedDynamicsDegenerate
    q = lyapunov_q(spec, n - k)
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
    check_stability(analysis, order)
    return analysis, data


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
        raise InvalidTypeError(f"analyze needs a PlantSpec, got {type(spec).__name__}")
    order = spec.manifold_order if order is None else order
    order = integer(order, "manifold order", minimum=2, maximum=MAX_MANIFOLD_ORDER, error=PlantError)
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


__getattr__ = module_getattr(__name__)  # the names that moved away warn and resolve (etc_gym.moved.MOVED)
