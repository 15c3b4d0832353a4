"""Gymnasium ids of etc-gym (registered when ``etc_gym`` is imported)."""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_IDS", "PLANT_OF_ID", "register_envs"]

PLANT_OF_ID: dict[str, str] = {
    "etc_gym/CenterManifoldExample1-v0": "example1",
    "etc_gym/CenterManifoldExample2-v0": "example2",
    "etc_gym/MobileInvertedPendulum-v0": "mip",
}
"""Registered ids and the plant each one runs."""

ENV_IDS: tuple[str, ...] = tuple(PLANT_OF_ID)


def register_envs() -> None:
    """Register every built-in id (idempotent)."""
    for env_id, plant in PLANT_OF_ID.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="etc_gym.envs.etc_env:EventTriggeredEnv",
            vector_entry_point="etc_gym.envs.vector_env:EventTriggeredVectorEnv",
            kwargs={"plant": plant},
            disable_env_checker=False,
        )
