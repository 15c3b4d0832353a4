"""The one factory of vectorized training environments.

:func:`make_training_env` batches the training episodes with the natively batched SB3 adapter
(:mod:`etc_gym.envs.sb3_adapter`), optionally behind the shield
(:class:`~etc_gym.agents.shielded.ShieldedVecEnv`), and wraps the result in ``VecMonitor``
(episode returns for the logs).  With ``scenarios`` (robust training) the episodes run in a
:class:`~etc_gym.agents.scenario_mixture.ScenarioMixtureVecEnv` instead: each one under a scenario
drawn at random, with its magnitude (see that module for why the mixture lives in this layer).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from etc_gym.agents.scenario_mixture import ScenarioMixtureVecEnv
from etc_gym.agents.shielded import ShieldedVecEnv
from etc_gym.envs.sb3_adapter import make_sb3_vec_env
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

__all__ = ["make_training_env"]


def make_training_env(
    plant: Plant,
    n_envs: int,
    seed: int,
    shield_rho: float | None = None,
    scenarios: Sequence[str] | None = None,
    scenario_scale: float = 1.0,
    **env_kwargs: Any,
) -> VecEnv:
    """``n_envs`` training environments of ``plant`` as one SB3 ``VecEnv``, seeded.

    :param plant: the plant.
    :param n_envs: number of parallel environments.
    :param seed: seed of the initial-state draws (environment ``i`` uses ``seed + i``).
    :param shield_rho: apply the shield with this ``rho`` to the agent's actions
        (:class:`~etc_gym.agents.shielded.ShieldedVecEnv`); None: unshielded.
    :param scenarios: named scenarios to draw each episode's from (robust training,
        :class:`~etc_gym.agents.scenario_mixture.ScenarioMixtureVecEnv`, its streams seeded with
        ``seed``); None: the nominal batched env.
    :param scenario_scale: with ``scenarios``: the largest magnitude as a multiple of the named one.
    :param env_kwargs: :class:`~etc_gym.envs.config.EnvConfig` settings (``update_cost``, ``horizon``, ...).
    """
    if scenarios is not None:
        if shield_rho is not None:
            raise InvalidInputError(
                "robust training (train_scenarios) behind the shield is not supported: the shield predicts "
                "with one batched env's model; train with shield_rho=None or without train_scenarios"
            )
        mixture = ScenarioMixtureVecEnv(plant, n_envs, scenarios, seed=seed, scale=scenario_scale, **env_kwargs)
        return VecMonitor(mixture)
    venv: VecEnv = make_sb3_vec_env(plant, n_envs, seed=seed, **env_kwargs)
    if shield_rho is not None:
        venv = ShieldedVecEnv(venv, rho=shield_rho)
    return VecMonitor(venv)
