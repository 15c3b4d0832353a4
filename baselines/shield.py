"""The shield: any trigger policy, forced to update where holding would break the certificate.

:class:`Shield` wraps a trigger policy (the batched SB3 ``predict``) and forces an update at a
check instant where holding the control would break the certificate of
:mod:`etc_gym.baselines.nominal` (``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``; what it
guarantees and what it does not: :mod:`etc_gym.baselines.certified`).  It decides in the compiled
loop :func:`etc_gym.envs.loops.shield_rows`, on the observation as a trigger decodes it, with the
certificate's test of the step (:func:`etc_gym.envs.step.hold_test`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etc_gym.baselines.registry import CHECK_INSTANTS
from etc_gym.baselines.rules import TriggeringRule
from etc_gym.checks import non_negative_number
from etc_gym.envs.compiled import CompiledPlant, compiled_plant
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.loops import SHIELD_COUNTERS
from etc_gym.envs.observation import finite_observations
from etc_gym.envs.rollouts import ShieldError, check_rho
from etc_gym.errors import InvalidTypeError
from etc_gym.plants.numeric import Plant

__all__ = ["Shield", "find_core", "ON_UNAVOIDABLE_SHIELD"]

ON_UNAVOIDABLE_SHIELD = ("update", "policy")
"""What the shield does where holding and updating both break the certificate."""


def find_core(env: Any) -> EventTriggeredCore | None:
    """The :class:`EventTriggeredCore` behind a single, vector, SB3-adapted or wrapped etc-gym env."""
    seen = 0
    while env is not None and seen < 32:
        seen += 1
        core = getattr(env, "core", None)
        if isinstance(core, EventTriggeredCore):
            return core
        unwrapped = getattr(env, "unwrapped", None)
        if unwrapped is not None and unwrapped is not env:
            core = getattr(unwrapped, "core", None)
            if isinstance(core, EventTriggeredCore):
                return core
        env = getattr(env, "venv", None) or getattr(env, "env", None)
    return None


class Shield(TriggeringRule):
    """Wrap a trigger ``policy`` so that ``V`` never breaks the certificate at a check instant where
    updating would keep it (see the module docstring for what that does and does not guarantee).

    At each check instant the observation is decoded (state ``x``, held state ``x_held``) and the
    certificate tested: ``V`` after one check period with the held input, on the nominal model,
    against ``V - rho (V - V_cont(t + dt)) - margin |V|``.  Where the policy holds and holding
    breaks the certificate, the shield forces an update (counted in ``forced``).  Where updating
    breaks it too the breach is *unavoidable* (counted in ``unavoidable`` whatever the policy
    chose); ``on_unavoidable`` says what to do then: ``"update"`` (default) or ``"policy"`` (keep
    the policy's choice).

    :param policy: object with ``predict(obs, state=None, episode_start=None, deterministic=True)``.
    :param plant: the plant of the environment.
    :param rho: in ``[0, 1)``.
    :param config: the environment's settings (check period, substeps; the plant's task defaults
        where None): must be the environment's (:meth:`check_env`).
    :param on_unavoidable: ``"update"`` or ``"policy"``.
    :param margin: relative safety margin of the hold test (``V_hold <= target - margin |V|``).
    :raises ShieldError: ``rho`` outside ``[0, 1)``, a policy without ``predict``, a policy made
        for another plant, a bad ``on_unavoidable`` or ``margin``.
    """

    name = "shield"
    monitoring = CHECK_INSTANTS

    def __init__(
        self,
        policy: Any,
        plant: Plant,
        rho: float = 0.0,
        config: EnvConfig | None = None,
        on_unavoidable: str = "update",
        margin: float = 0.0,
    ) -> None:
        if not callable(getattr(policy, "predict", None)):
            raise ShieldError(
                "policy must have a predict(observation, state=None, episode_start=None, deterministic=True) "
                f"method (the SB3 signature), got {type(policy)!r}"
            )
        if not isinstance(plant, Plant):
            raise ShieldError(f"plant must be an etc_gym Plant, got {type(plant)!r}")
        super().__init__(plant)
        own = getattr(policy, "plant", None)
        if isinstance(own, Plant) and not own.same_model(plant):
            raise ShieldError(f"the policy was made for plant {own!r}, the shield for {plant!r}")
        if config is not None and not isinstance(config, EnvConfig):
            raise ShieldError(f"config must be an EnvConfig or None, got {type(config).__name__}")
        self.policy = policy
        self.rho = check_rho(rho)
        if on_unavoidable not in ON_UNAVOIDABLE_SHIELD:
            raise ShieldError(f"on_unavoidable must be one of {ON_UNAVOIDABLE_SHIELD}, got {on_unavoidable!r}")
        self.on_unavoidable = on_unavoidable
        self.margin = non_negative_number(margin, "margin", error=ShieldError)
        self.config = (EnvConfig() if config is None else config).resolved(plant)
        """The environment's settings the shield predicts with."""
        self.settings = self.config.step_settings(plant, rho=self.rho, margin=self.margin)
        self.dt = self.settings.dt
        self.substeps = self.settings.substeps
        self._loops: CompiledPlant | None = None
        self.reset_counters()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_loops"] = None  # compiled code: looked up again at the next decision
        return state

    # -- counters ------------------------------------------------------------------------------
    def reset_counters(self) -> None:
        """Zero ``checks``, ``policy_updates``, ``forced`` and ``unavoidable``."""
        self._counters = np.zeros(len(SHIELD_COUNTERS), dtype=np.int64)

    @property
    def checks(self) -> int:
        """Check instants decided since the counters were reset."""
        return int(self._counters[0])

    @property
    def policy_updates(self) -> int:
        """Updates the wrapped policy asked for."""
        return int(self._counters[1])

    @property
    def forced(self) -> int:
        """Holds the shield turned into updates."""
        return int(self._counters[2])

    @property
    def unavoidable(self) -> int:
        """Check instants where holding and updating both break the certificate (whatever the policy chose)."""
        return int(self._counters[3])

    @property
    def counters(self) -> dict[str, int]:
        """``checks``, ``policy_updates`` (the wrapped policy's own), ``forced``, ``unavoidable``."""
        return dict(zip(SHIELD_COUNTERS, self._counters.tolist()))

    # -- environment compatibility -----------------------------------------------------------
    def check_env(self, env: Any) -> Shield:
        """``self`` if ``env`` (single, vector, SB3-adapted or wrapped) simulates this shield's plant
        with the same check period and substeps.

        :raises ShieldError: otherwise, saying what differs.
        """
        core = find_core(env)
        if core is None:
            raise ShieldError(f"cannot find the EventTriggeredCore of {type(env)!r} (expected an etc-gym env)")
        self.check_core(core)
        return self

    def check_core(self, core: EventTriggeredCore) -> None:
        """:meth:`check_env` on a core."""
        if not core.plant.same_model(self.plant):
            raise ShieldError(f"the shield was made for plant {self.plant!r}, the env simulates {core.plant!r}")
        if not math.isclose(core.dt, self.dt, rel_tol=1e-12):
            raise ShieldError(
                f"the shield predicts over dt={self.dt:g} s, the env's check period is {core.dt:g} s "
                "(give the shield the env's config: Shield(..., config=env.unwrapped.config))"
            )
        if core.config.substeps != self.substeps:
            raise ShieldError(f"the shield integrates {self.substeps} substep(s), the env {core.config.substeps}")

    # -- decisions -------------------------------------------------------------------------------
    @property
    def loops(self) -> CompiledPlant:
        """The plant's compiled loops."""
        if self._loops is None:
            self._loops = compiled_plant(self.plant)
        return self._loops

    def decide(self, observations: np.ndarray, proposed: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Shielded actions for observations ``(B, d)`` and the policy's ``proposed`` actions;
        updates the counters.

        :returns: ``(actions, masks)``: ``hold_ok``, ``update_ok`` (meaningful where ``hold_ok`` is
            False; True elsewhere), ``forced`` and ``unavoidable``, each ``(B,)``.
        """
        obs = np.ascontiguousarray(observations, dtype=np.float64)
        rows = obs.shape[0]
        proposed = np.ascontiguousarray(np.asarray(proposed).reshape(rows), dtype=np.int64)
        actions = np.empty(rows, dtype=np.int64)
        masks = np.empty((rows, 4), dtype=bool)
        self.loops.shield_rows(
            obs, proposed, self.settings, self.on_unavoidable == "policy", actions, masks, self._counters
        )
        names = ("hold_ok", "update_ok", "forced", "unavoidable")
        return actions, {name: masks[:, j].copy() for j, name in enumerate(names)}

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        raise InvalidTypeError("a shield decides from the wrapped policy's actions; call predict()")

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3 signature: ``(d,)`` -> an action of shape ``()``, ``(B, d)`` -> ``(B,)``; the wrapped
        policy's recurrent state is passed through.

        :raises ShieldError: an observation of another length (another plant's env), a policy
            that returns the wrong number of actions, or actions that are not 0 or 1.
        :raises ValueError: an observation that is not finite (NaN, infinite, ``None``), before the
            wrapped policy is asked (:func:`etc_gym.envs.observation.finite_observations`).
        """
        obs = np.asarray(observation)
        d = self.codec.dim
        if obs.ndim not in (1, 2) or obs.shape[-1] != d:
            raise ShieldError(
                f"the shield for plant {self.plant.name!r} expects observations of shape ({d},) or (B, {d}), "
                f"got {obs.shape}: is the env simulating another plant?"
            )
        single = obs.ndim == 1
        batch = finite_observations(obs.reshape(-1, d), f"the shield for plant {self.plant.name!r}")
        proposed, state = self.policy.predict(
            batch, state=state, episode_start=episode_start, deterministic=deterministic
        )
        proposed = np.asarray(proposed).reshape(-1)
        if proposed.shape != (batch.shape[0],):
            raise ShieldError(f"the wrapped policy returned {proposed.shape} actions for {batch.shape[0]} observations")
        if proposed.dtype.kind not in "biuf" or not np.all((proposed == 0) | (proposed == 1)):
            raise ShieldError(f"the wrapped policy's actions must be 0 (hold) or 1 (update), got {proposed[:8]!r}")
        actions, _ = self.decide(batch, proposed.astype(np.int64))
        return (actions[0] if single else actions), state

    def describe(self) -> dict[str, Any]:
        inner = getattr(self.policy, "describe", None)
        try:
            inner_d = dict(inner()) if callable(inner) else {"policy": type(self.policy).__name__}
        except Exception:
            inner_d = {"policy": type(self.policy).__name__}
        out: dict[str, Any] = {"rule": self.name, "rho": self.rho, "inner": inner_d}
        if self.on_unavoidable != "update":
            out["on_unavoidable"] = self.on_unavoidable
        return out
