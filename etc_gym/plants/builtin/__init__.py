"""The built-in plants: one module each in this package, found by looking.

A module of this package is a built-in plant when it defines ``PLANT``, a :class:`BuiltinPlant`:
its equations (``spec``), its task defaults (``task``), the name of its Gymnasium ids, its PPO
training settings and, if it has one, its drawing.  Everything else is derived from it: the
plant's name in :data:`etc_gym.plants.REGISTRY`, its ids (:data:`etc_gym.envs.registration.ID_FAMILIES`),
its hyperparameters (:mod:`etc_gym.agents.hyperparams`), the RL Zoo's ``ppo.yml`` and its
renderer.  Adding a built-in plant is adding one module here (``docs/tutorials/add_a_plant.md``).

Importing this package imports no plant; :func:`builtin_plants` imports the modules on first
use (plain data and functions: no sympy until a spec is built).
"""

from __future__ import annotations

import importlib
import pkgutil
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from etc_gym.errors import InvalidInputError

if TYPE_CHECKING:
    from etc_gym.plants.spec import PlantSpec
    from etc_gym.plants.task import TaskDefaults

__all__ = ["BuiltinPlant", "builtin_plants", "discover"]


@dataclass(frozen=True)
class BuiltinPlant:
    """Everything etc-gym knows about one built-in plant, declared in its module as ``PLANT``.

    Calling it gives the model and the task defaults, ``(spec, task)``.

    :param name: the plant's name (``get_plant(name)``, ``gymnasium.make(..., plant=name)``).
    :param env_name: the name part of its Gymnasium ids: ``etc_gym/<env_name>-v0``,
        ``etc_gym/<env_name>-Train-v0`` (with ``ppo``), ``etc_gym/<env_name>-Events-v0``.
    :param spec: builds the symbolic model (:class:`~etc_gym.plants.spec.PlantSpec`; sympy work).
    :param task: builds the task defaults (:class:`~etc_gym.plants.task.TaskDefaults`; plain numbers).
    :param ppo: the keywords of :class:`etc_gym.agents.hyperparams.PPOHyperparams` (all but
        ``plant``) of the plant's trigger deciding at every check instant; its ``update_cost``
        and ``train_env`` are the settings of the ``-Train-v0`` id.  None: the generic
        defaults, and no ``-Train-v0`` id.
    :param ppo_events: the same for the event-level trigger (``decisions="event"``).
    :param imitation: the keywords of :class:`etc_gym.agents.hyperparams.imitation.ImitationSettings`
        (all but ``plant``) of the event-level trigger learned from a planner (None: the generic ones).
    :param renderer: ``"module:Class"`` of a :class:`etc_gym.envs.rendering.Renderer` subclass
        that draws the plant (None: the generic states-and-error panels).
    """

    name: str
    env_name: str
    spec: Callable[[], PlantSpec]
    task: Callable[[], TaskDefaults]
    ppo: Mapping[str, Any] | None = field(default=None, repr=False)
    ppo_events: Mapping[str, Any] | None = field(default=None, repr=False)
    imitation: Mapping[str, Any] | None = field(default=None, repr=False)
    renderer: str | None = None

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[a-z][a-z0-9_]*", self.name):
            raise InvalidInputError(f"a built-in plant's name is lower case letters, digits and '_', got {self.name!r}")
        if not re.fullmatch(r"[A-Za-z][\w.]*", self.env_name):
            raise InvalidInputError(
                f"env_name must start with a letter (letters, digits, '_', '.'), got {self.env_name!r}"
            )
        for label, settings in (("ppo", self.ppo), ("ppo_events", self.ppo_events)):
            if settings is not None and not {"update_cost", "train_env"} <= set(settings):
                raise InvalidInputError(f"{self.name}: {label} must give at least update_cost and train_env")
        if self.imitation is not None and "ppo" not in self.imitation:
            raise InvalidInputError(f"{self.name}: imitation must give at least ppo (the learner's settings)")

    def __call__(self) -> tuple[PlantSpec, TaskDefaults]:
        return self.spec(), self.task()

    @property
    def train_settings(self) -> dict[str, Any] | None:
        """The environment settings of the ``-Train-v0`` id (the per-check trigger's
        ``train_env`` and ``update_cost``), or None without ``ppo``."""
        if self.ppo is None:
            return None
        return {**self.ppo["train_env"], "update_cost": self.ppo["update_cost"]}


_FOUND: dict[str, BuiltinPlant] = {}


def discover() -> dict[str, BuiltinPlant]:
    """Import every module of this package (its ``__path__``) not yet seen and collect its ``PLANT``.

    Called by :func:`builtin_plants` on first use; call it again after adding a folder to this
    package's ``__path__``.  The modules are taken in name order.

    :raises ValueError: two modules declaring the same plant name, or a ``PLANT`` that is not a
        :class:`BuiltinPlant`.
    """
    seen = {module for module in _MODULES}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if info.name in seen or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        _MODULES.append(info.name)
        plant = getattr(module, "PLANT", None)
        if plant is None:
            continue
        if not isinstance(plant, BuiltinPlant):
            raise InvalidInputError(f"{module.__name__}.PLANT must be a BuiltinPlant, got {type(plant).__name__}")
        if plant.name in _FOUND:
            raise InvalidInputError(f"{module.__name__} declares plant {plant.name!r}, already declared elsewhere")
        _FOUND[plant.name] = plant
    return _FOUND


_MODULES: list[str] = []


def builtin_plants() -> dict[str, BuiltinPlant]:
    """The built-in plants by name, in module-name order (the live mapping: :func:`discover` adds to it)."""
    if not _MODULES:
        discover()
    return _FOUND
