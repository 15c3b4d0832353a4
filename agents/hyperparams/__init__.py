"""Per-plant PPO hyperparameters, read from each built-in plant's module.

A built-in plant's module (:mod:`etc_gym.plants.builtin`) gives its settings, with a comment
beside every choice that says why, as ``ppo`` (per-check trigger) and ``ppo_events`` (event-level
trigger) of its :class:`~etc_gym.plants.builtin.BuiltinPlant`; here they become
:class:`PPOHyperparams`.

Usage: ``get_hyperparams("example1").with_overrides(total_timesteps=50_000)``; for any plant,
built-in or user-defined, :func:`hyperparams_for` (the plant's declared ones, else generic defaults).
"""

from __future__ import annotations

from etc_gym.agents.hyperparams.base import DECISION_LEVELS, PPOHyperparams
from etc_gym.agents.hyperparams.imitation import ImitationSettings
from etc_gym.errors import InvalidInputError
from etc_gym.plants.builtin import builtin_plants
from etc_gym.plants.numeric import Plant

__all__ = [
    "DECISION_LEVELS",
    "EVENT_HYPERPARAMS",
    "HYPERPARAMS",
    "PPOHyperparams",
    "get_hyperparams",
    "hyperparams_for",
    "generic_hyperparams",
    "ImitationSettings",
    "imitation_settings_for",
    "declares_imitation",
]


def _declared(decisions: str, table: dict[str, PPOHyperparams] | None = None) -> dict[str, PPOHyperparams]:
    """``table`` with the hyperparameters of every built-in plant that declares them and is not in it yet."""
    table = {} if table is None else table
    key = "ppo" if decisions == "check" else "ppo_events"
    for name, plant in builtin_plants().items():
        settings = getattr(plant, key)
        if settings is not None and name not in table:
            table[name] = PPOHyperparams(plant=name, **settings)
    return table


HYPERPARAMS: dict[str, PPOHyperparams] = _declared("check")
"""Hyperparameters by plant name (triggers that decide at every check instant)."""

EVENT_HYPERPARAMS: dict[str, PPOHyperparams] = _declared("event")
"""Hyperparameters by plant name of event-level triggers (one decision per update, ``decisions="event"``)."""


def get_hyperparams(plant: str, decisions: str = "check") -> PPOHyperparams:
    """The hyperparameters for ``plant`` (``decisions="event"``: of its event-level trigger).

    :raises ValueError: if the plant declares none (lists the plants that do) or an unknown ``decisions``.
    """
    table = _table(decisions)
    if plant not in table:
        raise InvalidInputError(
            f"no PPO hyperparameters ({decisions} level) for plant {plant!r}; known plants: {sorted(table)} "
            "(for another plant, pass a PPOHyperparams of your own)"
        )
    return table[plant]


def _table(decisions: str) -> dict[str, PPOHyperparams]:
    if decisions not in DECISION_LEVELS:
        raise InvalidInputError(f"decisions must be one of {DECISION_LEVELS}, got {decisions!r}")
    return _declared(decisions, HYPERPARAMS if decisions == "check" else EVENT_HYPERPARAMS)


def generic_hyperparams(plant_name: str, decisions: str = "check") -> PPOHyperparams:
    """Starting settings for a plant that declares none (a user plant).

    SB3's PPO defaults on 16 batched envs, observation and reward normalization, at the plant's
    own check period and horizon: a place to start tuning, not tuned values.  Event level: 50k
    decisions behind the shield (``rho = 0``), an update costing 1.
    """
    if decisions == "event":
        return PPOHyperparams(
            plant=plant_name,
            decisions="event",
            total_timesteps=50_000,
            update_cost=1.0,
            shield_rho=0.0,
            n_steps=64,
            batch_size=256,
            n_epochs=10,
            gamma=0.95,
            ent_coef=0.01,
            eval_freq=10_000,
            checkpoint_freq=10_000,
            notes="generic event-level defaults (no hyperparameter file for this plant): tune them for your plant",
        )
    _table(decisions)
    return PPOHyperparams(
        plant=plant_name,
        total_timesteps=200_000,
        update_cost=0.01,
        notes="generic defaults (no hyperparameter file for this plant): tune them for your plant",
    )


def hyperparams_for(plant: Plant, decisions: str = "check") -> PPOHyperparams:
    """The plant's declared hyperparameters if it has them, else :func:`generic_hyperparams`."""
    return _table(decisions).get(plant.name) or generic_hyperparams(plant.name, decisions)


def declares_imitation(plant: Plant) -> bool:
    """True where the plant's module declares settings of learning from a planner."""
    declared = builtin_plants().get(plant.name)
    return declared is not None and declared.imitation is not None


def imitation_settings_for(plant: Plant) -> ImitationSettings:
    """The plant's settings of learning from a planner (``imitation`` of its module), else generic
    ones: the plant's event-level hyperparameters (:func:`hyperparams_for`) on the ``"edge"`` grid
    of 40 holds with the certified-hold feature, 200 expert episodes of the nominal robust planner,
    PPO fine-tuning for a fifth of the event-level budget."""
    declared = builtin_plants().get(plant.name)
    if declared is not None and declared.imitation is not None:
        return ImitationSettings(plant=plant.name, **dict(declared.imitation))
    event = hyperparams_for(plant, "event").with_overrides(
        hold_mode="fraction", hold_grid="edge", hold_count=40, certified_feature=True
    )
    ppo = event.with_overrides(total_timesteps=max(1, event.total_timesteps // 5), normalize_reward=False)
    return ImitationSettings(plant=plant.name, ppo=ppo, episodes=200, notes="generic imitation settings")
