"""Plants: the symbolic model, its analysis, the generated numeric functions, the registry of names.

Layer 2 of etc-gym (above :mod:`etc_gym.theory`): a :class:`PlantSpec` (equations) and its
:class:`TaskDefaults` (check period, horizon, initial sets) become a :class:`Plant` (analysis plus
batched functions).  The paper's plants are ``example1``, ``example2`` and ``mip``
(:func:`get_plant`); :func:`define_plant` makes a user plant from sympy expressions (its optional settings grouped in
:class:`PlantDomain`, :class:`ModelDetails`, :class:`AnalysisChoices` and :class:`TaskChoices`).  The names
below are imported on first use, and sympy only when symbolic work is done (a built-in plant whose
analysis and kernels are cached is built without it: :mod:`etc_gym.plants.snapshot`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from etc_gym._lazy import lazy_exports

if TYPE_CHECKING:
    from etc_gym.plants.analysis import analyze, clear_memory_cache
    from etc_gym.plants.cache import cache_dir
    from etc_gym.plants.define import AnalysisChoices, ModelDetails, PlantDomain, TaskChoices, define_plant
    from etc_gym.plants.errors import (
        NoCenterManifoldError,
        NonPolynomialWarning,
        NotHurwitzError,
        PlantError,
        ReducedDynamicsWarning,
        UncontrollableError,
    )
    from etc_gym.plants.numeric import Plant
    from etc_gym.plants.record import PlantAnalysis
    from etc_gym.plants.registry import BUILTIN_PLANTS, REGISTRY, PlantRegistry, get_plant, resolve_plant
    from etc_gym.plants.spec import PlantSpec
    from etc_gym.plants.task import TaskDefaults
    from etc_gym.theory.center_manifold import ReducedDynamicsDegenerate
    from etc_gym.theory.taylor import NotAnalyticError

_EXPORTS = {
    "AnalysisChoices": "etc_gym.plants.define",
    "ModelDetails": "etc_gym.plants.define",
    "PlantDomain": "etc_gym.plants.define",
    "TaskChoices": "etc_gym.plants.define",
    "BUILTIN_PLANTS": "etc_gym.plants.registry",
    "REGISTRY": "etc_gym.plants.registry",
    "NoCenterManifoldError": "etc_gym.plants.errors",
    "NonPolynomialWarning": "etc_gym.plants.errors",
    "NotAnalyticError": "etc_gym.theory.taylor",
    "NotHurwitzError": "etc_gym.plants.errors",
    "Plant": "etc_gym.plants.numeric",
    "PlantAnalysis": "etc_gym.plants.record",
    "PlantError": "etc_gym.plants.errors",
    "PlantRegistry": "etc_gym.plants.registry",
    "PlantSpec": "etc_gym.plants.spec",
    "ReducedDynamicsDegenerate": "etc_gym.theory.center_manifold",
    "ReducedDynamicsWarning": "etc_gym.plants.errors",
    "TaskDefaults": "etc_gym.plants.task",
    "UncontrollableError": "etc_gym.plants.errors",
    "analyze": "etc_gym.plants.analysis",
    "cache_dir": "etc_gym.plants.cache",
    "clear_memory_cache": "etc_gym.plants.analysis",
    "define_plant": "etc_gym.plants.define",
    "get_plant": "etc_gym.plants.registry",
    "resolve_plant": "etc_gym.plants.registry",
}

__all__ = [
    "AnalysisChoices",
    "ModelDetails",
    "PlantDomain",
    "TaskChoices",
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

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
