"""The paper's plants, each defined once as a symbolic :class:`PlantSpec`."""

from __future__ import annotations

from collections.abc import Callable

from etc_gym.plants.example1 import example1_spec
from etc_gym.plants.example2 import example2_spec
from etc_gym.plants.mip import mip_spec
from etc_gym.plants.numeric import Plant, build_plant
from etc_gym.plants.symbolic import PlantAnalysis, PlantError, PlantSpec, analyze

__all__ = [
    "PLANT_SPECS",
    "Plant",
    "PlantAnalysis",
    "PlantError",
    "PlantSpec",
    "analyze",
    "build_plant",
    "get_plant",
    "get_spec",
    "register_spec",
]

PLANT_SPECS: dict[str, Callable[[], PlantSpec]] = {
    "example1": example1_spec,
    "example2": example2_spec,
    "mip": mip_spec,
}
"""Factories of the known plants, by name (user plants are added by :func:`register_spec`)."""

_USER_SPECS: dict[str, PlantSpec] = {}
_BUILTIN_SPECS: dict[str, PlantSpec] = {}


def register_spec(spec: PlantSpec) -> None:
    """Make a user-defined plant known by ``spec.name`` (to :func:`get_plant` and the envs).

    :raises ValueError: if the name is one of the built-in plants'.
    """
    if spec.name in PLANT_SPECS:
        raise ValueError(f"plant name {spec.name!r} is taken by a built-in plant; choose another name")
    _USER_SPECS[spec.name] = spec


def get_spec(name: str) -> PlantSpec:
    """The :class:`PlantSpec` called ``name``.

    :raises ValueError: for an unknown name, listing the known ones.
    """
    if name in _USER_SPECS:
        return _USER_SPECS[name]
    if name not in PLANT_SPECS:
        known = sorted([*PLANT_SPECS, *_USER_SPECS])
        raise ValueError(f"unknown plant {name!r}; known plants: {known}")
    if name not in _BUILTIN_SPECS:  # building the sympy model costs up to 0.3 s: do it once
        _BUILTIN_SPECS[name] = PLANT_SPECS[name]()
    return _BUILTIN_SPECS[name]


def get_plant(name: str, manifold_order: int | None = None) -> Plant:
    """The numeric :class:`Plant` called ``name`` (analysis cached)."""
    return build_plant(get_spec(name), manifold_order)
