"""Certified triggers: the greedy certified rule and dynamic triggering.

* :class:`~etc_gym.baselines.shield.Shield` wraps any trigger policy (the batched SB3 ``predict``)
  and forces an update at a check instant where holding the control would break the certificate

      ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``,   ``rho`` in ``[0, 1)``,

  predicted with the nominal model over one check period: ``V`` held / updated with the
  environment's own step (:func:`etc_gym.envs.step.hold_test`: the same RK4 substeps), ``V_cont``
  with the continuous controller's closed loop (``x' = f(x, K(x))``, ``K`` recomputed at every RK4
  stage) from the *current* state.  ``rho = 0`` asks only that ``V`` not grow.
* :class:`GreedyCertified` (rule ``"greedy_certified"``) is the shield around "never update":
  update only where holding would break the certificate.
* :class:`DynamicSigmaSF` (rule ``"dynamic_sigma_sf"``) is Girard's dynamic event triggering
  (IEEE TAC 2015) on the paper's threshold of eq. ``sigma_sf``.

``V = |y| + sqrt(w' P w)`` is the Lyapunov function of eq. ``lyap_prop2``.

**What the certificate guarantees, and what it does not.**

* Only at check instants: at every check instant where *some* action keeps the certificate for
  the nominal model, the shield's action keeps it.  Nothing is said about ``V`` between check
  instants.
* Only with the nominal model: the prediction integrates the plant's own equations with the
  environment's RK4 kernel; a plant that differs from its model (disturbances, parameter error,
  another integrator) is not covered.
* ``V`` is only a *local* Lyapunov function: far from the origin (the MIP's start, Example 2's
  ``P2`` set) ``V`` can grow under every action, even under continuous control.  There the
  breach is *unavoidable*; the shield counts such instants (``unavoidable``) and, by default,
  updates (the continuous controller's choice, ``on_unavoidable="update"``).
* The decisions are made on the observation (float32): the certificate is evaluated at the
  float32-rounded state.  :mod:`etc_gym.evaluation.certificate` measures it on the exact states.

These rules act at check instants only: they declare ``monitoring = "check_instants"``, which
continuous monitoring (:mod:`etc_gym.evaluation.continuous`) refuses.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etc_gym.baselines import shield  # the module, not its names: the old path certified.Shield warns
from etc_gym.baselines.registry import CHECK_INSTANTS, register_rule
from etc_gym.baselines.rules import NeverUpdate, SigmaSF, TriggeringRule
from etc_gym.checks import non_negative_number, positive_number
from etc_gym.envs import rollouts  # (as for shield: certified.ShieldError warns)
from etc_gym.envs.config import EnvConfig
from etc_gym.errors import InvalidTypeError
from etc_gym.moved import module_getattr
from etc_gym.plants.numeric import Plant

__all__ = ["DynamicSigmaSF", "GreedyCertified", "dynamic_gain"]


@register_rule
class GreedyCertified(shield.Shield):
    """The greedy certified rule: the shield around "never update" (update only where holding
    would break ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``); myopic, one check period ahead.

    :param plant: the plant; :param rho: in ``[0, 1)``; other parameters as :class:`Shield`.
    """

    name = "greedy_certified"

    def __init__(
        self,
        plant: Plant,
        rho: float = 0.0,
        config: EnvConfig | None = None,
        on_unavoidable: str = "update",
    ) -> None:
        if not isinstance(plant, Plant):
            raise rollouts.ShieldError(f"plant must be an etc_gym Plant, got {type(plant)!r}")
        super().__init__(NeverUpdate(plant), plant, rho=rho, config=config, on_unavoidable=on_unavoidable)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rule": self.name, "rho": self.rho}
        if self.on_unavoidable != "update":
            out["on_unavoidable"] = self.on_unavoidable
        return out


# -- dynamic event triggering (Girard 2015) on the threshold of eq. sigma_sf -----------------------
def dynamic_gain(plant: Plant) -> float:
    """``m_p2 = ||P B_2 K_11|| / sqrt(lmin(P))``, the gain of ``|e_v|`` in ``V'`` (proof of Proposition
    ``second_new_proposition``); exact where ``N_1, N_2`` do not depend on ``e_v`` (Examples 1, 2)."""
    a = plant.analysis
    b2k11 = np.asarray(a.B2K1, dtype=float)[:, plant.k :]
    p = np.asarray(a.P, dtype=float)
    return float(np.linalg.norm(p @ b2k11, 2) / math.sqrt(np.linalg.eigvalsh(p).min()))


@register_rule
class DynamicSigmaSF(TriggeringRule):
    """Dynamic triggering on eq. ``sigma_sf`` (Girard, IEEE TAC 2015).

    ``r = sigma S(x) - |e_v|`` with ``S = |w| + |y|^(p+1)``; an internal variable
    ``eta' = -lam eta + r``, ``eta(0) = eta0 >= 0``; hold while ``eta + theta r >= 0``, update when
    ``eta + theta r < 0``.  ``theta -> inf`` is the static rule ``sigma_sf``.

    **Certificate.**  From eq. ``comp_3``, for any error, ``V' <= -w_s - g r`` with
    ``g = m_p2 + kappa_e`` (``kappa_e``: the part of ``kappa`` from the ``e_v``-dependence of
    ``N_1, N_2``) and ``w_s >= 0`` under the paper's conditions on ``sigma`` (eqs. ``sigma_sf``,
    ``ensure``, ``ensure_2``).  Girard's lemma gives ``eta >= 0``, and for ``W = V + c eta``:
    ``W' <= -w_s - c lam eta + (c - g) r``.  With ``c = g`` this decreases for **every**
    ``lam > 0, theta > 0``; with ``c < g`` it needs ``c >= g / (1 + lam theta)``.  For Examples 1
    and 2 (input linear, ``K`` linear) ``kappa_e = 0``, so ``c = m_p2`` (:attr:`gain`:
    2 for Example 1, 5.546 for Example 2) and any ``lam, theta > 0`` work; with ``eta0 = 0``,
    ``V(t) <= W(t) <= V(0)`` keeps the paper's sub-level set.  For a plant with ``kappa_e > 0``
    (the MIP) the guarantee needs ``lam theta >= kappa_e / m_p2``, not checked here.  The static
    rule's ``tau_1`` remains a lower bound on inter-event times (``eta >= 0``).

    **At check instants** (what is implemented): ``eta_{k+1} = a eta_k + b r_k^+``,
    ``a = exp(-lam dt)``, ``b = (1 - a) / lam``, ``r_k^+`` after the decision at ``t_k``
    (``sigma S(x_k)`` after an update); update at ``t_k`` iff ``eta_k + theta r_k^- < 0``.  With
    ``theta >= theta_min = (exp(lam dt) - 1) / lam`` (about ``dt``) ``eta_k >= 0`` exactly; the
    decrease of ``W`` between check instants is the continuous one up to the ``O(dt^2)`` error of
    the left-point quadrature, checked numerically (tests).  As for the static rule, nothing is
    claimed outside the region where ``V`` is a Lyapunov function (Example 2's ``P2`` start).

    SB3 ``predict``; the recurrent ``state`` is a ``(B, 2)`` array ``(eta_k, r_k^+)``: pass it back
    (:func:`etc_gym.evaluation.evaluate` does).  ``state=None`` or ``episode_start`` True starts an
    episode (``eta = eta0``).

    :param plant: the plant; ``sigma``, ``manifold``, ``order``: as for ``sigma_sf``.
    :param lam: decay rate ``lambda > 0`` [1/s]; :param theta: ``theta > 0`` [s];
    :param eta0: ``eta(0) >= 0``; :param config: the environment's settings (its check period; the
        plant's task defaults where None).
    :raises ValueError: for non-positive ``lam`` / ``theta`` or negative ``eta0``.
    """

    name = "dynamic_sigma_sf"
    monitoring = CHECK_INSTANTS

    def __init__(
        self,
        plant: Plant,
        lam: float = 1.0,
        theta: float = 1.0,
        eta0: float = 0.0,
        sigma: float | str | None = None,
        manifold: str | None = None,
        order: int | None = None,
        config: EnvConfig | None = None,
    ) -> None:
        super().__init__(plant)
        self.lam, self.theta = positive_number(lam, "lam"), positive_number(theta, "theta")
        self.eta0 = non_negative_number(eta0, "eta0")
        self.static = SigmaSF(plant, sigma=sigma, manifold=manifold, order=order)
        self.sigma = self.static.sigma
        if config is not None and not isinstance(config, EnvConfig):
            raise InvalidTypeError(f"config must be an EnvConfig or None, got {type(config).__name__}")
        self.dt = float((EnvConfig() if config is None else config).resolved(plant).dt)  # type: ignore[arg-type]
        self.a = math.exp(-self.lam * self.dt)
        self.b = -math.expm1(-self.lam * self.dt) / self.lam
        self.gain = dynamic_gain(plant)

    @property
    def theta_min(self) -> float:
        """``(exp(lam dt) - 1) / lam``: for ``theta >= theta_min``, ``eta_k >= 0`` at every check instant."""
        return self.b / self.a

    def margin(self, x: np.ndarray, x_held: np.ndarray) -> np.ndarray:
        """``r = sigma S(x) - |e_v|``, ``(B,)``."""
        x = np.atleast_2d(x)
        return -self.static.trigger_function(x, x_held, np.zeros(x.shape[0]))

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        raise InvalidTypeError("the dynamic rule has an internal variable; call predict() with its state")

    def step(
        self, x: np.ndarray, x_held: np.ndarray, state: np.ndarray | None, episode_start: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions and the new ``(B, 2)`` state ``(eta_k, r_k^+)`` for states / held states ``(B, n)``."""
        x = np.atleast_2d(x)
        batch = x.shape[0]
        r_minus = self.margin(x, x_held)
        eta = np.full(batch, self.eta0)
        if state is not None:
            prev = np.asarray(state, dtype=float).reshape(batch, 2)
            integrated = self.a * prev[:, 0] + self.b * prev[:, 1]
            start = np.zeros(batch, bool) if episode_start is None else np.asarray(episode_start, bool).reshape(batch)
            eta = np.where(start, self.eta0, integrated)
        update = eta + self.theta * r_minus < 0
        r_plus = np.where(update, self.margin(x, x), r_minus)
        return update.astype(np.int64), np.stack([eta, r_plus], axis=1)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        decoded, single = self.decode_observation(observation)
        actions, new_state = self.step(decoded.state, decoded.held_state, state, episode_start)
        return (actions[0] if single else actions), new_state

    def describe(self) -> dict[str, Any]:
        return {"rule": self.name, "sigma": self.sigma, "lam": self.lam, "theta": self.theta, "eta0": self.eta0}


__getattr__ = module_getattr(__name__)  # the names that moved away warn and resolve (etc_gym.moved.MOVED)
