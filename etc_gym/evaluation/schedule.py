"""The best-known certified schedule: the limit row of the certified comparison.

:func:`search_certified_schedules` searches, offline and on the nominal model with the
environment's own integrator, for the certified update schedule with the fewest updates from each
start (the beam search of :mod:`etc_gym.baselines.schedules`), then **replays every schedule it
found in the environment** (:class:`~etc_gym.baselines.schedules.ScheduledTrigger` through
:func:`~etc_gym.evaluation.certificate.evaluate_certified`) and reports the replay: its updates,
``D``, ``J`` and breaches are measured exactly as every other trigger's.  A schedule whose replay
differs from the search (another update count, an avoidable breach, a failure) is reported as not
verified, with a :class:`ScheduleWarning`.

Budget and cost: ``width`` partial schedules per level and start, ``candidates`` next update
instants each; a level costs about ``width * candidates`` greedy completions of the rest of the
horizon (or of ``lookahead`` seconds), and there are as many levels as updates in the schedule.
Measured on Example 1 (10 starts, 25 s at 3 ms, compiled loops, one core): width 16 /
candidates 128 about 20 s, width 32 / candidates 128 about 40 s; ``row_steps`` in the result
counts the check periods simulated.  The search is a heuristic: it is never worse than the greedy
certified rule (whose schedule is its first completion) but it does not prove optimality.
"""

from __future__ import annotations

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
from etc_gym.envs.rollouts import CertifiedModel, check_rho
from etc_gym.errors import EtcGymWarning, InvalidInputError
from etc_gym.evaluation.certificate import evaluate_certified
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.evaluation.runner import resolve_initial_states
from etc_gym.plants.numeric import Plant

__all__ = [
    "DEFAULT_CANDIDATES",
    "DEFAULT_WIDTH",
    "CertifiedSchedule",
    "CertifiedSchedules",
    "ScheduleWarning",
    "search_certified_schedule",
    "search_certified_schedules",
]

BREACH_RTOL = 1e-9
"""The evaluator's relative tolerance of a breach, which ``on_unavoidable="hold"`` allows for."""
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
    """

    initial_state: np.ndarray
    update_steps: np.ndarray
    greedy_updates: int
    verified: bool
    dt: float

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
    """

    plant: str
    schedules: list[CertifiedSchedule]
    replay: EvaluationResult
    settings: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    row_steps: int = 0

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
            "starts": [
                {
                    "initial_state": s.initial_state.tolist(),
                    "updates": s.updates,
                    "greedy_updates": s.greedy_updates,
                    "update_steps": s.update_steps.tolist(),
                    "verified": s.verified,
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
    model = CertifiedModel(plant, config, rho=rho, on_unavoidable=on_unavoidable, rtol=BREACH_RTOL)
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
        schedules.append(CertifiedSchedule(x0[i].copy(), f.update_steps, f.greedy_updates, bool(ok), dt))
    settings = {
        "rho": rho,
        "width": int(width),
        "candidates": int(candidates),
        "lookahead": lookahead,
        "on_unavoidable": on_unavoidable,
        "dt": dt,
        "horizon": float(resolved.horizon),  # type: ignore[arg-type]
    }
    replay.policy = {"rule": "best_known_schedule", **{k: settings[k] for k in ("width", "candidates", "lookahead")}}
    return CertifiedSchedules(plant.name, schedules, replay, settings, seconds, found[0].row_steps if found else 0)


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
        progress=progress,
    )
    return found.schedules[0]
