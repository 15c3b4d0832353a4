"""Constants of the paper's LISS characterization, estimated numerically on a region of the plant.

The Tabuada-style rule (eq. ``trig_4``) needs the class-K functions ``alpha_D`` and ``beta_G`` of
eq. ``LISS_Char``, and the ``v``-variant of ``sigma_sf`` (Proposition ``second_corollary`` case 1)
needs the set ``S_4`` of eq. ``final_ball``.  Both are built from constants the paper defines
but only bounds (``k_1``, ``k_2`` of eqs. ``notice_difference`` / ``newki``, ``k_5``, ``k_6`` of
Assumption ``second_assumption``).  We estimate them by sampling the plant's own equations on
the ball ``|(y; w)| <= radius`` (or ``|(y; v)| <= radius``):

* ``N_1 = y' - g_1(y)`` and ``N_2 = w' - A_K w - B_2 K_1 e`` (eq. ``final``), with
  ``g_1(y) = y'`` on the manifold with no error, evaluated from the numeric vector field;
  ``k_i = max |N_i| / (|w| + |e|)`` (``(y; w)`` coordinates) or
  ``max |N_i| / (|y| + |v| + |e|)`` (``(y; v)`` coordinates, eq. ``newki``);
* ``k_6 = min(-y' g_1(y) / |y|^(p+1))`` and ``k_5 = max |g_1(y)| / |y|^p`` on ``0 < |y| <= radius``.

The samples use log-uniform norms for ``w``, ``v`` and ``e`` between ``1e-3 radius`` and
``radius``: with an approximate manifold ``N_i(y, 0, 0) = O(|y|^s)`` does not vanish, so the
ratios are unbounded as ``|w| + |e| -> 0`` and a floor is needed (documented in
``docs/paper_notes.md``).  The estimates are lower bounds of the true suprema (sampling), which
is what a practitioner following the paper can compute.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from etc_gym.plants.numeric import Plant

__all__ = ["LissConstants", "estimate_liss_constants", "default_radius"]


@dataclass(frozen=True)
class LissConstants:
    """The constants of eq. ``LISS_Char`` for one plant, region and coordinate choice.

    :param coordinates: ``"w"`` (eq. ``notice_difference``) or ``"v"`` (eq. ``newki``).
    :param radius: radius of the ball on which the constants were estimated.
    :param k1: bound of ``|N_1|``.
    :param k2: bound of ``|N_2|``.
    :param k5: ``|g_1(y)| <= k5 |y|^p``.
    :param k6: ``y' g_1(y) <= -k6 |y|^(p+1)``.
    :param k_v: bound of ``|dV_1/dy|`` (1 for ``V_1 = |y|``).
    :param p: exponent of the reduced dynamics.
    :param s_f: the constant ``s_f`` of eq. ``sigma_sf``.
    :param lambda_min_q: smallest eigenvalue of ``Q``.
    :param lambda_min_p: smallest eigenvalue of ``P``.
    :param lambda_max_p: largest eigenvalue of ``P``.
    :param norm_pbk1: ``||P B_2 K_1||``.
    """

    coordinates: str
    radius: float
    k1: float
    k2: float
    k5: float
    k6: float
    k_v: float
    p: int
    s_f: float
    lambda_min_q: float
    lambda_min_p: float
    lambda_max_p: float
    norm_pbk1: float

    @property
    def coupling(self) -> float:
        """``k_v k_1 + k_2 lambda_max(P) / sqrt(lambda_min(P))`` (appears in eqs. ``LISS_Char``, ``final_ball``)."""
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
            raise ValueError(f"s_y must lie in (0, 1), got {s_y}")
        if self.p <= 1:
            return 0.0
        return float((self.coupling / (s_y * self.k6)) ** (1.0 / (self.p - 1)))


def default_radius(plant: Plant) -> float:
    """Radius of the region the paper's experiments visit: ``max |(y; w)|`` over the paper's initial set."""
    x0 = np.asarray(plant.spec.initial_sets["paper"], dtype=float)
    y, w = plant.to_yw(x0)
    return float(np.max(np.sqrt(np.sum(y**2, axis=-1) + np.sum(w**2, axis=-1))))


def _random_directions(rng: np.random.Generator, count: int, dim: int) -> np.ndarray:
    d = rng.normal(size=(count, dim))
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _log_uniform(rng: np.random.Generator, low: float, high: float, count: int) -> np.ndarray:
    return np.exp(rng.uniform(math.log(low), math.log(high), size=count))


def _manifold_jacobian(plant: Plant, y: np.ndarray, order: int | None | str, step: float = 1e-6) -> np.ndarray:
    """``dh/dy`` by central differences, shape ``(B, n - k, k)``."""
    cols = []
    for j in range(y.shape[-1]):
        dy = np.zeros_like(y)
        dy[:, j] = step
        cols.append((plant.manifold(y + dy, order) - plant.manifold(y - dy, order)) / (2 * step))
    return np.stack(cols, axis=-1)


def reduced_dynamics(plant: Plant, y: np.ndarray, order: int | None | str = "default") -> np.ndarray:
    """``g_1(y) = y'`` on the manifold ``v = h(y)`` with the continuous controller, ``(B, k)``."""
    x = plant.from_yv(y, plant.manifold(y, order))
    ydot, _ = plant.to_yv(plant.vector_field(x, plant.control(x)))
    return ydot


def estimate_liss_constants(
    plant: Plant,
    radius: float | None = None,
    coordinates: str = "w",
    order: int | None | str = "default",
    s_f: float | None = None,
    samples: int = 20000,
    seed: int = 0,
) -> LissConstants:
    """Estimate the constants of eq. ``LISS_Char`` by sampling the plant on a ball.

    :param plant: the numeric plant.
    :param radius: ball radius (default :func:`default_radius`).
    :param coordinates: ``"w"`` (``(y; w)``, eq. ``notice_difference``) or ``"v"`` (``(y; v)``, eq. ``newki``).
    :param order: manifold used for ``w`` and ``g_1`` (see :meth:`Plant.manifold`).
    :param s_f: ``s_f`` (plant's if None).
    :param samples: number of random samples.
    :param seed: seed of the sampler.
    """
    if coordinates not in ("w", "v"):
        raise ValueError(f"coordinates must be 'w' or 'v', got {coordinates!r}")
    radius = default_radius(plant) if radius is None else float(radius)
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    s_f = plant.spec.s_f if s_f is None else float(s_f)
    rng = np.random.default_rng(seed)
    k, nv, p = plant.k, plant.n - plant.k, plant.reduced_exponent
    a = plant.analysis
    # y on the ball, w (or v) and e with log-uniform norms.
    y = _random_directions(rng, samples, k) * rng.uniform(1e-3 * radius, radius, size=(samples, 1))
    s_norm = _log_uniform(rng, 1e-3 * radius, radius, samples)[:, None]
    s = _random_directions(rng, samples, nv) * s_norm
    e_norm = _log_uniform(rng, 1e-3 * radius, radius, samples)[:, None]
    e = _random_directions(rng, samples, plant.n) * e_norm
    h = plant.manifold(y, order)
    v = s + h if coordinates == "w" else s
    x = plant.from_yv(y, v)
    x_held = plant.from_yv(y + e[:, :k], v + e[:, k:])
    keep = plant.in_domain(x) & plant.in_domain(x_held) & plant.in_domain(plant.from_yv(y, h))
    y, v, s, e, x, x_held, h = (arr[keep] for arr in (y, v, s, e, x, x_held, h))
    ydot, vdot = plant.to_yv(plant.vector_field(x, plant.control(x_held)))
    g1 = reduced_dynamics(plant, y, order)
    n1 = ydot - g1
    if coordinates == "w":
        wdot = vdot - np.einsum("bij,bj->bi", _manifold_jacobian(plant, y, order), ydot)
        n2 = wdot - s @ a.A_K.T - e @ a.B2K1.T
        denom = np.linalg.norm(s, axis=-1) + np.linalg.norm(e, axis=-1)
    else:
        n2 = vdot - v @ a.A_K.T - e @ a.B2K1.T
        denom = np.linalg.norm(y, axis=-1) + np.linalg.norm(v, axis=-1) + np.linalg.norm(e, axis=-1)
    k1 = float(np.max(np.linalg.norm(n1, axis=-1) / denom))
    k2 = float(np.max(np.linalg.norm(n2, axis=-1) / denom))
    y_line = _random_directions(rng, 2000, k) * np.linspace(1e-3 * radius, radius, 2000)[:, None]
    y_line = y_line[plant.in_domain(plant.from_yv(y_line, plant.manifold(y_line, order)))]
    g_line = reduced_dynamics(plant, y_line, order)
    y_abs = np.linalg.norm(y_line, axis=-1)
    k6 = float(np.min(-np.einsum("bi,bi->b", y_line, g_line) / y_abs ** (p + 1)))
    k5 = float(np.max(np.linalg.norm(g_line, axis=-1) / y_abs**p))
    eig_p = np.linalg.eigvalsh(a.P)
    return LissConstants(
        coordinates=coordinates,
        radius=radius,
        k1=k1,
        k2=k2,
        k5=k5,
        k6=k6,
        k_v=1.0,
        p=p,
        s_f=s_f,
        lambda_min_q=float(np.linalg.eigvalsh(0.5 * (a.Q + a.Q.T)).min()),
        lambda_min_p=float(eig_p.min()),
        lambda_max_p=float(eig_p.max()),
        norm_pbk1=float(np.linalg.norm(a.P @ a.B2K1, 2)),
    )
