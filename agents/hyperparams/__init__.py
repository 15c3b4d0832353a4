"""Per-plant PPO hyperparameters: one readable file per plant.

Usage: ``get_hyperparams("example1").with_overrides(total_timesteps=50_000)``; for any plant,
built-in or user-defined, :func:`hyperparams_for` (the plant's file, else generic defaults).
"""

from __future__ import annotations

from etc_gym.agents.hyperparams import example1, example2, mip
from etc_gym.agents.hyperparams.base import PPOHyperparams
from etc_gym.plants.numeric import Plant

__all__ = ["HYPERPARAMS", "PPOHyperparams", "get_hyperparams", "hyperparams_for", "generic_hyperparams"]

HYPERPARAMS: dict[str, PPOHyperparams] = {
    "example1": example1.HYPERPARAMS,
    "example2": example2.HYPERPARAMS,
    "mip": mip.HYPERPARAMS,
}
"""Hyperparameters by plant name."""


def get_hyperparams(plant: str) -> PPOHyperparams:
    """The hyperparameters for ``plant``.

    :raises ValueError: if no file exists for that plant (lists the known ones).
    """
    if plant not in HYPERPARAMS:
        raise ValueError(
            f"no PPO hyperparameters for plant {plant!r}; known plants: {sorted(HYPERPARAMS)} "
            "(for another plant, pass a PPOHyperparams of your own)"
        )
    return HYPERPARAMS[plant]


def generic_hyperparams(plant_name: str) -> PPOHyperparams:
    """Starting settings for a plant without a file of its own (a user plant).

    SB3's PPO defaults on 16 batched envs, observation and reward normalization, at the plant's
    own check period and horizon: a place to start tuning, not tuned values.
    """
    return PPOHyperparams(
        plant=plant_name,
        total_timesteps=200_000,
        update_cost=0.01,
        notes="generic defaults (no hyperparameter file for this plant): tune them for your plant",
    )


def hyperparams_for(plant: Plant) -> PPOHyperparams:
    """The plant's hyperparameter file if it has one, else :func:`generic_hyperparams`."""
    return HYPERPARAMS.get(plant.name) or generic_hyperparams(plant.name)
