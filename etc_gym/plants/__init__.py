"""Plants: the symbolic model, its analysis, the generated numeric functions, the registry of names.

Layer 2 of etc-gym (above :mod:`etc_gym.theory`): a :class:`PlantSpec` (equations) and its
:class:`TaskDefaults` (check period, horizon, initial sets) become a :class:`Plant` (analysis plus
batched functions).  The paper's plants are ``example1``, ``example2`` and ``mip``
(:func:`get_plant`); :func:`define_plant` makes a user plant from sympy expressions.
"""

from etc_gym.plants.analysis import analyze, clear_memory_cache
from etc_gym.plants.cache import cache_dir
from etc_gym.plants.define import define_plant
from etc_gym.plants.numeric import Plant
from etc_gym.plants.record import PlantAnalysis
from etc_gym.plants.registry import BUILTIN_PLANTS, REGISTRY, PlantRegistry, get_plant, resolve_plant
from etc_gym.plants.spec import (
    NoCenterManifoldError,
    NonPolynomialWarning,
    NotHurwitzError,
    PlantError,
    PlantSpec,
    ReducedDynamicsWarning,
    UncontrollableError,
)
from etc_gym.plants.task import TaskDefaults
from etc_gym.theory.center_manifold import NotAnalyticError, ReducedDynamicsDegenerate

__all__ = [
    "BUILTIN_PLANTS",
    "REGISTRY",
    "NoCenterManifoldError",
    "NonPolynomialWarning",
    "NotAnalyticError",
    "NotHurwitzError",
    "Plant",
    "PlantAnalysis",
    "PlantError",
    "PlantRegistry",
    "PlantSpec",
    "ReducedDynamicsDegenerate",
    "ReducedDynamicsWarning",
    "TaskDefaults",
    "UncontrollableError",
    "analyze",
    "cache_dir",
    "clear_memory_cache",
    "define_plant",
    "get_plant",
    "resolve_plant",
]
