"""Linear-algebra pieces of the paper's analysis: ``E`` (eq. ``finde``), ``P`` (Lyapunov), the
admissible thresholds (eqs. ``trig_4_simple`` and ``sigma_sf``) and the inter-event lower bounds
(eqs. ``tau1_e`` and ``est2``).  Everything is computed with scipy from the plant's matrices.
"""

from __future__ import annotations

import math

import numpy as np

from etc_gym._lazy import scipy_linalg as linalg
from etc_gym.errors import InvalidInputError

__all__ = [
    "solve_finde",
    "solve_lyapunov",
    "sigma_bound_trig_4_simple",
    "sigma_bound_sigma_sf",
    "tau1_bound",
    "tau3_bound",
]


def solve_finde(a_k: np.ndarray, a1: np.ndarray, b2_k12: np.ndarray) -> np.ndarray:
    """Solve ``A_K E - E A1 + B2 K12 = 0`` (eq. ``finde``) for ``E``.

    Unique because no eigenvalue of ``A_K`` plus an eigenvalue of ``A1`` is zero.
    """
    # scipy solves a X + X b = q
    return linalg.solve_sylvester(np.asarray(a_k, float), -np.asarray(a1, float), -np.asarray(b2_k12, float))


def solve_lyapunov(a_k: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Solve ``A_K^T P + P A_K = -Q`` for the symmetric positive definite ``P``."""
    p = linalg.solve_continuous_lyapunov(np.asarray(a_k, float).T, -np.asarray(q, float))
    p = 0.5 * (p + p.T)
    if np.min(np.linalg.eigvalsh(p)) <= 0:
        raise InvalidInputError("Lyapunov solution is not positive definite: A_K is not Hurwitz")
    return p


def _common_factor(p: np.ndarray, q: np.ndarray, b2_k1: np.ndarray) -> float:
    eig_p = np.linalg.eigvalsh(p)
    eig_q = np.linalg.eigvalsh(0.5 * (q + q.T))
    norm_pbk = np.linalg.norm(p @ b2_k1, 2)
    return float(eig_q.min() / norm_pbk * math.sqrt(eig_p.min() / eig_p.max()))


def sigma_bound_trig_4_simple(p: np.ndarray, q: np.ndarray, b2_k1: np.ndarray) -> float:
    """Largest ``sigma`` of eq. ``trig_4_simple``: ``lambda_min(Q) / (4 ||P B K1||) sqrt(lmin(P)/lmax(P))``."""
    return _common_factor(p, q, b2_k1) / 4.0


def sigma_bound_sigma_sf(p: np.ndarray, q: np.ndarray, b2_k1: np.ndarray, s_f: float) -> float:
    """Largest ``sigma`` of eq. ``sigma_sf``: ``(1 - s_f) lmin(Q) / (2 ||P B K1||) sqrt(lmin(P)/lmax(P))``."""
    if not 0.0 < s_f < 1.0:
        raise InvalidInputError(f"s_f must lie in (0, 1), got {s_f}")
    return (1.0 - s_f) * _common_factor(p, q, b2_k1) / 2.0


def tau1_bound(sigma: float, a1: float, a2: float, a3: float, a4: float) -> float:
    """Time for ``phi' = a1 + (a2 + a3) phi + a4 phi^2``, ``phi(0) = 0``, to reach ``sigma`` (eq. ``tau1_e``).

    The paper's closed form (with ``b = sqrt(4 a1 a4 - (a2 + a3)^2)``) needs ``b`` real; the
    integral ``int_0^sigma dphi / (a1 + (a2 + a3) phi + a4 phi^2)`` is the same number and is valid
    in every case, so we evaluate that.
    """
    if sigma <= 0:
        raise InvalidInputError(f"sigma must be positive, got {sigma}")
    from scipy import integrate  # lazy: keeps environment creation fast

    value, _ = integrate.quad(lambda phi: 1.0 / (a1 + (a2 + a3) * phi + a4 * phi * phi), 0.0, sigma)
    return float(value)


def tau3_bound(sigma: float, r1: float, delta_yw: float, lipschitz: float, p: int) -> float:
    """Lower bound ``tau3 = ln(1 + sigma_l L1 / delta) / L1`` of eq. ``est2``.

    ``sigma_l = sigma (r1 + r1^(p+1))`` and ``delta = L1 delta_yw``.
    """
    sigma_l = sigma * (r1 + r1 ** (p + 1))
    delta = lipschitz * delta_yw
    return float(math.log1p(sigma_l * lipschitz / delta) / lipschitz)
