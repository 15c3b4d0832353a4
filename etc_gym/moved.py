"""Names that moved: one table from the old import path to the new one (as Gymnasium's table of
renamed wrappers), so that old code keeps working and learns where each name lives now.

A module a name moved out of ends with ``__getattr__ = module_getattr(__name__)``: Python calls it
only for a name the module does not have, and it looks the name up in :data:`MOVED`, warns with a
:class:`MovedNameWarning` ("``etc_gym.baselines.events.EventLevelEnv`` moved to
``etc_gym.envs.event_env.EventLevelEnv``") and returns the object from its new home.  A module that
was removed is a stub of a few lines that does only that.  A name in :data:`REMOVED` has no new home:
asking for it raises an ``AttributeError`` that says what to use instead; any other missing name
raises the usual ``AttributeError`` naming the module.

The table holds strings only (this module is at the bottom of the layers and imports nothing of
etc-gym above :mod:`etc_gym.errors`); a new home is imported when an old path is used.

>>> import warnings
>>> from etc_gym.envs.event_env import EventLevelEnv
>>> with warnings.catch_warnings(record=True) as caught:
...     warnings.simplefilter("always")
...     from etc_gym.baselines.events import EventLevelEnv as old
>>> old is EventLevelEnv, str(caught[0].message)
(True, 'etc_gym.baselines.events.EventLevelEnv moved to etc_gym.envs.event_env.EventLevelEnv; import it from there')
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable
from typing import Any

from etc_gym.errors import EtcGymWarning

__all__ = ["MOVED", "REMOVED", "MovedNameWarning", "moved_attribute", "module_getattr"]


class MovedNameWarning(EtcGymWarning, DeprecationWarning):
    """An old import path of etc-gym was used; the message names the new one (the old path will go)."""


_EVENT_GRID = ("DEFAULT_FRACTION_CHOICES", "DEFAULT_HOLD_CHOICES", "hold_choices", "fraction_choices")
_EVENT_ENV_SPLIT = {  # the event-level env's action grid, decision inputs and frames in modules of their own
    **{n: "event_grid" for n in (*_EVENT_GRID, "MAX_HOLD_CHOICES", "check_grid", "edge_choices", "fraction_holds")},
    "frame_window": "event_frames",
}
_ROLLOUTS = ("CertifiedModel", "certified_hold_limits", "lookahead_holds", "ON_UNAVOIDABLE")
_PLANT_ERRORS = (
    "NoCenterManifoldError",
    "NotHurwitzError",
    "UncontrollableError",
    "NonPolynomialWarning",
    "ReducedDynamicsWarning",
)

MOVED: dict[str, str] = {
    # the event-level env beside the other envs (the step rewrite)
    **{
        f"etc_gym.baselines.events.{n}": f"etc_gym.envs.event_env.{n}" for n in ("EventLevelEnv", "EventLevelVectorEnv")
    },
    **{f"etc_gym.baselines.events.{n}": f"etc_gym.envs.event_grid.{n}" for n in (*_EVENT_GRID, "HOLD_MODES")},
    "etc_gym.baselines.events.decision_inputs": "etc_gym.envs.event_inputs.decision_inputs",
    **{f"etc_gym.envs.event_env.{n}": f"etc_gym.envs.{home}.{n}" for n, home in _EVENT_ENV_SPLIT.items()},
    # the shield, the certificate and the rollouts each in the module that defines them
    "etc_gym.baselines.certified.Shield": "etc_gym.baselines.shield.Shield",
    "etc_gym.baselines.certified.find_core": "etc_gym.baselines.shield.find_core",
    "etc_gym.baselines.certified.ShieldError": "etc_gym.envs.rollouts.ShieldError",
    "etc_gym.baselines.certified.check_rho": "etc_gym.envs.rollouts.check_rho",
    "etc_gym.baselines.certified.certificate": "etc_gym.baselines.nominal.certificate",
    **{f"etc_gym.baselines.schedules.{n}": f"etc_gym.envs.rollouts.{n}" for n in _ROLLOUTS},
    # the batch state of the envs, its step and the compiled loops
    **{
        f"etc_gym.envs.core.{n}": f"etc_gym.envs.batch.{n}"
        for n in ("BatchState", "StepOutput", "validate_actions", "RESET_OPTIONS")
    },
    "etc_gym.envs.reward.REWARD_TERMS": "etc_gym.envs.step.REWARD_TERMS",
    # the observation's encoding beside the step (etc_gym.envs.step under 600 lines)
    **{
        f"etc_gym.envs.step.{n}": f"etc_gym.envs.step_observation.{n}"
        for n in ("LOG_FLOOR", "LOG_LOW", "LOG_HIGH", "log10_values", "log_features", "write_observation")
    },
    "etc_gym.envs.jit.jit_threads": "etc_gym.variables.jit_threads",
    # names imported from a module that does not define them (issue 29: no silent re-exports)
    **{f"etc_gym.plants.spec.{n}": f"etc_gym.plants.errors.{n}" for n in _PLANT_ERRORS},
    "etc_gym.plants.analysis.quiet_expansion": "etc_gym.plants.analysis_checks.quiet_expansion",
    "etc_gym.theory.center_manifold.NotAnalyticError": "etc_gym.theory.taylor.NotAnalyticError",
    "etc_gym.theory.center_manifold.homogeneous_part": "etc_gym.theory.taylor.homogeneous_part",
    "etc_gym.agents.trigger.DECISIONS": "etc_gym.agents.learned.DECISIONS",
    "etc_gym.agents.trigger.HAZARD_THRESHOLD": "etc_gym.agents.learned.HAZARD_THRESHOLD",
    "etc_gym.agents.trigger.TRIGGER_FORMAT": "etc_gym.agents.serialization.trigger_file.TRIGGER_FORMAT",
    "etc_gym.agents.checkpoint.CHECKPOINT_FORMAT": "etc_gym.agents.serialization.checkpoint_file.CHECKPOINT_FORMAT",
    # the command line a package, one module per command (and check_output_folder where it is defined)
    "etc_gym.cli.check_output_folder": "etc_gym.atomic.check_output_folder",
    "etc_gym.cli.ALLOW_PICKLE_HELP": "etc_gym.cli.common.ALLOW_PICKLE_HELP",
    "etc_gym.cli.run_folder": "etc_gym.cli.train.run_folder",
    "etc_gym.cli.certified_report": "etc_gym.cli.report.certified_report",
}
"""Old dotted path -> new dotted path of every name that moved and still exists."""

_COMPILED = "numba is required and every step runs compiled: see etc_gym.envs.compiled"
_REWARD = "the reward of a step is written once, in etc_gym.envs.step (reward_terms, REWARD_TERMS)"

REMOVED: dict[str, str] = {
    "etc_gym.envs.core.SingleEpisode": "a batch of one runs the same compiled step as any batch "
    "(etc_gym.envs.batch.BatchState with one row)",
    "etc_gym.baselines.certified.PENDING_ROWS": "the shield counts unavoidable breaches as it decides",
    **{
        f"etc_gym.envs.reward.{n}": _REWARD for n in ("reward_terms", "error_term", "error_term_one", "error_term_rows")
    },
    **{
        f"etc_gym.envs.jit.{n}": _COMPILED
        for n in (
            "JIT_SETTINGS",
            "jit_requested",
            "jit_available",
            "use_threads",
            "nominal_step",
            "shield_decisions",
            "shield_predictions",
            "store_log_features",
        )
    },
}
"""Old dotted path -> what to use instead, for names that are gone."""


def moved_attribute(module: str, name: str) -> Any:
    """The object ``module.name`` moved to, with a :class:`MovedNameWarning` naming its new path.

    :param module: the old module's dotted name (``__name__`` of the caller).
    :param name: the attribute asked for.
    :raises AttributeError: for a removed name (saying what to use instead) or a name that never
        moved (naming the module).
    """
    old = f"{module}.{name}"
    new = MOVED.get(old)
    if new is None:
        if old in REMOVED:
            raise AttributeError(f"{old} was removed: {REMOVED[old]}")
        homes = sorted({path.rpartition(".")[0] for key, path in MOVED.items() if key.rpartition(".")[0] == module})
        hint = f" (names moved from it to {', '.join(homes)})" if homes else ""
        raise AttributeError(f"module {module!r} has no attribute {name!r}{hint}")
    warnings.warn(f"{old} moved to {new}; import it from there", MovedNameWarning, stacklevel=3)
    home, _, attribute = new.rpartition(".")
    return getattr(importlib.import_module(home), attribute)


def module_getattr(module: str) -> Callable[[str], Any]:
    """The module ``__getattr__`` of ``module`` (its ``__name__``) that serves its moved names."""

    def __getattr__(name: str) -> Any:
        return moved_attribute(module, name)

    return __getattr__
