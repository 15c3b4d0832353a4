"""The one factory of vectorized training environments.

:func:`make_training_env` is the only place that decides how training environments are
batched: the natively batched env of :mod:`etc_gym.envs.sb3_adapter` when it is available, else
SB3's ``DummyVecEnv`` over single :class:`~etc_gym.envs.etc_env.EventTriggeredEnv` s.  The result
is wrapped in ``VecMonitor`` (episode returns for the logs).
"""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor

__all__ = ["make_training_env", "batched_backend_available"]


def batched_backend_available() -> bool:
    """True if the natively batched SB3 adapter (issue 5) can be imported."""
    try:
        from etc_gym.envs.sb3_adapter import make_sb3_vec_env  # noqa: F401
    except ImportError:
        return False
    return True


def make_training_env(plant: str, n_envs: int, seed: int, batched: bool | None = None, **env_kwargs: Any) -> VecEnv:
    """``n_envs`` training environments of ``plant`` as one SB3 ``VecEnv``, seeded.

    :param plant: plant name.
    :param n_envs: number of parallel environments.
    :param seed: seed of the initial-state draws (environment ``i`` uses ``seed + i``).
    :param batched: use the natively batched env (None: whenever it is available).
    :param env_kwargs: :class:`~etc_gym.envs.core.EnvConfig` settings (``update_cost``, ``horizon``, ...).
    """
    if batched is None:
        batched = batched_backend_available()
    if batched:
        from etc_gym.envs.sb3_adapter import make_sb3_vec_env

        venv = make_sb3_vec_env(plant, n_envs, seed=seed, **env_kwargs)
    else:
        from etc_gym.envs.etc_env import EventTriggeredEnv

        venv = DummyVecEnv([lambda: EventTriggeredEnv(plant, **env_kwargs) for _ in range(n_envs)])
        venv.seed(seed)
    return VecMonitor(venv)
