"""The paper's triggering rules as SB3-style policies.

Every rule is a :class:`TriggeringRule`: it acts on observations alone (decoded with the shared
:class:`~etc_gym.envs.observation.ObservationCodec`), through the Stable-Baselines3 signature
``predict(observation, state=None, episode_start=None, deterministic=True) -> (actions, state)``,
for one observation (shape ``(d,)``, returns an array of shape ``()``) or a batch (``(B, d)``,
returns ``(B,)``).  Action 1 means "update the control now".

Each rule also exposes its *triggering function* on physical quantities,
``trigger_function(x, x_held, time_since_update) -> (B,)``: an event is due when it is
``>= 0``.  :meth:`TriggeringRule.predict` applies it at the check instant.  Each rule declares
how it is monitored continuously (:attr:`TriggeringRule.monitoring`): ``"event"`` (the zero
crossings of the triggering function, found by :mod:`etc_gym.evaluation.continuous`),
``"periodic"`` (every :attr:`TimeTriggered.period` seconds), ``"continuous"`` (the continuous
controller) or ``"never"``.

Each rule class here registers itself (:func:`~etc_gym.baselines.registry.register_rule`) under
its :attr:`~TriggeringRule.name`.  A :class:`ThresholdRule` writes its condition once, as
:meth:`~ThresholdRule.error_term`, :meth:`~ThresholdRule.threshold_term` and
:meth:`~ThresholdRule.dead_zone_term` of the norms of
:class:`~etc_gym.baselines.quantities.Quantities`: :meth:`TriggeringRule.predict` evaluates them
on arrays and :mod:`etc_gym.evaluation.fast_events` compiles the same methods to float code.  Its
admissible threshold is :meth:`~ThresholdRule.sigma_bound` (``sigma="bound"``).

Errors follow the paper (section "Event-based control and measurement errors"):
``e_y = y(t_i) - y(t)``, ``e_v = v(t_i) - v(t)``, ``e = (e_y; e_v)``, all in the ``(y; v)``
coordinates ``(y; v) = M^{-1} x`` of :meth:`Plant.to_yv`.

Manifold knowledge (``manifold=``): ``"exact"`` (``w = v - h(y)`` with the known manifold; an
error for plants without one), ``"approximate"`` (``w^a = v - h^a(y)`` with ``h^a`` of order
``order``), ``"v"`` (no manifold: ``v`` in place of ``w``), or ``None`` (exact where known, else
the plant's default order).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from etc_gym.baselines.liss import LissConstants, default_radius, estimate_liss_constants
from etc_gym.baselines.quantities import Quantities
from etc_gym.baselines.registry import register_rule
from etc_gym.checks import integer, non_negative_number, positive_number, real_number
from etc_gym.envs.observation import DecodedObservation, ObservationCodec, finite_observations
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant

__all__ = [
    "TriggeringRule",
    "ThresholdRule",
    "Trig4Simple",
    "SigmaSF",
    "RemarkProp3",
    "Imp2",
    "Trig4",
    "TimeTriggered",
    "AlwaysUpdate",
    "NeverUpdate",
    "MANIFOLD_CHOICES",
]

MANIFOLD_CHOICES = ("exact", "approximate", "v")


def _check_sigma(plant: Plant, sigma: float | str | None, bound: Callable[[], float]) -> float:
    if sigma is None:
        return float(plant.reference_sigma)
    if isinstance(sigma, str):
        if sigma != "bound":
            raise InvalidInputError(f"sigma must be a positive number, None (paper's value) or 'bound', got {sigma!r}")
        return float(bound())
    return positive_number(sigma, "sigma", alternatives="None (paper's value) or 'bound'")


class TriggeringRule:
    """Base class: an analytic trigger acting on observations of one plant.

    :param plant: the numeric plant the observations come from.
    """

    name = "rule"
    #: How continuous monitoring runs the rule: "event", "periodic", "continuous" or "never".
    monitoring = "event"

    def __init__(self, plant: Plant) -> None:
        if not isinstance(plant, Plant):
            raise InvalidTypeError(
                f"plant must be an etc_gym Plant (e.g. etc_gym.plants.get_plant(name)), got {type(plant)!r}"
            )
        self.plant = plant
        # horizon/dt only bound the observation space; decoding does not use them.
        self.codec = ObservationCodec(plant, horizon=1.0, dt=1.0)
        # (y; v) = M^{-1} x directly: continuous monitoring calls the rule on one state at a
        # time, where a bare matrix product is much cheaper than the batched plant helpers.
        self._m_inv_t = np.ascontiguousarray(plant.analysis.M_inv.T)
        self._k = plant.k

    def _to_yv(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = x @ self._m_inv_t
        return s[..., : self._k], s[..., self._k :]

    # -- physical interface ------------------------------------------------------------------
    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        """Triggering function, ``(B,)``: an event is due where it is ``>= 0``.

        :param x: current states ``x(t)``, ``(B, n)``.
        :param x_held: states at the last update ``x(t_i)``, ``(B, n)``.
        :param time_since_update: ``t - t_i``, ``(B,)``.
        """
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """Name and parameters (for tables and JSON)."""
        return {"rule": self.name}

    # -- SB3 interface --------------------------------------------------------------------------
    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Actions for one observation ``(d,)`` (returns shape ``()``) or a batch ``(B, d)`` (returns ``(B,)``).

        :raises ValueError: if the observation does not have shape ``(d,)`` or ``(B, d)`` with
            the plant's ``d = 2 n + 4``, or is not finite (NaN, infinite, ``None``).  An empty batch
            ``(0, d)`` gives an empty array of actions.
        """
        decoded, single = self.decode_observation(observation)
        g = self.trigger_function(decoded.state, decoded.held_state, decoded.time_since_update)
        actions = (g >= 0).astype(np.int64)
        return (actions[0] if single else actions), state

    def decode_observation(self, observation: np.ndarray) -> tuple[DecodedObservation, bool]:
        """The physical content of one observation ``(d,)`` or a batch ``(B, d)`` (as a batch), and
        whether it was a single one.

        :raises ValueError: if the observation does not have shape ``(d,)`` or ``(B, d)``, or holds
            a NaN, an infinity or ``None`` (:func:`etc_gym.envs.observation.finite_observations`).
        """
        obs = np.asarray(observation)
        d = self.codec.dim
        if obs.ndim not in (1, 2) or obs.shape[-1] != d:
            raise InvalidInputError(
                f"{self.name}: observation for plant {self.plant.name!r} must have shape ({d},) or (B, {d}), "
                f"got {obs.shape}"
            )
        batch = finite_observations(obs.reshape(-1, d), f"{self.name} for plant {self.plant.name!r}")
        return self.codec.decode(batch), obs.ndim == 1

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.describe().items() if k != "rule")
        return f"{type(self).__name__}({self.plant.name!r}, {params})"


class ThresholdRule(TriggeringRule):
    """A relative-threshold rule: event when ``error_measure >= threshold`` (and outside any dead zone).

    Subclasses define :meth:`error_measure` and :meth:`threshold` (``sigma`` times the scale).

    :param plant: the numeric plant.
    :param sigma: threshold parameter (None: the paper's value for the plant; ``"bound"``: the
        admissible bound of the rule's proposition).
    :param manifold: manifold knowledge, one of :data:`MANIFOLD_CHOICES` or None.
    :param order: order of ``h^a`` for ``manifold="approximate"`` (plant default if None), ``>= 2``.
    """

    w_norm_in_threshold = True

    def __init__(
        self,
        plant: Plant,
        sigma: float | str | None = None,
        manifold: str | None = None,
        order: int | None = None,
    ) -> None:
        super().__init__(plant)
        if manifold is None:
            manifold = "exact" if plant.analysis.has_exact_manifold else "approximate"
        if manifold not in MANIFOLD_CHOICES:
            raise InvalidInputError(f"manifold must be one of {MANIFOLD_CHOICES} or None, got {manifold!r}")
        if manifold == "exact" and not plant.analysis.has_exact_manifold:
            raise InvalidInputError(
                f"plant {plant.name!r} has no known exact center manifold; use manifold='approximate' "
                f"(with order=...) or manifold='v'"
            )
        if order is not None:
            if manifold != "approximate":
                raise InvalidInputError(f"order is only used with manifold='approximate', got manifold={manifold!r}")
            integer(order, "order (of h^a)", minimum=2)
        if manifold == "approximate" and order is None:
            order = plant.manifold_order
        self.manifold_knowledge = manifold
        self.order = None if order is None else int(order)
        self.p = plant.reduced_exponent
        self.sigma = _check_sigma(plant, sigma, self.sigma_bound)

    def sigma_bound(self) -> float:
        """The admissible ``sigma`` of the rule's proposition (``sigma="bound"``): here eq.
        ``sigma_sf``'s with the task's ``s_f``; a rule with another bound overrides this.

        :raises ValueError: where the rule has no computed bound.
        """
        return self.plant.sigma_bound_sigma_sf

    # -- coordinates -------------------------------------------------------------------------
    def _yw(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(y, w)`` with the rule's manifold knowledge (``w = v`` for ``manifold="v"``)."""
        y, v = self._to_yv(x)
        if self.manifold_knowledge == "v":
            return y, v
        return y, v - self.plant.manifold(y, None if self.manifold_knowledge == "exact" else self.order)

    def _errors(self, x: np.ndarray, x_held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(e_y, e_v)`` in the ``(y; v)`` coordinates."""
        e_y, e_v = self._to_yv(x_held - x)
        return e_y, e_v

    # -- the triggering condition, written once (see Quantities) ---------------------------------
    #: Whether :mod:`etc_gym.evaluation.fast_events` compiles the terms below (False for terms that
    #: call arbitrary Python functions, such as user-given class-K functions).
    compiles: bool = True

    def error_term(self, q: Quantities) -> Any:
        """The error norm the rule compares, from the quantities ``q``."""
        raise NotImplementedError

    def threshold_term(self, q: Quantities) -> Any:
        """``sigma`` times the threshold scale, from the quantities ``q`` (no error terms)."""
        raise NotImplementedError

    def dead_zone_term(self, q: Quantities) -> Any:
        """Positive outside the dead zone (events allowed), negative inside, from ``q`` (no error
        terms); None when there is none."""
        return None

    def error_measure(self, x: np.ndarray, x_held: np.ndarray) -> np.ndarray:
        """The error norm the rule compares, ``(B,)`` (:meth:`error_term`)."""
        return self.error_term(Quantities(self._yw, self._errors, np.atleast_2d(x), np.atleast_2d(x_held)))

    def threshold(self, x: np.ndarray) -> np.ndarray:
        """``sigma`` times the threshold scale, ``(B,)`` (:meth:`threshold_term`)."""
        return self.threshold_term(Quantities(self._yw, self._errors, np.atleast_2d(x)))

    def dead_zone_margin(self, x: np.ndarray) -> np.ndarray | None:
        """:meth:`dead_zone_term` of states ``x``, ``(B,)``, or None."""
        return self.dead_zone_term(Quantities(self._yw, self._errors, np.atleast_2d(x)))

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        x_held = np.atleast_2d(np.asarray(x_held, dtype=float))
        q = Quantities(self._yw, self._errors, x, x_held, time_since_update)
        g = self.error_term(q) - self.threshold_term(q)
        margin = self.dead_zone_term(q)
        if margin is not None:
            g = np.minimum(g, margin)
        return g

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rule": self.name, "sigma": self.sigma, "manifold": self.manifold_knowledge}
        if self.order is not None:
            out["order"] = self.order
        return out


@register_rule
class Trig4Simple(ThresholdRule):
    """``|e| >= sigma |(y; w)|`` (eq. ``trig_4_simple``, Proposition ``first_new_proposition``).

    With ``manifold="v"`` or ``"approximate"`` the threshold is Proposition ``first_corollary``'s
    ``sigma (|y| + |v|)`` / ``sigma (|y| + |w^a|)``.  ``sigma="bound"`` gives the bound of eq.
    ``trig_4_simple`` for the exact manifold and that of eq. ``sigma_sf`` otherwise (as
    Proposition ``first_corollary`` states).
    """

    name = "trig_4_simple"

    def sigma_bound(self) -> float:
        if self.manifold_knowledge == "exact":
            return self.plant.sigma_bound_trig_4_simple
        return self.plant.sigma_bound_sigma_sf

    def error_term(self, q: Quantities) -> Any:
        return q.e

    def threshold_term(self, q: Quantities) -> Any:
        if self.manifold_knowledge == "exact":
            return self.sigma * q.hypot(q.y, q.w)
        return self.sigma * (q.y + q.w)


@register_rule
class SigmaSF(ThresholdRule):
    """``|e_v| >= sigma (|w| + |y|^(p+1))`` (eq. ``sigma_sf``, Propositions ``second_new_proposition``
    and ``second_corollary``).

    With ``manifold="v"`` (``second_corollary`` case 1) the rule is ``|e_v| >= sigma (|v| + |y|^(p+1))``
    with no triggering inside the dead zone ``S_4 = {|y| <= r_4}`` (eq. ``final_ball``).

    :param dead_zone_radius: ``r_4`` for ``manifold="v"``; None computes it from the paper's
        definitions with constants estimated on the plant (:func:`etc_gym.baselines.liss.estimate_liss_constants`
        in ``(y; v)`` coordinates, ``s_y``).
    :param s_y: the constant ``s_y`` of eq. ``final_ball`` (0.5, as the paper's Example 1).
    """

    name = "sigma_sf"

    def __init__(
        self,
        plant: Plant,
        sigma: float | str | None = None,
        manifold: str | None = None,
        order: int | None = None,
        dead_zone_radius: float | None = None,
        s_y: float = 0.5,
    ) -> None:
        super().__init__(plant, sigma, manifold, order)
        self.exponent = self._exponent()
        self.dead_zone_radius: float | None = None
        self.liss: LissConstants | None = None
        if self.manifold_knowledge == "v":
            if dead_zone_radius is None:
                self.liss = estimate_liss_constants(plant, coordinates="v", order="default")
                radius = self.liss.s4_radius(s_y)
                if radius >= self.liss.radius:
                    warnings.warn(
                        f"{plant.name}: the dead zone S_4 (|y| <= {radius:.4g}) is not inside S_3 (|(y; v)| < "
                        f"{self.liss.radius:.4g}), the hypothesis of Proposition second_corollary case 1 fails; "
                        "pass dead_zone_radius= to choose one",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                dead_zone_radius = radius
            self.dead_zone_radius = non_negative_number(dead_zone_radius, "dead_zone_radius")
        elif dead_zone_radius is not None:
            raise InvalidInputError("dead_zone_radius is only used with manifold='v'")

    def _exponent(self) -> float:
        return self.p + 1

    def error_term(self, q: Quantities) -> Any:
        return q.e_v

    def threshold_term(self, q: Quantities) -> Any:
        return self.sigma * (q.w + q.y**self.exponent)

    def dead_zone_term(self, q: Quantities) -> Any:
        if self.dead_zone_radius is None:
            return None
        return q.y - self.dead_zone_radius

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        if self.dead_zone_radius is not None:
            out["dead_zone_radius"] = self.dead_zone_radius
        return out


@register_rule
class RemarkProp3(SigmaSF):
    """``|e_v| >= sigma (|w| + |y|^(p + p_e))``, ``p_e >= 1`` (Remark ``remark_prop_3``).

    ``p_e = 1`` is :class:`SigmaSF`; as ``p_e`` grows the rule tends to ``|e_v| >= sigma |w|``,
    which the paper reports as Zeno in simulation.

    :param p_e: the extra exponent (default 2).
    """

    name = "remark_prop_3"

    def __init__(
        self,
        plant: Plant,
        sigma: float | str | None = None,
        manifold: str | None = None,
        order: int | None = None,
        p_e: float = 2.0,
    ) -> None:
        p_e = real_number(p_e, "p_e (Remark remark_prop_3)", minimum=1.0)
        if manifold == "v":
            raise InvalidInputError("remark_prop_3 is stated with w (manifold='exact' or 'approximate'), not v")
        self.p_e = float(p_e)
        super().__init__(plant, sigma, manifold, order)

    def _exponent(self) -> float:
        return self.p + self.p_e

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "p_e": self.p_e}


@register_rule
class Imp2(ThresholdRule):
    """Implementation ``imp2``: ``|e| >= sigma (|w| + |y|^(p+1))`` and ``(y; w)`` outside the ball
    ``S_2 = {|(y; w)| < r_1}``, ``r_1 = alpha_2^{-1}(alpha_1(r_s))`` (eq. ``eq_ball``), with
    ``alpha_1(r) = min(1, sqrt(lmin(P))) r`` and ``alpha_2(r) = sqrt(2) max(1, sqrt(lmax(P))) r``
    from the proof of Proposition ``second_new_proposition``.

    The paper also sets ``u = 0`` until the state first leaves ``S_2`` when it starts inside;
    the environments always compute ``u = K(x_0)`` at ``t_0``, so that case is not reproduced.

    :param r_s: radius of the desired ultimate bound (default 1e-3).
    """

    name = "imp2"

    def __init__(
        self,
        plant: Plant,
        sigma: float | str | None = None,
        manifold: str | None = None,
        order: int | None = None,
        r_s: float = 1e-3,
    ) -> None:
        r_s = positive_number(r_s, "r_s (radius of the ultimate bound)")
        super().__init__(plant, sigma, manifold, order)
        eig = np.linalg.eigvalsh(plant.analysis.P)
        alpha1 = min(1.0, math.sqrt(eig.min()))
        alpha2 = math.sqrt(2.0) * max(1.0, math.sqrt(eig.max()))
        self.r_s = float(r_s)
        self.ball_radius = alpha1 * self.r_s / alpha2

    def error_term(self, q: Quantities) -> Any:
        return q.e

    def threshold_term(self, q: Quantities) -> Any:
        return self.sigma * (q.w + q.y ** (self.p + 1))

    def dead_zone_term(self, q: Quantities) -> Any:
        return q.hypot(q.y, q.w) - self.ball_radius

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "r_s": self.r_s, "ball_radius": self.ball_radius}


@register_rule
class Trig4(ThresholdRule):
    """Tabuada / Postoyan style ``beta_G(|e|) >= sigma alpha_D(|(y; w)|)`` (eq. ``trig_4``).

    The class-K functions are those of eq. ``LISS_Char``: ``beta_G(r) = m r`` with
    ``m = k_v k_1 + k_2 lmax(P) / sqrt(lmin(P)) + ||P B_2 K_1|| / sqrt(lmin(P))`` and
    ``alpha_D = k_6 |y|^p + (1 - s_f) lmin(Q) / (2 sqrt(lmax(P))) |w|`` (``alpha_4(|y|) = k_6 |y|^p``
    for ``V_1 = |y|``), with constants estimated on the plant
    (:func:`etc_gym.baselines.liss.estimate_liss_constants`).  Pass ``alpha_d`` / ``beta_g`` to use
    other class-K functions.

    :param alpha_d: ``alpha_d(|y|, |w|) -> (B,)`` (default: from the estimated constants).
    :param beta_g: ``beta_g(|e|) -> (B,)`` (default: from the estimated constants).
    :param radius: radius of the estimation ball (default: the paper's initial set's extent).
    """

    name = "trig_4"

    def __init__(
        self,
        plant: Plant,
        sigma: float | str | None = None,
        manifold: str | None = None,
        order: int | None = None,
        alpha_d: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        beta_g: Callable[[np.ndarray], np.ndarray] | None = None,
        radius: float | None = None,
    ) -> None:
        if sigma is not None and not isinstance(sigma, str) and isinstance(sigma, (int, float)) and sigma >= 1:
            raise InvalidInputError(f"sigma of trig_4 must lie in (0, 1), got {sigma!r}")
        super().__init__(plant, sigma, manifold, order)
        self.liss: LissConstants | None = None
        if alpha_d is None or beta_g is None:
            order_arg = None if self.manifold_knowledge == "exact" else self.order
            liss = estimate_liss_constants(
                plant, radius=default_radius(plant) if radius is None else radius, order=order_arg
            )
            self.liss = liss
            alpha_d = alpha_d if alpha_d is not None else liss.alpha_d
            beta_g = beta_g if beta_g is not None else liss.beta_g
        self.alpha_d = alpha_d
        self.beta_g = beta_g

    #: the class-K functions are arbitrary Python callables: the array path only
    compiles = False

    def sigma_bound(self) -> float:
        raise InvalidInputError(
            "trig_4 has no computed sigma bound: eq. trig_4 guarantees V' <= -(1 - sigma) alpha_D for every "
            "sigma in (0, 1); pass a number"
        )

    def error_term(self, q: Quantities) -> Any:
        return np.asarray(self.beta_g(q.e), dtype=float)

    def threshold_term(self, q: Quantities) -> Any:
        return self.sigma * np.asarray(self.alpha_d(q.y, q.w))

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        if self.liss is not None:
            out.update(beta_gain=self.liss.beta_gain, k6=self.liss.k6, alpha_w=self.liss.alpha_w)
        return out


@register_rule
class TimeTriggered(TriggeringRule):
    """Periodic updates: event when the time since the last update reaches ``period``.

    At check instants the comparison allows a relative tolerance of 1e-6 (the observation
    stores the time in float32), so a period that is a whole number of check periods gives
    inter-event times of exactly that period.

    :param period: sampling period in seconds.
    """

    name = "time_triggered"
    monitoring = "periodic"
    _RTOL = 1e-6

    def __init__(self, plant: Plant, period: float) -> None:
        super().__init__(plant)
        self.period = positive_number(period, "period [s]")

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(time_since_update, dtype=float))
        return tau - self.period * (1.0 - self._RTOL)

    def exact_trigger_function(self, time_since_update: np.ndarray) -> np.ndarray:
        """The triggering function without tolerance (continuous monitoring)."""
        return np.asarray(time_since_update, dtype=float) - self.period

    def describe(self) -> dict[str, Any]:
        return {"rule": self.name, "period": self.period}


@register_rule
class AlwaysUpdate(TriggeringRule):
    """Update at every check instant (continuous control in continuous monitoring)."""

    name = "always"
    monitoring = "continuous"

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        return np.ones(np.atleast_2d(x).shape[0])


@register_rule
class NeverUpdate(TriggeringRule):
    """Never update after the first control value (computed at ``t_0`` by the environment)."""

    name = "never"
    monitoring = "never"

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        return -np.ones(np.atleast_2d(x).shape[0])
