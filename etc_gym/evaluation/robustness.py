"""Whether a trigger's certified figures survive what an exact model does not know.

A count that moves when a start is perturbed in its 16th digit, or when the integrator takes two
substeps instead of one, is an artefact of the arithmetic, not a property of the trigger.
:func:`check_robustness` evaluates a trigger twice more, exactly as
:func:`~etc_gym.evaluation.certificate.evaluate_certified` evaluates it from the starts:

* **perturbed starts**: ``copies`` copies of every start, ``x0 + eps |x0| d_k`` with seeded unit
  directions ``d_k`` (:meth:`etc_gym.envs.rollouts.Ensemble.perturb`; default 8 copies at
  ``eps = 1e-6``);
* **a finer integrator**: the environment integrates ``finer`` times the substeps per check
  period (default 2: two RK4 substeps where the environment takes one) while the trigger keeps
  the model it was made with.

Each gives the updates per episode, the breaches (avoidable, at updates) and the failures.  A
feedback trigger behind the shield keeps 0 avoidable breaches in both by construction; an
open-loop schedule (:class:`~etc_gym.baselines.schedules.ScheduledTrigger`, replayed from each
copy of its start: :meth:`~etc_gym.baselines.schedules.ScheduledTrigger.for_episodes`) need not,
and a row that breaches or fails under either is :attr:`RobustnessCheck.flagged`.

Cost: ``copies + 1`` evaluations' worth of episodes (the copies run side by side in one batch).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from etc_gym.checks import integer, positive_number
from etc_gym.envs.config import MAX_SUBSTEPS, EnvConfig
from etc_gym.envs.rollouts import Ensemble
from etc_gym.errors import InvalidInputError
from etc_gym.evaluation.certificate import evaluate_certified
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.plants.numeric import Plant
from etc_gym.protocols import Trigger

__all__ = ["Perturbation", "RobustnessCheck", "check_robustness", "perturbed_starts"]


@dataclass(frozen=True)
class Perturbation:
    """What :func:`check_robustness` changes.

    :param copies: perturbed copies per start (at least 1).
    :param eps: their relative size (``0 < eps <= 0.01``).
    :param finer: the finer integrator's substeps per check, as a multiple of the environment's
        (at least 2).
    :param seed: the copies' directions.
    :raises ValueError: a setting outside those ranges (``eps < 0``, 0 copies, ``finer = 1``, ...).
    """

    copies: int = 8
    eps: float = 1e-6
    finer: int = 2
    seed: int = 1

    def __post_init__(self) -> None:
        integer(self.copies, "copies (perturbed copies per start)", minimum=1, maximum=256)
        positive_number(self.eps, "eps (the copies' relative size)", maximum=0.01)
        integer(self.finer, "finer (the finer integrator's substeps, a multiple of the environment's)", minimum=2)
        integer(self.seed, "seed", minimum=0, maximum=2**63 - 1)


def perturbed_starts(starts: np.ndarray, perturbation: Perturbation) -> np.ndarray:
    """``perturbation.copies`` copies of every start, start by start: ``(P * copies, n)`` (the
    copies of start 0 first)."""
    x = np.atleast_2d(np.asarray(starts, dtype=float))
    ensemble = Ensemble(copies=perturbation.copies, eps=perturbation.eps, seed=perturbation.seed)
    return ensemble.perturb(x).reshape(-1, x.shape[1])


@dataclass
class RobustnessCheck:
    """The outcome of :func:`check_robustness`.

    :param perturbed: the evaluation from the perturbed starts (``copies`` episodes per start).
    :param finer: the evaluation from the starts with the finer integrator.
    :param perturbation: the settings.
    :param updates: the updates per episode of the evaluation from the starts themselves (to
        compare with), if given.
    """

    perturbed: EvaluationResult
    finer: EvaluationResult
    perturbation: Perturbation
    updates: float = math.nan

    @property
    def flagged(self) -> bool:
        """An avoidable breach or a failure under either change."""
        return any(_breaches(r) or r.aggregate["failures"] for r in (self.perturbed, self.finer))

    def summary(self) -> dict[str, Any]:
        """Updates per episode, avoidable breaches, breaches at updates and failures under each
        change; the largest change of a start's updates over its copies."""
        out: dict[str, Any] = {"settings": dataclasses.asdict(self.perturbation), "flagged": self.flagged}
        for name, result in (("perturbed", self.perturbed), ("finer", self.finer)):
            agg = result.aggregate
            out[name] = {
                "updates_mean": agg["updates_mean"],
                "breaches_avoidable": _breaches(result),
                "breaches_at_updates": int(agg.get("breaches_at_updates") or 0),
                "failures": int(agg["failures"]),
                "episodes": len(result.episodes),
            }
        counts = np.array([e.updates for e in self.perturbed.episodes]).reshape(-1, self.perturbation.copies)
        out["perturbed"]["updates_spread_max"] = int((counts.max(axis=1) - counts.min(axis=1)).max())
        return out


def _breaches(result: EvaluationResult) -> int:
    return int(result.aggregate.get("breaches_avoidable") or 0)


def check_robustness(
    trigger: Trigger,
    plant: Plant,
    starts: np.ndarray,
    *,
    rho: float = 0.0,
    config: EnvConfig | None = None,
    perturbation: Perturbation | None = None,
    seed: int = 0,
    updates: float = math.nan,
) -> RobustnessCheck:
    """The trigger from perturbed copies of ``starts`` and with a finer integrator (module docstring).

    :param trigger: a feedback trigger, or a per-start one with ``for_episodes(index)`` (episode
        ``k`` of the new trigger behaves as episode ``index[k]`` of the old: a schedule replayed
        from every copy of its start).
    :param starts: ``(P, n)``, in the order the trigger's episodes expect.
    :param config: the environment's settings (the plant's task defaults where None).
    :param seed: the evaluations' seed (scenarios).
    :param updates: the trigger's updates per episode from the starts themselves, kept for the report.
    :raises ValueError: bad settings (:class:`Perturbation`) or starts outside the domain.
    """
    perturbation = Perturbation() if perturbation is None else perturbation
    if not isinstance(perturbation, Perturbation):
        raise InvalidInputError(f"perturbation must be a Perturbation, got {type(perturbation).__name__}")
    x0 = np.atleast_2d(np.asarray(starts, dtype=float))
    config = EnvConfig() if config is None else config
    resolved = config.resolved(plant)
    substeps = int(resolved.substeps) * perturbation.finer  # type: ignore[arg-type]
    if substeps > MAX_SUBSTEPS:
        raise InvalidInputError(f"the finer integrator would take {substeps} substeps; at most {MAX_SUBSTEPS}")
    copies = perturbed_starts(x0, perturbation)
    index = np.repeat(np.arange(x0.shape[0]), perturbation.copies)
    for_episodes = getattr(trigger, "for_episodes", None)
    repeated = for_episodes(index) if callable(for_episodes) else trigger
    perturbed = evaluate_certified(repeated, copies, rho=rho, plant=plant, config=config, seed=seed)
    finer_config = dataclasses.replace(config, substeps=substeps)
    finer = evaluate_certified(trigger, x0, rho=rho, plant=plant, config=finer_config, seed=seed)
    return RobustnessCheck(perturbed, finer, perturbation, float(updates))
