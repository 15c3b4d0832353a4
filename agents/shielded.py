"""Shielded training and shielded learned triggers.

* :class:`ShieldedVecEnv` (an SB3 ``VecEnvWrapper``) applies a
  :class:`~etc_gym.baselines.shield.Shield` to the agent's actions during training: where the
  agent holds and holding would break ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))`` (nominal
  model, one check period ahead), the environment gets an update instead.  The environment
  charges ``update_cost`` for every update it performs, so a forced update costs the agent what
  its own would: it learns to update before the shield has to.  ``info["shield_forced"]`` marks
  the forced steps.  It wraps the raw etc-gym SB3 env (below ``VecNormalize``), so the shield
  sees raw observations.
* :class:`ShieldedTrigger` is a :class:`LearnedTrigger` behind the same shield, what
  :func:`etc_gym.agents.load_trigger` returns for a trigger trained with ``shield_rho``.

The certificate holds at check instants only and for the nominal model (see
:mod:`etc_gym.baselines.certified`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from etc_gym.agents.events import event_trigger_from_metadata
from etc_gym.agents.learned import LearnedTrigger
from etc_gym.baselines.planner import ProposedActions
from etc_gym.baselines.shield import Shield, find_core
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.rollouts import ShieldError

__all__ = ["ShieldedTrigger", "ShieldedVecEnv", "shielded"]


class ShieldedVecEnv(VecEnvWrapper):
    """The agent's actions through a shield (see the module docstring).

    :param venv: an etc-gym SB3 ``VecEnv`` (:func:`etc_gym.envs.sb3_adapter.make_sb3_vec_env`),
        not normalized.
    :param rho: the certificate's ``rho`` in ``[0, 1)``.
    :raises ShieldError: ``rho`` outside ``[0, 1)`` or a ``venv`` that is not an etc-gym env.
    """

    def __init__(self, venv: VecEnv, rho: float = 0.0) -> None:
        core = find_core(venv)
        if core is None:
            raise ShieldError(f"ShieldedVecEnv needs an etc-gym SB3 env, got {type(venv)!r}")
        super().__init__(venv)
        self._proposed = ProposedActions()
        self.shield = Shield(self._proposed, core.plant, rho=rho, config=core.config)
        self.shield.check_core(core)
        self._obs: np.ndarray | None = None
        self._forced = np.zeros(self.num_envs, dtype=bool)

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self._obs = np.asarray(obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        if self._obs is None:
            raise RuntimeError("reset() the ShieldedVecEnv before stepping it")
        proposed = np.asarray(actions).reshape(self.num_envs).astype(np.int64)
        self._proposed.actions = proposed
        shielded, _ = self.shield.predict(self._obs)
        self._forced = (shielded == 1) & (proposed == 0)
        self.venv.step_async(shielded)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self._obs = np.asarray(obs)  # after autoreset: the first observation of a new episode
        for i, info in enumerate(infos):
            info["shield_forced"] = bool(self._forced[i])
        return obs, rewards, dones, infos

    @property
    def rho(self) -> float:
        return self.shield.rho


class ShieldedTrigger(Shield):
    """A learned trigger behind the shield it was trained with.

    :param trigger: the learned trigger; :param rho: the certificate's ``rho`` (the trained one);
    :param config: the settings of the environment it acts in (the plant's task defaults where None).
    """

    name = "shielded_ppo"

    def __init__(self, trigger: LearnedTrigger, rho: float = 0.0, config: EnvConfig | None = None) -> None:
        if not isinstance(trigger, LearnedTrigger):
            raise ShieldError(f"ShieldedTrigger wraps a LearnedTrigger, got {type(trigger)!r}")
        super().__init__(trigger, trigger.plant, rho=rho, config=config)
        self.trigger = trigger

    @property
    def metadata(self) -> dict[str, Any]:
        return self.trigger.metadata

    def save(self, path: Path | str) -> Path:
        """Save the learned trigger (its metadata record the shield's ``rho``)."""
        return self.trigger.save(path)

    def describe(self) -> dict[str, Any]:
        return {"rule": self.name, "rho": self.rho, "inner": self.trigger.describe()}


def shielded(trigger: LearnedTrigger, rho: float | None = None) -> Any:
    """``trigger`` behind its training shield: ``rho`` if given, else ``metadata["shield_rho"]``;
    the bare trigger when neither is set.  An event-level network (``decisions="event"`` in its
    metadata) becomes the per-check :class:`~etc_gym.agents.events.EventLevelTrigger` behind its shield."""
    if trigger.metadata.get("decisions") == "event":
        return event_trigger_from_metadata(trigger)
    if rho is None:
        rho = trigger.metadata.get("shield_rho")
    if rho is None:
        return trigger
    return ShieldedTrigger(trigger, rho=float(rho))
