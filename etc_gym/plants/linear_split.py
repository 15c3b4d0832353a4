"""The linear steps of a plant's analysis: the linearization, the split into center and stable
parts, ``P`` from the Lyapunov equation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from etc_gym._lazy import scipy_linalg as linalg
from etc_gym.plants.errors import NoCenterManifoldError, NotHurwitzError, PlantError, UncontrollableError
from etc_gym.plants.spec import PlantSpec
from etc_gym.theory.taylor import Coefficient, NotAnalyticError, TruncatedRing, taylor_polynomials, to_coefficient

__all__ = ["coefficient_matrix", "linearize", "split_center_stable", "lyapunov_q"]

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


def coefficient_matrix(array: np.ndarray) -> list[list[Coefficient]]:
    """A float matrix (a 1-D array as one row) as rows of Taylor coefficients."""
    return [[to_coefficient(float(v)) for v in row] for row in np.atleast_2d(array)]


def linearize(spec: PlantSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def split_center_stable(a: np.ndarray, b: np.ndarray, k_gain: np.ndarray, name: str) -> dict[str, Any]:
    """The split ``x = T (y; z)`` of the closed loop ``A + B K`` into center and stable parts (eq.
    ``nocenter``), with ``E`` of eq. ``finde`` and ``M``.

    :returns: ``k``, ``eigenvalues`` and the matrices ``T, A1, A21, A2, B2, K11, K12, A_K, E, M``.
    :raises NoCenterManifoldError: no closed-loop eigenvalue on the imaginary axis, or all of them.
    :raises NotHurwitzError: an eigenvalue off the axis with a non-negative real part.
    :raises UncontrollableError: center modes driven by ``u``, or ``(A2, B2)`` not controllable.
    """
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


def lyapunov_q(spec: PlantSpec, stable: int) -> np.ndarray:
    """``Q`` of the Lyapunov equation for a stable part of dimension ``stable`` (identity unless the spec sets it)."""
    q = np.eye(stable) if spec.lyapunov_q is None else np.array(spec.lyapunov_q, dtype=float)
    if q.shape != (stable, stable):
        raise PlantError(
            f"plant {spec.name!r}: lyapunov_q must be ({stable}, {stable}) (the stable part has dimension {stable}), "
            f"got {q.shape}"
        )
    return q
