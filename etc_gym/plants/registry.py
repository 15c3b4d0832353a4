"""The one registry of plant names: the paper's plants and the user plants registered by name.

Everything inside etc-gym passes :class:`~etc_gym.plants.numeric.Plant` objects; a name is looked
up here only at the boundary (``gymnasium.make`` kwargs, the command line, a trigger file's
plant field), through :func:`get_plant` or :func:`resolve_plant`.
"""

from __future__ import annotations

import warnings

from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.analysis_checks import quiet_expansion
from etc_gym.plants.builtin import BuiltinPlant, builtin_plants
from etc_gym.plants.errors import NonPolynomialWarning, PlantError
from etc_gym.plants.numeric import Plant
from etc_gym.plants.snapshot import builtin_plant

__all__ = ["PlantRegistry", "REGISTRY", "BUILTIN_PLANTS", "BuiltinPlant", "get_plant", "resolve_plant"]


BUILTIN_PLANTS: dict[str, BuiltinPlant] = builtin_plants()
"""The paper's plants by name, each declared by its module in :mod:`etc_gym.plants.builtin` (its
model, task defaults, training settings and drawing: :class:`BuiltinPlant`)."""


class PlantRegistry:
    """Plant names -> plants.  Built-in plants are built on first use (sympy work), once.

    A built-in plant comes from its snapshot where one is cached (:mod:`etc_gym.plants.snapshot`:
    no sympy), and its documented Taylor expansion (the MIP's) does not warn.

    :param builtins: name -> how to make each built-in plant (read live: a plant that
        :func:`etc_gym.plants.builtin.discover` adds to :data:`BUILTIN_PLANTS` is known at once).
    """

    def __init__(self, builtins: dict[str, BuiltinPlant]) -> None:
        self._factories = builtins
        self._user: dict[str, Plant] = {}
        self._plants: dict[tuple[str, int | None], Plant] = {}

    def names(self) -> list[str]:
        """Every known plant name (built-in first)."""
        return [*self._factories, *sorted(self._user)]

    def is_builtin(self, name: str) -> bool:
        """True for the paper's plants."""
        return name in self._factories

    def register(self, plant: Plant, *, overwrite: bool = False) -> None:
        """Make a user plant known by ``plant.name``.

        Registering the same model again is a no-op.

        :raises PlantError: the name is a built-in plant's, or another model has it (unless ``overwrite``).
        """
        if not isinstance(plant, Plant):
            raise InvalidTypeError(
                f"register needs a Plant (see etc_gym.plants.define_plant), got {type(plant).__name__}"
            )
        name = plant.name
        if name in self._factories:
            raise PlantError(
                f"plant name {name!r} is a built-in plant ({sorted(self._factories)}); give your plant another name"
            )
        previous = self._user.get(name)
        if previous is not None and not previous.same_model(plant) and not overwrite:
            raise PlantError(
                f"a different plant is already registered as {name!r}; rename yours or pass overwrite=True"
            )
        self._user[name] = plant
        for key in [key for key in self._plants if key[0] == name]:
            del self._plants[key]

    def unregister(self, name: str) -> None:
        """Forget a user plant (built-in plants cannot be removed).

        :raises KeyError: ``name`` is not a registered user plant.
        """
        if name not in self._user:
            raise KeyError(f"{name!r} is not a registered user plant; registered: {sorted(self._user)}")
        del self._user[name]
        for key in [key for key in self._plants if key[0] == name]:
            del self._plants[key]

    def get(self, name: str, manifold_order: int | None = None) -> Plant:
        """The plant called ``name``, with default manifold order ``manifold_order`` (the spec's if None).

        :raises ValueError: for an unknown name, listing the known ones.
        """
        if not isinstance(name, str):
            raise InvalidTypeError(f"a plant name must be a string, got {type(name).__name__}")
        key = (name, None if manifold_order is None else int(manifold_order))
        plant = self._plants.get(key)
        if plant is not None:
            return plant
        if name in self._user:
            base = self._user[name]
        elif name in self._factories:
            built = self._plants.get((name, None))
            if built is None:
                parts = self._factories[name]
                with warnings.catch_warnings():  # the built-in plants' expansions are documented
                    warnings.filterwarnings("ignore", category=NonPolynomialWarning)
                    built = builtin_plant(name, parts.spec, parts.task)
                quiet_expansion(built.spec)  # other orders of its analysis do not warn either
                built.pickle_by_name(get_plant, name)
                self._plants[(name, None)] = built
            base = built
        else:
            raise InvalidInputError(f"unknown plant {name!r}; known plants: {self.names()}")
        plant = self._plants[key] = base.with_manifold_order(manifold_order)
        return plant


REGISTRY = PlantRegistry(BUILTIN_PLANTS)
"""The process's plant registry."""


def get_plant(name: str, manifold_order: int | None = None) -> Plant:
    """The plant called ``name`` (``"example1"``, ``"example2"``, ``"mip"`` or a registered user plant).

    :raises ValueError: for an unknown name, listing the known ones.
    """
    return REGISTRY.get(name, manifold_order)


def resolve_plant(plant: str | Plant, manifold_order: int | None = None) -> Plant:
    """``plant`` itself (with ``manifold_order`` if given) or the plant of that name.

    :raises TypeError: for anything else than a name or a :class:`Plant`.
    """
    if isinstance(plant, Plant):
        return plant.with_manifold_order(manifold_order)
    if isinstance(plant, str):
        return get_plant(plant, manifold_order)
    raise InvalidTypeError(f"plant must be a Plant or a plant name, got {type(plant).__name__}")
