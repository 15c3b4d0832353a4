"""Open-loop certified schedules: the fewest updates a list of update instants needs.

:func:`search_certified_schedules` searches, offline on the nominal model with the environment's
own integrator, for the certified update schedule with the fewest updates from each start (the
beam search of :mod:`etc_gym.baselines.schedules`), then **replays every schedule it found in the
environment** (:class:`~etc_gym.baselines.schedules.ScheduledTrigger` through
:func:`~etc_gym.evaluation.certificate.evaluate_certified`) and reports the replay: its updates,
``D``, ``J`` and breaches are measured exactly as every other trigger's.  A schedule whose replay
differs from the search (another update count, an avoidable breach, a failure) is reported as not
verified, with a :class:`ScheduleWarning`.

**Exact or robust.**  A schedule searched on the exact model (``robust=None``) is an artefact of
exact arithmetic: replayed from a start perturbed in its 9th to 16th digit, or with two RK4
substeps per check, it may breach the certificate, because nothing corrects an open-loop list of
instants.  It is the diagnostic "open-loop schedule (exact model)", never the limit of the
certified comparison (that is the robust receding-horizon planner, a feedback trigger:
:class:`etc_gym.baselines.planner.RobustPlanner`).  With ``robust=Ensemble(...)`` every schedule
is certified for all the ensemble's members (perturbed copies, a finer integrator), and then
**validated on fresh perturbations** it was not searched on (``validation``: by default 32 copies
at ``eps = 1e-6`` from another seed and 4 substeps per check, through
:func:`~etc_gym.evaluation.robustness.check_robustness`); a schedule is reported robust
(:attr:`CertifiedSchedule.robust`) only where that validation replays it without an avoidable
breach or a failure.  Search at a larger radius than the validation's (e.g. ``eps = 1e-5``): an
ensemble at the validation radius itself leaves most schedules breaching on some fresh copy.

Budget and cost: ``width`` partial schedules per level and start, ``candidates`` next update
instants each; a level costs about ``width * candidates`` greedy completions of the rest of the
horizon (or of ``lookahead`` seconds), and there are as many levels as updates in the schedule.
Measured on Example 1 (10 starts, 25 s at 3 ms, compiled loops, one core): width 16 /
candidates 128 about 20 s, width 32 / candidates 128 about 40 s; ``row_steps`` in the result
counts the check periods simulated.  The search is a heuristic: it is never worse than the greedy
certified rule (whose schedule is its first completion) but it does not prove optimality.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from etc_gym.baselines.schedules import ScheduledTrigger, search_schedules
from etc_gym.checks import positive_number
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.rollouts import CertifiedModel, Ensemble, check_rho
from etc_gym.errors import EtcGymWarning, InvalidInputError
from etc_gym.evaluation.certificate import evaluate_certified
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.evaluation.robustness import Perturbation, RobustnessCheck, check_robustness
from etc_gym.evaluation.runner import resolve_initial_states
from etc_gym.plants.numeric import Plant

__all__ = [
    "DEFAULT_CANDIDATES",
    "DEFAULT_VALIDATION",
    "DEFAULT_WIDTH",
    "CertifiedSchedule",
    "CertifiedSchedules",
    "ScheduleWarning",
    "search_certified_schedule",
    "search_certified_schedules",
]

DEFAULT_VALIDATION = Perturbation(copies=32, eps=1e-6, finer=4, seed=7)
"""The fresh perturbations a robust schedule is validated on (a seed no search default uses)."""
DEFAULT_WIDTH = 16
"""Partial schedules kept per level and start."""
DEFAULT_CANDIDATES = 128
"""Next update instants tried per partial schedule."""


class ScheduleWarning(EtcGymWarning):
    """A schedule's replay in the environment differs from what the search predicted."""


@dataclass
class CertifiedSchedule:
    """The best certified schedule found from one start, and its replay.

    :param initial_state: the start.
    :param update_steps: the check instants of the updates (step 0 first).
    :param greedy_updates: updates of the greedy certified schedule from the same start, on the
        exact states (the search's first completion; the ``greedy_certified`` rule decides on
        float32 observations and may differ by an update or so).
    :param verified: the replay made the same updates with no avoidable breach and no failure.
    :param dt: the check period [s].
    :param robust: searched on an ensemble and validated on fresh perturbations without an
        avoidable breach or a failure (False for an exact-model schedule).
    :param validation_breaches: avoidable breaches of the replays from the fresh perturbed copies
        and with the finer integrator (for exact and robust schedules alike: the fragility).
    :param validation_failures: failures of those replays.
    """

    initial_state: np.ndarray
    update_steps: np.ndarray
    greedy_updates: int
    verified: bool
    dt: float
    robust: bool = False
    validation_breaches: int = 0
    validation_failures: int = 0

    @property
    def updates(self) -> int:
        """Updates of the schedule, the one at ``t_0`` included (as :mod:`etc_gym.evaluation.metrics` counts them)."""
        return int(self.update_steps.size)

    @property
    def update_times(self) -> np.ndarray:
        """The update instants [s]."""
        return self.update_steps * self.dt


@dataclass
class CertifiedSchedules:
    """The schedules of :func:`search_certified_schedules` and their replay.

    :param plant: the plant's name.
    :param schedules: one per start, in order.
    :param replay: the replay's :class:`~etc_gym.evaluation.results.EvaluationResult` (the
        certified comparison's row).
    :param settings: the search's settings (``rho``, ``width``, ``candidates``, ``lookahead``, ...).
    :param seconds: wall time of the search (the replay excluded).
    :param row_steps: check periods the search simulated.
    :param validation: the replays from fresh perturbations and with the finer integrator (None
        where ``validation=None`` was given).
    """

    plant: str
    schedules: list[CertifiedSchedule]
    replay: EvaluationResult
    settings: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    row_steps: int = 0
    validation: RobustnessCheck | None = None

    @property
    def label(self) -> str:
        """The row's name: ``"open-loop schedule (robust)"`` or ``"open-loop schedule (exact model)"``."""
        return "open-loop schedule (robust)" if self.settings.get("robust") else "open-loop schedule (exact model)"

    @property
    def updates(self) -> np.ndarray:
        """Updates per start."""
        return np.array([s.updates for s in self.schedules])

    @property
    def greedy_updates(self) -> np.ndarray:
        """Updates of the greedy certified schedule per start."""
        return np.array([s.greedy_updates for s in self.schedules])

    @property
    def verified(self) -> bool:
        """Every schedule replayed as searched."""
        return all(s.verified for s in self.schedules)

    def trigger(self, plant: Plant, config: EnvConfig | None = None) -> ScheduledTrigger:
        """The trigger that replays these schedules (episode ``i`` from start ``i``)."""
        return ScheduledTrigger(plant, [s.update_steps for s in self.schedules], config)

    def to_dict(self) -> dict[str, Any]:
        """Plain data: settings, per start the update steps and counts, and the totals."""
        return {
            "plant": self.plant,
            "settings": self.settings,
            "seconds": self.seconds,
            "row_steps": self.row_steps,
            "verified": self.verified,
            "label": self.label,
            "validation": None if self.validation is None else self.validation.summary(),
            "starts": [
                {
                    "initial_state": s.initial_state.tolist(),
                    "updates": s.updates,
                    "greedy_updates": s.greedy_updates,
                    "update_steps": s.update_steps.tolist(),
                    "verified": s.verified,
                    "robust": s.robust,
                    "validation_breaches": s.validation_breaches,
                    "validation_failures": s.validation_failures,
                }
                for s in self.schedules
            ],
        }


def search_certified_schedules(
    plant: Plant,
    initial_states: np.ndarray | str | int = "reference",
    *,
    rho: float = 0.0,
    config: EnvConfig | None = None,
    width: int = DEFAULT_WIDTH,
    candidates: int = DEFAULT_CANDIDATES,
    lookahead: float | None = None,
    on_unavoidable: str = "update",
    robust: Ensemble | None = None,
    validation: Perturbation | None = DEFAULT_VALIDATION,
    seed: int = 0,
    progress: bool = True,
) -> CertifiedSchedules:
    """The best-known certified schedule from each start, verified by replay (see the module docstring).

    :param plant: the plant.
    :param initial_states: ``(N, n)`` array, an initial-set name or a number of seeded draws
        (as :func:`etc_gym.evaluation.evaluate`).
    :param rho: the certificate's ``rho`` in ``[0, 1)``.
    :param config: the environment's settings (check period, horizon, substeps; the plant's
        task defaults where None); nominal only.
    :param width: partial schedules kept per level and start.
    :param candidates: next update instants tried per partial schedule.
    :param lookahead: end each greedy completion this many seconds after the partial schedule's
        last update (cheaper, e.g. for the MIP's 25000 check periods); None: at the horizon.
    :param on_unavoidable: ``"update"`` (where holding and updating both break the certificate
        the schedule updates, as the shield) or ``"hold"`` (it may hold there).
    :param robust: search on this :class:`~etc_gym.envs.rollouts.Ensemble` (every member keeps the
        certificate; cost about ``robust.size`` times the exact search's); None: the exact model.
    :param validation: replay every schedule from these fresh perturbations and with their finer
        integrator (:func:`~etc_gym.evaluation.robustness.check_robustness`); a robust schedule
        that breaches or fails there is not :attr:`CertifiedSchedule.robust`.  None: no
        validation (then no schedule is reported robust).
    :param seed: seed of the draws when ``initial_states`` is a count.
    :param progress: a progress bar over the search's levels (one update each).
    :raises ValueError: bad settings, a scenario in ``config`` or initial states outside the domain.
    """
    rho = check_rho(rho)
    config = EnvConfig() if config is None else config
    resolved = config.resolved(plant)
    core = EventTriggeredCore(plant, config)
    if not core.nominal:
        raise InvalidInputError("the schedule search simulates the nominal model: give a config without a scenario")
    x0 = resolve_initial_states(plant, initial_states, seed)
    for row in x0:
        core.check_initial_state(row)
    dt, max_steps = float(resolved.dt), resolved.max_steps  # type: ignore[arg-type]
    lookahead_steps = None
    if lookahead is not None:
        seconds = positive_number(lookahead, "lookahead [s]", alternatives="None")
        lookahead_steps = max(1, int(round(seconds / dt)))
    if robust is not None and not isinstance(robust, Ensemble):
        raise InvalidInputError(f"robust must be an Ensemble or None, got {type(robust).__name__}")
    if validation is not None and not isinstance(validation, Perturbation):
        raise InvalidInputError(f"validation must be a Perturbation or None, got {type(validation).__name__}")
    model = CertifiedModel(plant, config, rho=rho, on_unavoidable=on_unavoidable, ensemble=robust)
    bar = tqdm(
        desc=f"schedule search ({plant.name}, {len(x0)} starts)", unit="level", disable=not progress, leave=False
    )

    def report(level: int, best: list[float]) -> None:
        finite = [b for b in best if math.isfinite(b)]
        bar.update(1)
        bar.set_postfix(best=f"{np.mean(finite):.1f}" if finite else "-")

    began = time.perf_counter()
    try:
        found = search_schedules(
            model,
            x0,
            np.full(len(x0), max_steps),
            width=width,
            candidates=candidates,
            lookahead_steps=lookahead_steps,
            progress=report,
        )
    finally:
        bar.close()
    seconds = time.perf_counter() - began
    trigger = ScheduledTrigger(plant, [f.update_steps for f in found], config)
    replay = evaluate_certified(trigger, x0, rho=rho, plant=plant, config=config, seed=seed)
    checked = None
    breaches = np.zeros(len(x0), dtype=np.int64)
    failures = np.zeros(len(x0), dtype=np.int64)
    if validation is not None:
        checked = check_robustness(trigger, plant, x0, rho=rho, config=config, perturbation=validation, seed=seed)
        for k, e in enumerate(checked.perturbed.episodes):
            breaches[k // validation.copies] += e.breaches_avoidable or 0
            failures[k // validation.copies] += int(e.failed)
        for k, e in enumerate(checked.finer.episodes):
            breaches[k] += e.breaches_avoidable or 0
            failures[k] += int(e.failed)
    schedules = []
    for i, (f, episode) in enumerate(zip(found, replay.episodes)):
        ok = (
            not f.failed
            and episode.updates == f.updates
            and not episode.failed
            and (episode.breaches_avoidable or 0) == 0
        )
        if not ok:
            warnings.warn(
                f"{plant.name}: the schedule from start {i} replayed with {episode.updates} updates (searched "
                f"{f.updates}), {episode.breaches_avoidable} avoidable breaches, failed={episode.failed}: not verified",
                ScheduleWarning,
                stacklevel=2,
            )
        is_robust = robust is not None and checked is not None and ok and breaches[i] == 0 and failures[i] == 0
        if robust is not None and checked is not None and not is_robust:
            warnings.warn(
                f"{plant.name}: the robust schedule from start {i} breached {breaches[i]} times and failed "
                f"{failures[i]} times on fresh perturbations: not robust",
                ScheduleWarning,
                stacklevel=2,
            )
        schedules.append(
            CertifiedSchedule(
                x0[i].copy(),
                f.update_steps,
                f.greedy_updates,
                bool(ok),
                dt,
                robust=bool(is_robust),
                validation_breaches=int(breaches[i]),
                validation_failures=int(failures[i]),
            )
        )
    settings = {
        "rho": rho,
        "width": int(width),
        "candidates": int(candidates),
        "lookahead": lookahead,
        "on_unavoidable": on_unavoidable,
        "robust": None if robust is None else dataclasses.asdict(robust),
        "validation": None if validation is None else dataclasses.asdict(validation),
        "dt": dt,
        "horizon": float(resolved.horizon),  # type: ignore[arg-type]
    }
    rule = "robust_schedule" if robust is not None else "exact_schedule"
    replay.policy = {"rule": rule, **{k: settings[k] for k in ("width", "candidates", "lookahead", "robust")}}
    return CertifiedSchedules(
        plant.name, schedules, replay, settings, seconds, found[0].row_steps if found else 0, checked
    )


def search_certified_schedule(
    plant: Plant,
    initial_state: np.ndarray,
    *,
    rho: float = 0.0,
    config: EnvConfig | None = None,
    width: int = DEFAULT_WIDTH,
    candidates: int = DEFAULT_CANDIDATES,
    lookahead: float | None = None,
    on_unavoidable: str = "update",
    robust: Ensemble | None = None,
    validation: Perturbation | None = DEFAULT_VALIDATION,
    progress: bool = True,
) -> CertifiedSchedule:
    """:func:`search_certified_schedules` from one start ``(n,)``: its :class:`CertifiedSchedule`."""
    x0 = np.asarray(initial_state, dtype=float)
    if x0.shape != (plant.n,):
        raise InvalidInputError(f"initial_state for plant {plant.name!r} must have shape ({plant.n},), got {x0.shape}")
    found = search_certified_schedules(
        plant,
        x0[None, :],
        rho=rho,
        config=config,
        width=width,
        candidates=candidates,
        lookahead=lookahead,
        on_unavoidable=on_unavoidable,
        robust=robust,
        validation=validation,
        progress=progress,
    )
    return found.schedules[0]
