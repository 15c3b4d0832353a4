"""Checks of a plant's analysis: the paper's stability assumption, an exact center manifold, and a
stored analysis against its spec.
"""

from __future__ import annotations

import warnings

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.errors import InvalidInputError
from etc_gym.plants.errors import PlantError, ReducedDynamicsWarning
from etc_gym.plants.linear_split import linearize, lyapunov_q, split_center_stable
from etc_gym.plants.record import PlantAnalysis
from etc_gym.plants.spec import PlantSpec
from etc_gym.theory.center_manifold import CenterManifoldSeries, compose, jacobian_times
from etc_gym.theory.taylor import NotAnalyticError, TruncatedRing, taylor_polynomials

__all__ = [
    "quiet_expansion",
    "expansion_is_quiet",
    "leading_term",
    "warn_analysis",
    "check_exact_manifold",
    "check_stability",
    "verify_analysis",
]

_QUIET_EXPANSIONS: set[str] = set()
"""Fingerprints of the specs whose Taylor expansion is documented (the built-in plants): no warning."""


def quiet_expansion(spec: PlantSpec) -> None:
    """Issue no :class:`~etc_gym.plants.errors.NonPolynomialWarning` for ``spec`` at any order (a
    built-in plant, whose expansion is documented); user plants keep the warning."""
    _QUIET_EXPANSIONS.add(spec.fingerprint())


def expansion_is_quiet(spec: PlantSpec) -> bool:
    """Whether ``spec``'s Taylor expansion is documented (:func:`quiet_expansion`): no warning for it."""
    return spec.fingerprint() in _QUIET_EXPANSIONS


def leading_term(series: CenterManifoldSeries) -> tuple[int, np.ndarray]:
    """``p`` and the leading coefficients of the reduced dynamics of ``series`` (see :class:`PlantAnalysis`).

    :raises ReducedDynamicsDegenerate: the reduced dynamics vanish to the series' degree.
    """
    p = series.exponent
    y_sym = series.y
    leading = [float(sp.Poly(c, *y_sym).coeffs()[0]) if c != 0 else 0.0 for c in series.reduced_parts[p]]
    return p, np.array(leading, dtype=float)


def warn_analysis(message: str, category: type[Warning]) -> None:
    """Warn with ``category``, attributed to the code that asked for the analysis (``stacklevel=4``)."""
    warnings.warn(message, category, stacklevel=4)


def check_exact_manifold(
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


def check_stability(analysis: PlantAnalysis, order: int) -> None:
    """Warn (:class:`~etc_gym.plants.errors.ReducedDynamicsWarning`) where the paper's Assumption 2 does
    not hold: ``A1`` is not zero, or the leading term of the reduced dynamics does not make ``y = 0``
    asymptotically stable."""
    if not analysis.a1_is_zero:
        warn_analysis(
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
    warn_analysis(
        f"plant {analysis.spec_name!r}: the leading term of the reduced dynamics y' = {shown} (degree "
        f"{analysis.reduced_exponent}) does not make y = 0 asymptotically stable (Assumption 2 needs an odd p with "
        "y' g_p(y) < 0): the closed loop is not locally asymptotically stable and the paper's thresholds are "
        "not certified; change K12 or add a nonlinear term Kn(y) to the controller (section 'Choice of a "
        "controller')",
        ReducedDynamicsWarning,
    )


_LINEAR_PARTS = ("T", "A1", "A21", "A2", "B2", "K11", "K12", "A_K", "E", "M")


def _check_linear_parts(spec: PlantSpec, a: PlantAnalysis) -> None:
    """The linear algebra of ``a`` recomputed from ``spec`` (cheap: no series) and compared.

    A cache entry whose checksum was recomputed after an edit still has to agree with the
    equations it claims to come from: gains, split, ``E``, ``M``, ``K1``, ``Q``, the eigenvalues,
    the polynomial flag and the Taylor degree.

    :raises ValueError: naming the first quantity that differs.
    """
    a_lin, b_lin, k_lin = linearize(spec)
    parts = split_center_stable(a_lin, b_lin, k_lin, spec.name)
    n = len(spec.states)
    k = int(parts["k"])
    if a.k != k:
        raise InvalidInputError(f"it has k = {a.k} center coordinates, the equations give {k}")
    expected = {"A": a_lin, "B": b_lin, "K": k_lin, **{name: parts[name] for name in _LINEAR_PARTS}}
    expected.update(M_inv=np.linalg.inv(parts["M"]), K1=k_lin @ parts["M"], Q=lyapunov_q(spec, n - k))
    for name, value in expected.items():
        stored = np.asarray(getattr(a, name), dtype=float)
        scale = max(1.0, float(np.abs(value).max(initial=0.0)))
        if stored.shape != value.shape or not np.allclose(stored, value, rtol=1e-9, atol=1e-9 * scale):
            raise InvalidInputError(f"its {name} differs from the one the equations give")
    eig = np.sort_complex(np.asarray(a.closed_loop_eigenvalues, dtype=complex))
    if eig.shape != (n,) or not np.allclose(eig, np.sort_complex(parts["eigenvalues"]), rtol=1e-9, atol=1e-9):
        raise InvalidInputError("its closed-loop eigenvalues differ from those of the equations")
    polynomial = spec.is_polynomial
    taylor_degree = None if polynomial else a.series.order + 1
    if a.is_polynomial != polynomial or a.taylor_degree != taylor_degree:
        raise InvalidInputError("its polynomial flag or Taylor degree differs from the equations'")


def _check_leading_term(a: PlantAnalysis) -> None:
    """``p`` and the leading coefficients stored beside the series are the series' own.

    :raises ValueError: if they differ.
    """
    p, leading = leading_term(a.series)
    if a.reduced_exponent != p or not np.allclose(a.reduced_leading, leading, rtol=1e-9, atol=0.0):
        raise InvalidInputError(
            f"its reduced exponent p = {a.reduced_exponent} and leading term differ from its series'"
        )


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
        raise InvalidInputError("E does not solve eq. finde (A_K E - E A1 + A21 + B2 K12 = 0)")
    p_res = a.A_K.T @ a.P + a.P @ a.A_K + a.Q
    if np.abs(p_res).max() > 1e-8 * size * max(1.0, float(np.abs(a.P).max())):
        raise InvalidInputError("P does not solve the Lyapunov equation A_K' P + P A_K = -Q")
    if not np.allclose(a.P, a.P.T) or np.linalg.eigvalsh(0.5 * (a.P + a.P.T)).min() <= 0:
        raise InvalidInputError("P is not symmetric positive definite")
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
            raise InvalidInputError(
                f"the manifold does not satisfy the invariance equation (eq. partial) at |y| = {scale:g}"
            )
        mismatch = y_dot - np.array(reduced(*y), dtype=float).reshape(k)
        if np.linalg.norm(mismatch) > 0.1 * np.linalg.norm(y_dot) + 1e-14:
            raise InvalidInputError(f"the reduced dynamics do not match y' on the manifold at |y| = {scale:g}")
    _check_leading_term(a)
