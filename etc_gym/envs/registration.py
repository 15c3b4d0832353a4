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
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from etc_gym.checks import integer
from etc_gym.errors import InvalidInputError, InvalidTypeError

if TYPE_CHECKING:
    from etc_gym.plants.builtin import BuiltinPlant
    from etc_gym.plants.numeric import Plant

__all__ = [
    "ENV_IDS",
    "PLANT_OF_ID",
    "TRAIN_ENV_IDS",
    "TRAIN_PLANT_OF_ID",
    "TRAIN_SETTINGS",
    "BUILTIN_ENV_NAMES",
    "ID_FAMILIES",
    "BUILTIN_IDS",
    "IdFamily",
    "ENTRY_POINT",
    "VECTOR_ENTRY_POINT",
    "EVENTS_ENTRY_POINT",
    "EVENTS_VECTOR_ENTRY_POINT",
    "events_id",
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
EVENTS_ENTRY_POINT = "etc_gym.envs.event_env:EventLevelEnv"
"""Gymnasium entry point of the event-level ids (``...-Events-v0``: one decision per update, behind the shield)."""
EVENTS_VECTOR_ENTRY_POINT = "etc_gym.envs.event_env:EventLevelVectorEnv"
"""Gymnasium vector entry point of the event-level ids."""
DEFAULT_ID_PREFIX = "etc_gym"
"""Namespace of the ids :func:`register_plant` makes unless told otherwise."""


def _builtin_plants() -> dict[str, BuiltinPlant]:
    from etc_gym.plants.builtin import builtin_plants

    return builtin_plants()


BUILTIN_ENV_NAMES: dict[str, str] = {name: plant.env_name for name, plant in _builtin_plants().items()}
"""The environment name of each built-in plant in its ids (``etc_gym/<name><suffix>-v0``), from the
plant's module (``env_name`` of its :class:`~etc_gym.plants.builtin.BuiltinPlant`)."""

TRAIN_SETTINGS: dict[str, dict[str, Any]] = {
    name: settings for name, plant in _builtin_plants().items() if (settings := plant.train_settings) is not None
}
"""Environment settings of the ``-Train-v0`` ids: the settings etc-gym's PPO trains on, read from
each plant's module (``train_env`` and ``update_cost`` of its ``ppo``)."""


def _every_plant(plant: BuiltinPlant) -> Mapping[str, Any]:
    return {}


def _train_settings(plant: BuiltinPlant) -> Mapping[str, Any] | None:
    return plant.train_settings


@dataclass(frozen=True)
class IdFamily:
    """One Gymnasium id per built-in plant: ``etc_gym/<env_name><suffix>-v<version>``, ``env_name``
    from the plant's module.

    :param suffix: what the family's ids add to the plant's environment name (``""``, ``"-Train"``).
    :param settings: the settings a plant's id registers (keywords of ``gymnasium.make``, i.e. of
        :class:`~etc_gym.envs.config.EnvConfig`), from its :class:`~etc_gym.plants.builtin.BuiltinPlant`;
        None: the plant has no id in this family.
    :param step_limit: register ``max_episode_steps``: the ``ceil(horizon / dt)`` check periods
        of the settings, so the step limit and the horizon truncate at the same step.
    :param entry_point: Gymnasium's ``entry_point`` (a ``"module:Class"`` string: nothing is
        imported until an environment is made).
    :param vector_entry_point: Gymnasium's ``vector_entry_point`` (None: ``gymnasium.make_vec``
        wraps single environments).
    :param version: the ``-vN`` of the ids.
    """

    suffix: str = ""
    settings: Callable[[BuiltinPlant], Mapping[str, Any] | None] = _every_plant
    step_limit: bool = False
    entry_point: str = ENTRY_POINT
    vector_entry_point: str | None = VECTOR_ENTRY_POINT
    version: int = 0

    def plants(self) -> list[str]:
        """The built-in plants with an id in this family."""
        return [name for name, plant in _builtin_plants().items() if self.settings(plant) is not None]

    def env_id(self, plant: str) -> str:
        """The id of ``plant`` in this family."""
        return f"{DEFAULT_ID_PREFIX}/{_builtin_plants()[plant].env_name}{self.suffix}-v{self.version}"

    def kwargs(self, plant: str) -> dict[str, Any]:
        """The registered keywords of ``plant``'s id."""
        return {"plant": plant, **(self.settings(_builtin_plants()[plant]) or {})}

    def max_episode_steps(self, plant: str) -> int | None:
        """The registered step limit of ``plant``'s id (None without :attr:`step_limit`)."""
        if not self.step_limit:
            return None
        settings = self.kwargs(plant)
        return int(math.ceil(settings["horizon"] / settings["dt"] - 1e-9))


ID_FAMILIES: dict[str, IdFamily] = {
    "paper": IdFamily(),
    "train": IdFamily("-Train", _train_settings, step_limit=True),
    "events": IdFamily("-Events", entry_point=EVENTS_ENTRY_POINT, vector_entry_point=EVENTS_VECTOR_ENTRY_POINT),
}
"""The families of built-in ids, registered by :func:`register_envs` when ``etc_gym`` is imported:
``"paper"``, the paper's settings (the plants' task defaults, no step limit), every plant;
``"train"``, the PPO training settings with ``max_episode_steps``, every plant whose module gives
``ppo``; ``"events"``, the event-level view (:mod:`etc_gym.envs.event_env`: one decision per
update, how long to hold, behind the shield) at the paper's settings, every plant.  Another
family of ids is one more entry."""

BUILTIN_IDS: dict[str, dict[str, str]] = {
    name: {family.env_id(plant): plant for plant in family.plants()} for name, family in ID_FAMILIES.items()
}
"""Per family of :data:`ID_FAMILIES`, its ids and the plant each one runs (a plant that
:func:`etc_gym.plants.builtin.discover` adds later joins them when :func:`register_envs` runs)."""

PLANT_OF_ID: dict[str, str] = BUILTIN_IDS["paper"]
"""Registered ids of the paper's plants and the plant each one runs."""

ENV_IDS: tuple[str, ...] = tuple(PLANT_OF_ID)

TRAIN_PLANT_OF_ID: dict[str, str] = BUILTIN_IDS["train"]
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
    """Register every built-in id of :data:`ID_FAMILIES` (idempotent): each family's id of every
    plant of :func:`etc_gym.plants.builtin.builtin_plants` (one discovered since is added).

    By ``"module:Class"`` strings, as Gymnasium's own ids: nothing of the environments is imported
    (no plant is built) until one is made.
    """
    for key, family in ID_FAMILIES.items():
        for plant in family.plants():
            env_id = family.env_id(plant)
            BUILTIN_IDS[key][env_id] = plant
            if env_id in gym.registry:
                continue
            gym.register(
                id=env_id,
                entry_point=family.entry_point,
                vector_entry_point=family.vector_entry_point,
                kwargs=family.kwargs(plant),
                max_episode_steps=family.max_episode_steps(plant),
                disable_env_checker=False,
            )


def events_id(env_id: str) -> str:
    """The event-level id beside a per-check id: ``"ns/Name-v0"`` -> ``"ns/Name-Events-v0"``.

    :raises ValueError: an id without a ``-vN`` version.
    """
    match = re.fullmatch(r"(.*)-v(\d+)", env_id)
    if match is None:
        raise InvalidInputError(f"{env_id!r} is not an id of the form 'Name-vN'")
    return f"{match.group(1)}-Events-v{match.group(2)}"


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
    """Register a user plant by name and as Gymnasium ids for single and batched environments.

    The id is ``f"{id_prefix}/{env_name}-v{version}"`` (``f"{env_name}-v{version}"`` when
    ``id_prefix`` is None, for ``gymnasium.make("mypkg.module:Name-v0")``).  It has
    ``entry_point`` :data:`ENTRY_POINT` (``gymnasium.make(id)``) and ``vector_entry_point``
    :data:`VECTOR_ENTRY_POINT` (``gymnasium.make_vec(id, num_envs=N,
    vectorization_mode="vector_entry_point")``); both receive ``plant=plant`` (the object) and
    ``env_kwargs``.  The event-level id beside it, :func:`events_id` of it
    (``.../<env_name>-Events-v<version>``), has :data:`EVENTS_ENTRY_POINT` and
    :data:`EVENTS_VECTOR_ENTRY_POINT` with the same keywords.  The name goes into :data:`etc_gym.plants.REGISTRY`, so command-line tools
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

    from etc_gym.envs.config import EnvConfig
    from etc_gym.plants.errors import PlantError
    from etc_gym.plants.numeric import Plant
    from etc_gym.plants.registry import REGISTRY

    if not isinstance(plant, Plant):
        raise InvalidTypeError(
            f"register_plant needs a Plant (see etc_gym.plants.define_plant), got {type(plant).__name__}"
        )
    if REGISTRY.is_builtin(plant.name):
        raise PlantError(f"plant name {plant.name!r} is a built-in plant; give your plant another name")
    if "plant" in env_kwargs:
        raise InvalidInputError("the plant of the id is the plant object given; do not pass plant= in env_kwargs")
    EnvConfig(**env_kwargs)  # validates every setting now, with EnvConfig's messages
    name = env_name_for(plant.name) if env_name is None else env_name
    if not re.fullmatch(r"[A-Za-z][\w.]*", name):
        raise InvalidInputError(
            f"env_name must start with a letter and contain letters, digits, '_' or '.', got {name!r}"
        )
    if id_prefix is not None and not re.fullmatch(r"[\w.:-]+", id_prefix):
        raise InvalidInputError(f"id_prefix must contain only letters, digits, '_', '.', ':' or '-', got {id_prefix!r}")
    integer(version, "version", minimum=0)
    env_id = f"{id_prefix}/{name}-v{version}" if id_prefix else f"{name}-v{version}"
    REGISTRY.register(plant, overwrite=overwrite)
    pairs = (
        (env_id, ENTRY_POINT, VECTOR_ENTRY_POINT),
        (events_id(env_id), EVENTS_ENTRY_POINT, EVENTS_VECTOR_ENTRY_POINT),
    )
    for an_id, entry, vector_entry in pairs:
        if an_id in gym.registry:
            existing = gym.registry[an_id]
            previous = existing.kwargs.get("plant")
            same = (
                existing.entry_point == entry
                and existing.vector_entry_point == vector_entry
                and isinstance(previous, Plant)
                and previous.same_model(plant)
                and {k: v for k, v in existing.kwargs.items() if k != "plant"} == env_kwargs
            )
            if same:
                _USER_IDS[an_id] = plant.name
                continue
            if not overwrite:
                raise InvalidInputError(
                    f"the Gymnasium id {an_id!r} is already registered; choose another or pass overwrite=True"
                )
            del gym.registry[an_id]
        gym.register(
            id=an_id,
            entry_point=entry,
            vector_entry_point=vector_entry,
            kwargs={"plant": plant, **env_kwargs},
            disable_env_checker=False,
        )
        _USER_IDS[an_id] = plant.name
    return env_id


def unregister_plant(env_id: str) -> None:
    """Remove an id made by :func:`register_plant` and its event-level id (and its plant name, if
    no other id uses it).

    :raises KeyError: ``env_id`` was not registered by :func:`register_plant`.
    """
    if env_id not in _USER_IDS:
        raise KeyError(f"{env_id!r} was not registered by register_plant; registered: {sorted(_USER_IDS)}")
    from etc_gym.plants.registry import REGISTRY

    plant_name = _USER_IDS.pop(env_id)
    gym.registry.pop(env_id, None)
    if re.search(r"-Events-v\d+\Z", env_id) is None:
        paired = events_id(env_id)
        if _USER_IDS.get(paired) == plant_name:
            _USER_IDS.pop(paired)
            gym.registry.pop(paired, None)
    if plant_name not in _USER_IDS.values():
        REGISTRY.unregister(plant_name)


def registered_plants() -> dict[str, str]:
    """Ids registered by :func:`register_plant` in this process -> plant name."""
    return dict(_USER_IDS)
