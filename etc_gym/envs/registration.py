"""Gymnasium ids of etc-gym: the paper's plants (registered when ``etc_gym`` is imported) and user plants.

Registrations live in the Python process that made them, like every ``gymnasium.register``.  The
forms that work everywhere, including fresh spawned or Ray worker processes, are the
``"etc_gym:"``-prefixed ids (``gymnasium.make("etc_gym:etc_gym/CenterManifoldExample1-v0")``
imports etc-gym first) and, for a user plant, Gymnasium's ``"module:id"`` form with a module of
your own that calls :func:`register_plant` at import time.  A user id's kwargs hold the
:class:`~etc_gym.plants.numeric.Plant` object itself, which pickles by value, so vector envs made
from it work in spawned workers (``gymnasium.make_vec(..., vectorization_mode="async")``).
"""

from __future__ import annotations

import math
import re
from typing import Any

import gymnasium as gym
import numpy as np

from etc_gym.envs.config import EnvConfig
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import REGISTRY
from etc_gym.plants.spec import PlantError

__all__ = [
    "ENV_IDS",
    "PLANT_OF_ID",
    "TRAIN_ENV_IDS",
    "TRAIN_PLANT_OF_ID",
    "TRAIN_SETTINGS",
    "ENTRY_POINT",
    "VECTOR_ENTRY_POINT",
    "DEFAULT_ID_PREFIX",
    "register_envs",
    "register_plant",
    "unregister_plant",
    "registered_plants",
    "env_name_for",
]

ENTRY_POINT = "etc_gym.envs.etc_env:EventTriggeredEnv"
"""Gymnasium entry point of every etc-gym id (single environment)."""
VECTOR_ENTRY_POINT = "etc_gym.envs.vector_env:EventTriggeredVectorEnv"
"""Gymnasium vector entry point of every etc-gym id (natively batched environment)."""
DEFAULT_ID_PREFIX = "etc_gym"
"""Namespace of the ids :func:`register_plant` makes unless told otherwise."""

PLANT_OF_ID: dict[str, str] = {
    "etc_gym/CenterManifoldExample1-v0": "example1",
    "etc_gym/CenterManifoldExample2-v0": "example2",
    "etc_gym/MobileInvertedPendulum-v0": "mip",
}
"""Registered ids of the paper's plants and the plant each one runs."""

ENV_IDS: tuple[str, ...] = tuple(PLANT_OF_ID)

TRAIN_SETTINGS: dict[str, dict[str, float]] = {
    "example1": {"dt": 0.015, "horizon": 10.0, "state_cost": 100.0, "failure_penalty": 10.0, "update_cost": 0.01},
    "example2": {"dt": 0.02, "horizon": 10.0, "state_cost": 20.0, "failure_penalty": 10.0, "update_cost": 0.01},
    "mip": {
        "dt": 0.02,
        "horizon": 20.0,
        "state_cost": 3.0,
        "failure_penalty": 10.0,
        "error_cost": 300.0,
        "update_cost": 0.01,
    },
}
"""Environment settings of the ``-Train-v0`` ids: the settings etc-gym's PPO trains on
(``update_cost`` and ``train_env`` of :mod:`etc_gym.agents.hyperparams`, equal by a test)."""

TRAIN_PLANT_OF_ID: dict[str, str] = {
    "etc_gym/CenterManifoldExample1-Train-v0": "example1",
    "etc_gym/CenterManifoldExample2-Train-v0": "example2",
    "etc_gym/MobileInvertedPendulum-Train-v0": "mip",
}
"""Training-friendly ids: short episodes at a coarse check period, with ``max_episode_steps`` set.

Train on these with default RL tooling (episodes of 667, 500 and 1000 steps instead of 8334,
10000 and 25000), evaluate on the paper-horizon ids of :data:`PLANT_OF_ID` (unchanged, no
``max_episode_steps``).  ``max_episode_steps`` equals the horizon's ``ceil(horizon / dt)``
check periods, so the step limit and the horizon truncate at the same step; passing another
``dt`` or ``horizon`` to ``gymnasium.make`` keeps the registered step limit (pass
``max_episode_steps`` too, or use a paper id)."""

TRAIN_ENV_IDS: tuple[str, ...] = tuple(TRAIN_PLANT_OF_ID)

_USER_IDS: dict[str, str] = {}
"""Ids registered by :func:`register_plant` in this process -> plant name."""


def register_envs() -> None:
    """Register every built-in id, paper-horizon and training (idempotent)."""
    for env_id, plant in PLANT_OF_ID.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=ENTRY_POINT,
            vector_entry_point=VECTOR_ENTRY_POINT,
            kwargs={"plant": plant},
            disable_env_checker=False,
        )
    for env_id, plant in TRAIN_PLANT_OF_ID.items():
        if env_id in gym.registry:
            continue
        settings = TRAIN_SETTINGS[plant]
        gym.register(
            id=env_id,
            entry_point=ENTRY_POINT,
            vector_entry_point=VECTOR_ENTRY_POINT,
            kwargs={"plant": plant, **settings},
            max_episode_steps=int(math.ceil(settings["horizon"] / settings["dt"] - 1e-9)),
            disable_env_checker=False,
        )


def env_name_for(plant_name: str) -> str:
    """The CamelCase environment name of a plant name: ``"khalil_cm"`` -> ``"KhalilCm"``."""
    return "".join(part[:1].upper() + part[1:] for part in re.split(r"_+", plant_name) if part)


def register_plant(
    plant: Plant,
    id_prefix: str | None = DEFAULT_ID_PREFIX,
    *,
    env_name: str | None = None,
    version: int = 0,
    overwrite: bool = False,
    **env_kwargs: Any,
) -> str:
    """Register a user plant by name and as one Gymnasium id for single and batched environments.

    The id is ``f"{id_prefix}/{env_name}-v{version}"`` (``f"{env_name}-v{version}"`` when
    ``id_prefix`` is None, for ``gymnasium.make("mypkg.module:Name-v0")``).  It has
    ``entry_point`` :data:`ENTRY_POINT` (``gymnasium.make(id)``) and ``vector_entry_point``
    :data:`VECTOR_ENTRY_POINT` (``gymnasium.make_vec(id, num_envs=N,
    vectorization_mode="vector_entry_point")``); both receive ``plant=plant`` (the object) and
    ``env_kwargs``.  The name goes into :data:`etc_gym.plants.REGISTRY`, so command-line tools
    and trigger files can name the plant in this process.  Registering the same plant and
    settings again is a no-op (safe on re-import).

    :param plant: the plant (from :func:`etc_gym.plants.define_plant`).
    :param id_prefix: Gymnasium namespace of the id, or None for no namespace.
    :param env_name: name part of the id (default: CamelCase of ``plant.name``).
    :param version: the ``-vN`` suffix.
    :param overwrite: replace an existing id or plant name of a different plant instead of failing.
    :param env_kwargs: default settings of :class:`etc_gym.envs.config.EnvConfig` for this id
        (``update_cost``, ``substeps``, ...); ``gymnasium.make(id, **kw)`` overrides them.
    :returns: the registered id.
    :raises PlantError: the name belongs to a built-in plant, or is taken by another plant.
    :raises ValueError: a bad id part or an invalid environment setting.
    """
    if not isinstance(plant, Plant):
        raise TypeError(f"register_plant needs a Plant (see etc_gym.plants.define_plant), got {type(plant).__name__}")
    if REGISTRY.is_builtin(plant.name):
        raise PlantError(f"plant name {plant.name!r} is a built-in plant; give your plant another name")
    if "plant" in env_kwargs:
        raise ValueError("the plant of the id is the plant object given; do not pass plant= in env_kwargs")
    EnvConfig(**env_kwargs)  # validates every setting now, with EnvConfig's messages
    name = env_name_for(plant.name) if env_name is None else env_name
    if not re.fullmatch(r"[A-Za-z][\w.]*", name):
        raise ValueError(f"env_name must start with a letter and contain letters, digits, '_' or '.', got {name!r}")
    if id_prefix is not None and not re.fullmatch(r"[\w.:-]+", id_prefix):
        raise ValueError(f"id_prefix must contain only letters, digits, '_', '.', ':' or '-', got {id_prefix!r}")
    if isinstance(version, bool) or not isinstance(version, (int, np.integer)) or version < 0:
        raise ValueError(f"version must be a non-negative integer, got {version!r}")
    env_id = f"{id_prefix}/{name}-v{version}" if id_prefix else f"{name}-v{version}"
    REGISTRY.register(plant, overwrite=overwrite)
    if env_id in gym.registry:
        existing = gym.registry[env_id]
        previous = existing.kwargs.get("plant")
        same = (
            existing.entry_point == ENTRY_POINT
            and existing.vector_entry_point == VECTOR_ENTRY_POINT
            and isinstance(previous, Plant)
            and previous.same_model(plant)
            and {k: v for k, v in existing.kwargs.items() if k != "plant"} == env_kwargs
        )
        if same:
            _USER_IDS[env_id] = plant.name
            return env_id
        if not overwrite:
            raise ValueError(
                f"the Gymnasium id {env_id!r} is already registered; choose another or pass overwrite=True"
            )
        del gym.registry[env_id]
    gym.register(
        id=env_id,
        entry_point=ENTRY_POINT,
        vector_entry_point=VECTOR_ENTRY_POINT,
        kwargs={"plant": plant, **env_kwargs},
        disable_env_checker=False,
    )
    _USER_IDS[env_id] = plant.name
    return env_id


def unregister_plant(env_id: str) -> None:
    """Remove an id made by :func:`register_plant` (and its plant name, if no other id uses it).

    :raises KeyError: ``env_id`` was not registered by :func:`register_plant`.
    """
    if env_id not in _USER_IDS:
        raise KeyError(f"{env_id!r} was not registered by register_plant; registered: {sorted(_USER_IDS)}")
    plant_name = _USER_IDS.pop(env_id)
    gym.registry.pop(env_id, None)
    if plant_name not in _USER_IDS.values():
        REGISTRY.unregister(plant_name)


def registered_plants() -> dict[str, str]:
    """Ids registered by :func:`register_plant` in this process -> plant name."""
    return dict(_USER_IDS)
