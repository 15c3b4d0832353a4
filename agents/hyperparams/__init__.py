"""Per-plant PPO hyperparameters: one readable file per plant.

>>> from agents.hyperparams import get_hyperparams
>>> hp = get_hyperparams("example1").with_overrides(total_timesteps=50_000)
"""

from __future__ import annotations

from agents.hyperparams import example1, example2, mip
from agents.hyperparams.base import PPOHyperparams

__all__ = ["HYPERPARAMS", "PPOHyperparams", "get_hyperparams"]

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
