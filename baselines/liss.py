"""The constants of the paper's LISS analysis, estimated from the plant's equations.

The proofs of Propositions ``main_result`` to ``third_new_proposition`` rest on bounds that hold
in a neighbourhood ``S_1`` of the origin:

* ``|N_i(y, w, e)| <= k_i (|w| + |e|)`` (eq. ``notice_difference``; in ``(y; v)`` coordinates
  ``|N_i| <= k_i (|y| + |v| + |e|)``, eq. ``newki``), with ``N_1``, ``N_2`` the perturbations of
  eq. ``final``;
* ``|g_1(y)| <= k_5 |y|^p`` and ``y' g_1(y) <= -k_6 |y|^(p+1)`` for the reduced dynamics
  (Assumption ``second_assumption``);
* ``|Dh(y)| <= k_8 |y|`` (proof of Proposition ``second_new_proposition``);
* ``|(y'; w')| <= L_1 |(y; w; e)|`` (proof of Proposition ``third_new_proposition``).

:func:`estimate_liss_constants` evaluates the plant's exact perturbations on random samples of
the region ``{|y| <= y_max, |w| <= w_max}`` and returns the largest (smallest, for ``k_6``) ratios
seen.  These are *sampled estimates* of the suprema (lower bounds of them, converging as the
sample grows), which is what a practitioner following the paper can compute, not certificates.
From them come the class-K functions ``alpha_D``, ``beta_G`` of eq. ``LISS_Char`` (used by the
``trig_4`` rule), the set ``S_4`` of eq. ``final_ball`` (the dead zone of the ``v``-variant of
``sigma_sf``) and the inter-event bounds ``tau_1`` (eq. ``tau1_e``) and ``tau_3`` (eq. ``est2``).

The norms of ``w``, ``v`` and ``e`` are sampled log-uniformly down to ``1e-3`` of the region: with
an approximate manifold ``h^a`` the perturbations do not vanish at ``w = e = 0`` (``N_2(y, 0, 0)``
is the ``O(|y|^s)`` residual of the invariance equation, the extra term of eq. ``vdot_diff``), so
the ratios grow without bound as ``|w| + |e| -> 0`` and a floor is needed.  With the exact
manifold (Example 1) the estimates converge to the paper's constants.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant
from etc_gym.theory.bounds import tau1_bound, tau3_bound

__all__ = [
    "LissConstants",
    "default_radius",
    "estimate_liss_constants",
    "inter_event_bounds",
    "manifold_jacobian",
    "perturbations",
    "reduced_dynamics",
]


@dataclass(frozen=True)
class LissConstants:
    """Sampled estimates of the constants of eq. ``LISS_Char`` on one region.

    :param coordinates: ``"w"`` (eq. ``notice_difference``) or ``"v"`` (eq. ``newki``).
    :param y_max: the region's bound on ``|y|``.
    :param w_max: the region's bound on ``|w|`` (or ``|v|``).
    :param e_max: the largest ``|e|`` sampled.
    :param k1: bound of ``|N_1|``.
    :param k2: bound of ``|N_2|``.
    :param k5: ``|g_1(y)| <= k5 |y|^p``.
    :param k6: ``y' g_1(y) <= -k6 |y|^(p+1)`` (positive when Assumption 2 holds on the region).
    :param k8: ``|Dh(y)| <= k8 |y|``.
    :param lipschitz: ``L_1``: ``|(y'; w')| <= L_1 |(y; w; e)|``.
    :param k_v: bound of ``|dV_1/dy|`` (1 for ``V_1 = |y|``).
    :param p: exponent of the reduced dynamics.
    :param s_f: the constant ``s_f`` of eq. ``sigma_sf``.
    :param lambda_min_q: smallest eigenvalue of ``Q``.
    :param lambda_min_p: smallest eigenvalue of ``P``.
    :param lambda_max_p: largest eigenvalue of ``P``.
    :param norm_pbk1: ``||P B_2 K_1||``.
    :param samples: number of samples kept (inside the plant's domain).
    """

    coordinates: str
    y_max: float
    w_max: float
    e_max: float
    k1: float
    k2: float
    k5: float
    k6: float
    k8: float
    lipschitz: float
    k_v: float
    p: int
    s_f: float
    lambda_min_q: float
    lambda_min_p: float
    lambda_max_p: float
    norm_pbk1: float
    samples: int

    @property
    def radius(self) -> float:
        """Radius of the largest ball ``|(y; w)| < radius`` inside the region (``delta_yw``)."""
        return min(self.y_max, self.w_max)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @property
    def coupling(self) -> float:
        """``k_v k_1 + k_2 lambda_max(P) / sqrt(lambda_min(P))`` (in eqs. ``LISS_Char``, ``final_ball``)."""
        return self.k_v * self.k1 + self.k2 * self.lambda_max_p / math.sqrt(self.lambda_min_p)

    @property
    def alpha_w(self) -> float:
        """Coefficient of ``|w|`` in ``alpha_D``: ``(1 - s_f) lambda_min(Q) / (2 sqrt(lambda_max(P)))``."""
        return (1.0 - self.s_f) * self.lambda_min_q / (2.0 * math.sqrt(self.lambda_max_p))

    @property
    def beta_gain(self) -> float:
        """``beta_G(r) = beta_gain r`` (eq. ``LISS_Char``)."""
        return self.coupling + self.norm_pbk1 / math.sqrt(self.lambda_min_p)

    def alpha_d(self, y_norm: np.ndarray, w_norm: np.ndarray) -> np.ndarray:
        """``alpha_D = alpha_4(|y|) + alpha_w |w|`` with ``alpha_4(|y|) = k_6 |y|^p`` (for ``V_1 = |y|``)."""
        return self.k6 * np.asarray(y_norm) ** self.p + self.alpha_w * np.asarray(w_norm)

    def beta_g(self, e_norm: np.ndarray) -> np.ndarray:
        """``beta_G(|e|) = beta_gain |e|``."""
        return self.beta_gain * np.asarray(e_norm)

    def gamma_nonpositive(self) -> bool:
        """True when ``gamma(|w|) <= 0`` in eq. ``LISS_Char`` (eq. ``condition_2`` for ``"v"``)."""
        return self.coupling <= self.s_f * self.lambda_min_q / (2.0 * math.sqrt(self.lambda_max_p))

    def s4_radius(self, s_y: float = 0.5) -> float:
        """Radius of ``S_4 = {|y| : coupling |y| - s_y k_6 |y|^p >= 0}`` (eq. ``final_ball``)."""
        if not 0.0 < s_y < 1.0:
            raise InvalidInputError(f"s_y must lie in (0, 1), got {s_y}")
        if self.p <= 1:
            return 0.0
        return float((self.coupling / (s_y * self.k6)) ** (1.0 / (self.p - 1)))


def default_radius(plant: Plant) -> float:
    """Radius of the region the reference experiments visit: ``max |(y; w)|`` over the reference set."""
    x0 = plant.initial_set("reference")
    y, w = plant.to_yw(x0)
    return float(np.max(np.sqrt(np.sum(y**2, axis=-1) + np.sum(w**2, axis=-1))))


def manifold_jacobian(plant: Plant, y: np.ndarray, order: int | None | str = "default") -> np.ndarray:
    """``Dh(y)`` of the chosen manifold; shape ``(..., n - k, k)`` (see :meth:`Plant.manifold_jacobian`)."""
    return plant.manifold_jacobian(y, order)


def reduced_dynamics(plant: Plant, y: np.ndarray, order: int | None | str = "default") -> np.ndarray:
    """``g_1(y) = y'`` on the manifold ``v = h(y)`` under the continuous controller, ``(..., k)``."""
    x = plant.from_yv(y, plant.manifold(y, order))
    ydot, _ = plant.to_yv(plant.vector_field(x, plant.control(x)))
    return ydot


def perturbations(
    plant: Plant,
    y: np.ndarray,
    s: np.ndarray,
    e_y: np.ndarray,
    e_v: np.ndarray,
    order: int | None | str = "default",
    coordinates: str = "w",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(N_1, N_2, y', s')`` of eq. ``final`` (``s = w``) or eq. ``with_error`` (``s = v``).

    ``y' = g_1(y) + N_1`` and ``s' = A_K s + B2 K1 e + N_2`` with ``e = (e_y; e_v)``; everything
    is evaluated through the plant's own vector field.
    """
    if coordinates not in ("w", "v"):
        raise InvalidInputError(f"coordinates must be 'w' or 'v', got {coordinates!r}")
    a = plant.analysis
    h = plant.manifold(y, order)
    v = s + h if coordinates == "w" else s
    x = plant.from_yv(y, v)
    x_held = plant.from_yv(y + e_y, v + e_v)
    ydot, vdot = plant.to_yv(plant.vector_field(x, plant.control(x_held)))
    if coordinates == "w":
        sdot = vdot - np.einsum("...ij,...j->...i", manifold_jacobian(plant, y, order), ydot)
    else:
        sdot = vdot
    e = np.concatenate([e_y, e_v], axis=-1)
    n1 = ydot - reduced_dynamics(plant, y, order)
    n2 = sdot - s @ a.A_K.T - e @ a.B2K1.T
    return n1, n2, ydot, sdot


def _directions(rng: np.random.Generator, count: int, dim: int) -> np.ndarray:
    d = rng.normal(size=(count, dim))
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _log_uniform(rng: np.random.Generator, low: float, high: float, count: int) -> np.ndarray:
    return np.exp(rng.uniform(math.log(low), math.log(high), size=count))


def estimate_liss_constants(
    plant: Plant,
    radius: float | None = None,
    coordinates: str = "w",
    order: int | None | str = "default",
    s_f: float | None = None,
    samples: int = 20000,
    seed: int = 0,
    *,
    y_max: float | None = None,
    w_max: float | None = None,
    e_max: float | None = None,
) -> LissConstants:
    """Estimate the constants of eq. ``LISS_Char`` by sampling the plant on ``{|y| <= y_max, |w| <= w_max}``.

    :param plant: the numeric plant.
    :param radius: default for ``y_max`` and ``w_max`` (default :func:`default_radius`).
    :param coordinates: ``"w"`` (``(y; w)``, eq. ``notice_difference``) or ``"v"`` (``(y; v)``, eq. ``newki``).
    :param order: manifold used for ``w`` and ``g_1`` (see :meth:`Plant.manifold`).
    :param s_f: ``s_f`` (the plant's if None).
    :param samples: number of random samples (those outside the plant's domain are dropped).
    :param seed: seed of the sampler.
    :param y_max: bound on ``|y|`` (e.g. Example 1's ``S_1``: ``1/sqrt(6)``).
    :param w_max: bound on ``|w|`` (``|v|`` for ``coordinates="v"``).
    :param e_max: bound on ``|e|`` (default ``w_max``).
    :raises ValueError: for non-positive bounds, too few samples or unknown coordinates.
    """
    if coordinates not in ("w", "v"):
        raise InvalidInputError(f"coordinates must be 'w' or 'v', got {coordinates!r}")
    radius = default_radius(plant) if radius is None else float(radius)
    y_max = radius if y_max is None else float(y_max)
    w_max = radius if w_max is None else float(w_max)
    e_max = w_max if e_max is None else float(e_max)
    if not (y_max > 0 and w_max > 0 and e_max > 0) or samples < 10:
        raise InvalidInputError(
            f"need y_max > 0, w_max > 0, e_max > 0 and samples >= 10, got {y_max}, {w_max}, {e_max}, {samples}"
        )
    s_f = plant.task.s_f if s_f is None else float(s_f)
    rng = np.random.default_rng(seed)
    k, nv, p = plant.k, plant.n - plant.k, plant.reduced_exponent
    a = plant.analysis
    y = _directions(rng, samples, k) * rng.uniform(1e-3 * y_max, y_max, size=(samples, 1))
    s = _directions(rng, samples, nv) * _log_uniform(rng, 1e-3 * w_max, w_max, samples)[:, None]
    e = _directions(rng, samples, plant.n) * _log_uniform(rng, 1e-3 * e_max, e_max, samples)[:, None]
    h = plant.manifold(y, order)
    v = s + h if coordinates == "w" else s
    keep = (
        plant.in_domain(plant.from_yv(y, v))
        & plant.in_domain(plant.from_yv(y + e[:, :k], v + e[:, k:]))
        & plant.in_domain(plant.from_yv(y, h))
    )
    y, s, e = y[keep], s[keep], e[keep]
    n1, n2, ydot, sdot = perturbations(plant, y, s, e[:, :k], e[:, k:], order, coordinates)
    if coordinates == "w":
        denom = np.linalg.norm(s, axis=-1) + np.linalg.norm(e, axis=-1)
    else:
        denom = np.linalg.norm(y, axis=-1) + np.linalg.norm(s, axis=-1) + np.linalg.norm(e, axis=-1)
    k1 = float(np.max(np.linalg.norm(n1, axis=-1) / denom))
    k2 = float(np.max(np.linalg.norm(n2, axis=-1) / denom))
    full = np.linalg.norm(np.concatenate([y, s, e], axis=-1), axis=-1)
    lipschitz = float(np.max(np.linalg.norm(np.concatenate([ydot, sdot], axis=-1), axis=-1) / full))
    y_line = _directions(rng, 2000, k) * np.linspace(1e-3 * y_max, y_max, 2000)[:, None]
    y_line = y_line[plant.in_domain(plant.from_yv(y_line, plant.manifold(y_line, order)))]
    g_line = reduced_dynamics(plant, y_line, order)
    y_abs = np.linalg.norm(y_line, axis=-1)
    k6 = float(np.min(-np.einsum("bi,bi->b", y_line, g_line) / y_abs ** (p + 1)))
    k5 = float(np.max(np.linalg.norm(g_line, axis=-1) / y_abs**p))
    jac = manifold_jacobian(plant, y_line, order)
    k8 = float(np.max(np.linalg.norm(jac, axis=(-2, -1), ord=2) / y_abs))
    eig_p = np.linalg.eigvalsh(a.P)
    return LissConstants(
        coordinates=coordinates,
        y_max=y_max,
        w_max=w_max,
        e_max=e_max,
        k1=k1,
        k2=k2,
        k5=k5,
        k6=k6,
        k8=k8,
        lipschitz=lipschitz,
        k_v=1.0,
        p=p,
        s_f=s_f,
        lambda_min_q=float(np.linalg.eigvalsh(0.5 * (a.Q + a.Q.T)).min()),
        lambda_min_p=float(eig_p.min()),
        lambda_max_p=float(eig_p.max()),
        norm_pbk1=float(np.linalg.norm(a.P @ a.B2K1, 2)),
        samples=int(keep.sum()),
    )


def inter_event_bounds(
    plant: Plant, sigma: float, constants: LissConstants, delta_yw: float | None = None, r1: float | None = None
) -> dict[str, float]:
    """``tau_1`` (eq. ``tau1_e``) and, given the dead-zone radius ``r1``, ``tau_3`` (eq. ``est2``).

    ``a_1 .. a_4`` follow the proof of Proposition ``second_new_proposition`` with
    ``|A_c| = |A_K|`` and ``|B2 K11|`` from the plant, ``p`` from the reduced dynamics;
    ``delta_yw`` defaults to the region's inscribed radius.
    """
    delta_yw = constants.radius if delta_yw is None else delta_yw
    if sigma <= 0 or delta_yw <= 0:
        raise InvalidInputError(f"sigma and delta_yw must be positive, got {sigma}, {delta_yw}")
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
