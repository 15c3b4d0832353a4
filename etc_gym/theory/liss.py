"""The constants of the paper's LISS analysis, estimated from the plant's equations.

The proofs of Propositions ``second_new_proposition`` and ``third_new_proposition`` rest on
bounds that hold in a neighbourhood ``S_1`` of the origin:

* ``|N_i(y, w, e)| <= k_i (|w| + |e|)`` (eq. ``notice_difference``), with ``N_1``, ``N_2`` the
  perturbations of eq. ``final``;
* ``|g_1(y, h(y))| <= k_5 |y|^p`` for the reduced dynamics (Assumption 2);
* ``|Dh(y)| <= k_8 |y|``;
* ``|(y'; w')| <= L_1 |(y; w; e)|`` (proof of Proposition ``third_new_proposition``).

:func:`estimate_liss_constants` evaluates the exact perturbations of the plant on random samples
of a region and returns the largest ratios seen.  These are *sampled estimates* of the suprema
(lower bounds of them, converging as the sample grows), not certificates; the inter-event bounds
computed from them (:func:`inter_event_bounds`, eqs. ``tau1_e`` and ``est2``) are the paper's
formulas evaluated at those estimates.

With an approximate manifold ``h^a`` the perturbations do not vanish at ``w = e = 0``:
``N_2(y, 0, 0)`` is the residual ``O(|y|^s)`` of the invariance equation, so ``k_2`` grows without
bound as the region approaches ``w = 0`` (the paper's ``O(|y|^s)`` term of eq. ``vdot_diff``).  The
estimates are the paper's constants only where the exact manifold is used (Example 1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import sympy as sp

from etc_gym.plants.numeric import Plant
from etc_gym.theory.bounds import tau1_bound, tau3_bound

__all__ = ["LissConstants", "perturbations", "estimate_liss_constants", "inter_event_bounds"]


@dataclass(frozen=True)
class LissConstants:
    """Sampled estimates of the constants of the LISS analysis on a region.

    :param y_max: the region's bound on ``|y|``.
    :param w_max: the region's bound on ``|w|``.
    :param e_max: the largest ``|e|`` sampled.
    :param k1: ``sup |N_1| / (|w| + |e|)``.
    :param k2: ``sup |N_2| / (|w| + |e|)``.
    :param k5: ``sup |g_1(y, h(y))| / |y|^p``.
    :param k6: ``inf -y' g_1 / |y|^(p+1)`` (positive when Assumption 2 holds on the region).
    :param k8: ``sup |Dh(y)| / |y|``.
    :param lipschitz: ``L_1 = sup |(y'; w')| / |(y; w; e)|``.
    :param samples: number of random points used.
    """

    y_max: float
    w_max: float
    e_max: float
    k1: float
    k2: float
    k5: float
    k6: float
    k8: float
    lipschitz: float
    samples: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _manifold_jacobian(plant: Plant, order: int | None | str) -> Callable[[np.ndarray], np.ndarray]:
    """``Dh(y)`` as a batched function ``(..., k) -> (..., n-k, k)``."""
    analysis = plant.analysis
    if order == "default":
        order = None if analysis.exact_manifold is not None else plant.manifold_order
    expr = analysis.manifold(order)
    jac = expr.jacobian(sp.Matrix(analysis.y_symbols))
    compiled = sp.lambdify(analysis.y_symbols, jac.tolist(), modules="numpy")
    rows, cols = jac.shape

    def evaluate(y: np.ndarray) -> np.ndarray:
        out = compiled(*np.moveaxis(y, -1, 0))
        shape = y.shape[:-1]
        return np.stack(
            [
                np.stack([np.broadcast_to(np.asarray(out[i][j], float), shape) for j in range(cols)], -1)
                for i in range(rows)
            ],
            -2,
        )

    return evaluate


def perturbations(
    plant: Plant,
    y: np.ndarray,
    w: np.ndarray,
    e_y: np.ndarray,
    e_v: np.ndarray,
    order: int | None | str = "default",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(N_1, N_2, y', w')`` of eq. ``final`` at batched ``(y, w)`` with error ``e = (e_y; e_v)``.

    ``y' = g_red(y) + N_1`` and ``w' = A_K w + B2 K1 e + N_2`` where ``g_red(y) = F_y(y, h(y))``
    is the reduced dynamics; everything is evaluated through the plant's own vector field.
    """
    h = plant.manifold(y, order)
    x = plant.from_yv(y, w + h)
    x_held = plant.from_yv(y + e_y, w + h + e_v)
    u = plant.control(x_held)
    ydot, vdot = plant.to_yv(plant.vector_field(x, u))
    jac = _manifold_jacobian(plant, order)(y)
    wdot = vdot - np.einsum("...ij,...j->...i", jac, ydot)
    x_on = plant.from_yv(y, h)
    reduced, _ = plant.to_yv(plant.vector_field(x_on, plant.control(x_on)))
    a = plant.analysis
    e = np.concatenate([e_y, e_v], axis=-1)
    n1 = ydot - reduced
    n2 = wdot - w @ a.A_K.T - e @ a.B2K1.T
    return n1, n2, ydot, wdot


def estimate_liss_constants(
    plant: Plant,
    y_max: float,
    w_max: float,
    e_max: float | None = None,
    samples: int = 200_000,
    seed: int = 0,
    order: int | None | str = "default",
) -> LissConstants:
    """Sampled estimates of ``k_1, k_2, k_5, k_6, k_8, L_1`` on ``{|y| <= y_max, |w| <= w_max, |e| <= e_max}``.

    :param e_max: largest error sampled (default ``w_max``); half of the samples have ``e = 0``.
    :raises ValueError: for non-positive bounds or sample counts.
    """
    if y_max <= 0 or w_max <= 0 or samples < 10:
        raise ValueError(f"need y_max > 0, w_max > 0 and samples >= 10, got {y_max}, {w_max}, {samples}")
    e_max = w_max if e_max is None else e_max
    if e_max < 0:
        raise ValueError(f"e_max must be non-negative, got {e_max}")
    rng = np.random.default_rng(seed)
    k, n = plant.k, plant.n

    def ball(count: int, dim: int, radius: float) -> np.ndarray:
        direction = rng.normal(size=(count, dim))
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        return direction * radius * rng.uniform(0, 1, size=(count, 1)) ** (1 / dim)

    y = ball(samples, k, y_max)
    w = ball(samples, n - k, w_max)
    e = ball(samples, n, e_max)
    e[: samples // 2] = 0.0
    e_y, e_v = e[:, :k], e[:, k:]
    n1, n2, ydot, wdot = perturbations(plant, y, w, e_y, e_v, order)
    denom = np.linalg.norm(w, axis=-1) + np.linalg.norm(e, axis=-1)
    k1 = float(np.max(np.linalg.norm(n1, axis=-1) / denom))
    k2 = float(np.max(np.linalg.norm(n2, axis=-1) / denom))
    p = plant.reduced_exponent
    y_only = ball(samples, k, y_max)
    h = plant.manifold(y_only, order)
    x_on = plant.from_yv(y_only, h)
    g_red, _ = plant.to_yv(plant.vector_field(x_on, plant.control(x_on)))
    y_norm = np.linalg.norm(y_only, axis=-1)
    k5 = float(np.max(np.linalg.norm(g_red, axis=-1) / y_norm**p))
    k6 = float(np.min(-np.einsum("bi,bi->b", y_only, g_red) / y_norm ** (p + 1)))
    jac = _manifold_jacobian(plant, order)(y_only)
    k8 = float(np.max(np.linalg.norm(jac, axis=(-2, -1), ord=2) / y_norm))
    full = np.linalg.norm(np.concatenate([y, w, e], axis=-1), axis=-1)
    lipschitz = float(np.max(np.linalg.norm(np.concatenate([ydot, wdot], axis=-1), axis=-1) / full))
    return LissConstants(
        y_max=y_max, w_max=w_max, e_max=e_max, k1=k1, k2=k2, k5=k5, k6=k6, k8=k8, lipschitz=lipschitz, samples=samples
    )


def inter_event_bounds(
    plant: Plant, sigma: float, constants: LissConstants, delta_yw: float, r1: float | None = None
) -> dict[str, float]:
    """``tau_1`` (eq. ``tau1_e``) and, given the dead-zone radius ``r1``, ``tau_3`` (eq. ``est2``).

    ``a_1 .. a_4`` follow the proof of Proposition ``second_new_proposition`` with
    ``|A_c| = |A_K|`` and ``|B2 K11|`` from the plant, ``p`` from the reduced dynamics.
    """
    if sigma <= 0 or delta_yw <= 0:
        raise ValueError(f"sigma and delta_yw must be positive, got {sigma}, {delta_yw}")
    a = plant.analysis
    p = plant.reduced_exponent
    norm_ac = float(np.linalg.norm(a.A_K, 2))
    norm_bk = float(np.linalg.norm(a.B2 @ a.K11, 2))
    c = constants
    a1 = max(norm_ac + c.k2 + c.k8 * c.k1 * delta_yw, c.k8 * c.k5)
    a2 = norm_bk + c.k2 + delta_yw * c.k1 * c.k8
    a3 = max(norm_ac + c.k2 + (p + 1) * delta_yw**p * c.k1, delta_yw ** (p - 1) * c.k5)
    a4 = norm_bk + c.k2 + (p + 1) * delta_yw**p * c.k1
    out = {"a1": a1, "a2": a2, "a3": a3, "a4": a4, "tau1": tau1_bound(sigma, a1, a2, a3, a4)}
    if r1 is not None:
        out["tau3"] = tau3_bound(sigma, r1, delta_yw, c.lipschitz, p)
    return out
