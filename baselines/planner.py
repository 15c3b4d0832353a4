"""Triggers that decide once per event: a hold chosen at each update, behind the shield.

:class:`HoldTrigger` is the per-check face of a trigger that acts once per update: at each update
it chooses how many check periods to hold (:meth:`HoldTrigger.choose_holds`), proposes the next
update when the hold has run out, and the :class:`~etc_gym.baselines.shield.Shield` it is
forces an earlier update wherever holding would break the certificate (a forced update starts a
new hold, chosen at that instant).  Its recurrent state is the countdown of each episode's hold
(``(B, 3)``: check periods left, whether the hold ends in a re-plan rather than an update, and
the check periods since the episode began), passed back in by :func:`etc_gym.evaluation.evaluate`;
before it chooses, :attr:`HoldTrigger.remaining` holds the check periods left in each deciding
episode (a planner plans no further than the episode's end).

:class:`CertifiedPlanner` (rule ``"certified_planner"``) chooses each hold by planning: from the
state at the update it runs the schedule search of :mod:`etc_gym.baselines.schedules` over a
window of ``lookahead`` seconds on the nominal model and holds until the first update of the best
schedule found (receding horizon).  Where the best schedule needs no further update inside the
window, it holds to the window's end and plans again from there, with the control it holds.
The learned event-level trigger of :mod:`etc_gym.agents` chooses each hold with its network.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from etc_gym.baselines.registry import register_rule
from etc_gym.baselines.schedules import MAX_CANDIDATES, MAX_WIDTH, search_schedules
from etc_gym.baselines.shield import Shield
from etc_gym.checks import integer, positive_number
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.rollouts import CertifiedModel, Ensemble, ShieldError
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

__all__ = ["HoldTrigger", "CertifiedPlanner", "RobustPlanner", "ProposedActions"]


class ProposedActions:
    """A stand-in policy for a shield: it returns the actions set in :attr:`actions` before each
    decision (the proposals of a :class:`HoldTrigger`, the agent's actions in a shielded env)."""

    def __init__(self) -> None:
        self.actions = np.zeros(0, dtype=np.int64)

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        return self.actions, state


class HoldTrigger(Shield):
    """A per-check trigger that chooses a hold at each update, behind the shield (module docstring).

    Subclasses implement :meth:`choose_holds` (and, to plan again where a hold ends without an
    update, :meth:`replan`).

    :param plant: the plant; :param rho: the certificate's ``rho``; :param config: the
        environment's settings (check period, substeps; the plant's task defaults where None).
    """

    name = "hold_trigger"

    def __init__(self, plant: Plant, rho: float = 0.0, config: EnvConfig | None = None) -> None:
        if not isinstance(plant, Plant):
            raise ShieldError(f"plant must be an etc_gym Plant, got {type(plant)!r}")
        super().__init__(ProposedActions(), plant, rho=rho, config=config)
        self.decisions = 0
        self.remaining = np.zeros(0, dtype=np.int64)
        """Check periods left in each episode :meth:`choose_holds` or :meth:`replan` decides for."""

    def choose_holds(self, observation: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Holds for episodes that update at this check instant (raw observations ``(k, d)``):
        check periods until the next update (``>= 1``), and where the hold ends in a re-plan
        instead of an update (bool)."""
        raise NotImplementedError

    def replan(self, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For episodes whose hold ended in a re-plan: update now (bool), the next hold, re-plan flags."""
        count = observation.shape[0]
        return np.ones(count, dtype=bool), np.ones(count, dtype=np.int64), np.zeros(count, dtype=bool)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions for one observation ``(d,)`` (shape ``()``) or a batch ``(B, d)`` (``(B,)``) and
        the new ``(B, 3)`` state (countdown, re-plan flag, check periods elapsed); ``state=None`` or
        ``episode_start`` starts an episode: an update at this check instant.

        :raises ShieldError: an observation of another length.
        :raises ValueError: a state of the wrong shape.
        """
        obs = np.asarray(observation)
        d = self.codec.dim
        if obs.ndim not in (1, 2) or obs.shape[-1] != d:
            raise ShieldError(
                f"{self.name} for plant {self.plant.name!r}: observation must have shape ({d},) or (B, {d}), got {obs.shape}"
            )
        single = obs.ndim == 1
        batch = obs.reshape(-1, d)
        rows = batch.shape[0]
        countdown, replan = np.zeros(rows, dtype=np.int64), np.zeros(rows, dtype=bool)
        elapsed = np.zeros(rows, dtype=np.int64)
        if state is not None:
            arr = np.asarray(state)
            if arr.shape != (rows, 3):
                raise InvalidInputError(f"{self.name}: state must have shape ({rows}, 3), got {arr.shape}")
            countdown, replan, elapsed = arr[:, 0].astype(np.int64), arr[:, 1].astype(bool), arr[:, 2].astype(np.int64)
        if episode_start is not None:
            start = np.asarray(episode_start, dtype=bool).reshape(rows)
            countdown, replan = np.where(start, 0, countdown), replan & ~start
            elapsed = np.where(start, 0, elapsed)
        left = np.maximum(1, int(self.config.max_steps) - elapsed)  # type: ignore[arg-type]
        due = countdown <= 0
        proposed = due.astype(np.int64)
        next_countdown = countdown - 1
        next_replan = replan.copy()
        again = np.flatnonzero(due & replan)
        if again.size:  # a hold that ended in a re-plan: plan from here with the control held
            self.remaining = left[again]
            update, hold, flag = self.replan(batch[again])
            proposed[again] = update.astype(np.int64)
            keep = ~update
            next_countdown[again[keep]] = hold[keep] - 1
            next_replan[again[keep]] = flag[keep]
        self.policy.actions = proposed
        actions = np.asarray(Shield.predict(self, batch)[0]).reshape(rows)
        updated = np.flatnonzero(actions)
        if updated.size:
            self.remaining = left[updated]
            hold, flag = self.choose_holds(batch[updated], deterministic)
            hold = np.asarray(hold, dtype=np.int64).reshape(updated.size)
            if np.any(hold < 1):
                raise InvalidInputError(f"{self.name}: holds must be at least one check period, got {hold.min()}")
            next_countdown[updated] = hold - 1
            next_replan[updated] = np.asarray(flag, dtype=bool).reshape(updated.size)
            self.decisions += int(updated.size)
        new_state = np.stack([next_countdown, next_replan.astype(np.int64), elapsed + 1], axis=1)
        return (actions[0] if single else actions), new_state


class PlanningTrigger(HoldTrigger):
    """A hold trigger that plans its holds on the model: it counts the holds planned and the time
    spent planning (:attr:`planning_cost`), for both planners."""

    def __init__(self, plant: Plant, rho: float = 0.0, config: EnvConfig | None = None) -> None:
        super().__init__(plant, rho=rho, config=config)
        self.planning_seconds = 0.0

    def reset_counters(self) -> None:
        super().reset_counters()
        self.decisions = 0
        self.planning_seconds = 0.0

    @property
    def planning_cost(self) -> dict[str, float]:
        """Holds planned (``decisions``, re-plans included), the seconds spent planning and their
        ratio, since the counters were last reset (:func:`etc_gym.evaluation.evaluate_certified`
        resets them)."""
        per = self.planning_seconds / self.decisions if self.decisions else math.nan
        return {"decisions": self.decisions, "planning_seconds": self.planning_seconds, "seconds_per_decision": per}


@register_rule
class CertifiedPlanner(PlanningTrigger):
    """The certified planner: at each update, plan the next update instants with the nominal model
    (a schedule search over ``lookahead`` seconds from the current state) and hold until the first
    of them, behind the shield (see the module docstring).

    Cost per decision: a search of ``width * candidates`` greedy completions per level over the
    window (:mod:`etc_gym.baselines.schedules`); :attr:`planning_seconds` and :attr:`decisions`
    add up what the planner spent.

    :param plant: the plant.
    :param lookahead: the planning window [s] (None: ``LOOKAHEAD_CHECKS`` check periods).
    :param width: partial schedules kept per level; :param candidates: next update instants tried each.
    :param rho: the certificate's ``rho``; :param config: the environment's settings (check period,
        substeps; the plant's task defaults where None).
    :raises ValueError: a non-positive lookahead (or one past the episode), width or candidates
        (or more than :data:`~etc_gym.baselines.schedules.MAX_WIDTH` /
        :data:`~etc_gym.baselines.schedules.MAX_CANDIDATES`).
    """

    name = "certified_planner"
    LOOKAHEAD_CHECKS = 2000
    """The default window in check periods (6 s at Example 1's 3 ms)."""

    def __init__(
        self,
        plant: Plant,
        lookahead: float | None = None,
        width: int = 4,
        candidates: int = 16,
        rho: float = 0.0,
        config: EnvConfig | None = None,
    ) -> None:
        super().__init__(plant, rho=rho, config=config)
        horizon = float(self.config.horizon)  # type: ignore[arg-type]
        if lookahead is None:
            lookahead = min(self.LOOKAHEAD_CHECKS * self.dt, horizon)
        self.lookahead = positive_number(lookahead, "lookahead", maximum=horizon)
        self.window = max(2, int(round(self.lookahead / self.dt)))
        self.width = integer(width, "width", minimum=1, maximum=MAX_WIDTH)
        self.candidates = integer(candidates, "candidates", minimum=2, maximum=MAX_CANDIDATES)
        self.model = CertifiedModel(plant, self.config, rho=self.rho)

    def _plan(self, observation: np.ndarray, held: bool) -> list[np.ndarray]:
        decoded = self.codec.decode(observation)
        x = np.asarray(decoded.state, dtype=float)
        inputs = self.model.control(np.asarray(decoded.held_state, dtype=float)) if held else None
        began = time.perf_counter()
        found = search_schedules(
            self.model,
            x,
            np.minimum(self.window, self.remaining),
            held_inputs=inputs,
            width=self.width,
            candidates=self.candidates,
        )
        self.planning_seconds += time.perf_counter() - began
        if held:
            self.decisions += x.shape[0]
        return [f.update_steps for f in found]

    def choose_holds(self, observation: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        holds, replans = [], []
        windows = np.minimum(self.window, self.remaining)
        for steps, window, left in zip(self._plan(observation, held=False), windows.tolist(), self.remaining.tolist()):
            holds.append(int(steps[1]) if steps.size > 1 else window)  # steps[0] == 0: the update now
            replans.append(steps.size <= 1 and window < left)  # at the episode's end: no re-plan
        return np.array(holds, dtype=np.int64), np.array(replans, dtype=bool)

    def replan(self, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        update, holds, replans = [], [], []
        for steps, left in zip(self._plan(observation, held=True), self.remaining.tolist()):
            now = steps.size > 0 and steps[0] == 0
            update.append(now)
            if now:  # the hold after it is chosen by choose_holds at this update
                holds.append(1)
                replans.append(False)
            elif steps.size:
                holds.append(int(steps[0]))
                replans.append(False)
            else:
                holds.append(min(self.window, left))
                replans.append(self.window < left)
        return np.array(update, dtype=bool), np.array(holds, dtype=np.int64), np.array(replans, dtype=bool)

    def describe(self) -> dict[str, Any]:
        return {
            "rule": self.name,
            "rho": self.rho,
            "lookahead": self.lookahead,
            "width": self.width,
            "candidates": self.candidates,
        }


@register_rule
class RobustPlanner(PlanningTrigger):
    """The robust receding-horizon planner: at each update, plan the next update instant on an
    ensemble around the current state and hold until it, behind the shield.

    The ensemble (:class:`~etc_gym.envs.rollouts.Ensemble`): the observed state, ``copies``
    perturbed copies of relative size ``eps`` in seeded directions, and (``fine_integrator``) the
    state integrated with twice the environment's substeps; each member takes its control from its
    own state at an update, and a hold is allowed only where it keeps the certificate for every
    member (:func:`etc_gym.envs.loops.plan_rows`).  Every allowed next update instant ``j`` after
    the update (every ``stride``-th; ``candidates`` of them at most) is scored by its updates over
    the next ``lookahead`` seconds (the update at ``j`` and the greedy certified rule after it, on
    the ensemble); the fewest win, ties going to the later ``j``.  A hold certified to the window's
    end is held to it, and the planner plans again there (updating).  Because it plans again from
    the state it meets at each update, its count does not hang on the model being exact (the
    best-known *open-loop* schedules do: :mod:`etc_gym.evaluation.schedule`), so it is the limit a
    feedback trigger can reach (the certified tables divide by it).

    Cost per decision: at most ``candidates`` greedy completions of ``lookahead`` seconds, on
    ``1 + copies + fine_integrator`` members (each about one step of the plant per check period),
    a completion stopped as soon as it cannot beat the best so far.  The defaults are the exact
    model (no copies, no finer integrator): measured on a shared 2-core machine, Example 1's paper
    starts need 8.0 updates at about 25 ms per decision (7.96 from 8 perturbed copies per start at
    ``eps = 1e-6``, 8.2 with 2 RK4 substeps; 0 breaches); the MIP's paper start over 50 s 549
    updates at about 130 ms per decision, 609 at about 11 ms with its default ``candidates=64``.
    An ensemble costs updates and time (an earlier, horizon-unaware window: 2 copies at
    ``eps = 1e-6`` 9.2 updates at about 250 ms per decision; 8 copies and the finer integrator
    10.8 at about 1.1 s): docs/certified.md.

    :param plant: the plant; :param lookahead: the planning window [s] (None: half the horizon,
        at most :data:`LOOKAHEAD_CHECKS` check periods); :param candidates: next update instants
        tried at most (None: the plant's ``TaskDefaults.planner_candidates``, and every allowed
        instant where that is None); :param copies: perturbed copies; :param eps: their relative
        size; :param fine_integrator: add the finer integrator's member; :param seed: the
        copies' directions; :param rho: the certificate's ``rho``; :param config: the environment's
        settings (check period, substeps, horizon; the plant's task defaults where None).
    :raises ValueError: a non-positive lookahead (or one past the episode), a bad ensemble, or
        ``candidates`` below 1.
    """

    name = "robust_planner"
    LOOKAHEAD_CHECKS = 4000
    """The longest default window in check periods (12 s at Example 1's 3 ms)."""

    def __init__(
        self,
        plant: Plant,
        lookahead: float | None = None,
        candidates: int | None = None,
        copies: int = 0,
        eps: float = 0.0,
        fine_integrator: bool = False,
        seed: int = 0,
        rho: float = 0.0,
        config: EnvConfig | None = None,
    ) -> None:
        super().__init__(plant, rho=rho, config=config)
        horizon = float(self.config.horizon)  # type: ignore[arg-type]
        if lookahead is None:
            lookahead = min(0.5 * horizon, self.LOOKAHEAD_CHECKS * self.dt)
        self.lookahead = positive_number(lookahead, "lookahead", maximum=horizon)
        self.window = max(2, int(round(self.lookahead / self.dt)))
        if candidates is None:  # the plant's default (None there: every allowed instant)
            candidates = plant.task.planner_candidates
        self.candidates = (
            None if candidates is None else integer(candidates, "candidates", minimum=1, maximum=MAX_CANDIDATES)
        )
        self.ensemble = Ensemble(copies=copies, eps=eps, fine_integrator=fine_integrator, seed=seed)
        self.model = CertifiedModel(plant, self.config, rho=self.rho, ensemble=self.ensemble)

    def _plan(self, observation: np.ndarray, held: bool) -> tuple[np.ndarray, np.ndarray]:
        """Next update instants from the decoded states (after an update now, or ``held``: going
        on with the held control, 0 = update now) and whether each ends at its window (which is
        the episode's end where that comes first)."""
        decoded = self.codec.decode(observation)
        x = np.asarray(decoded.state, dtype=float)
        inputs = self.model.control(np.asarray(decoded.held_state, dtype=float)) if held else None
        windows = np.minimum(self.window, self.remaining)
        began = time.perf_counter()
        if self.candidates is None:
            holds, _ = self.model.plan(x, windows, held_inputs=inputs)
        else:  # every stride-th instant of the window, about `candidates` of them
            holds = np.empty(x.shape[0], dtype=np.int64)
            strides = np.maximum(1, -(-windows // self.candidates))
            for stride in np.unique(strides).tolist():
                rows = np.flatnonzero(strides == stride)
                holds[rows], _ = self.model.plan(
                    x[rows], windows[rows], stride, held_inputs=None if inputs is None else inputs[rows]
                )
        self.planning_seconds += time.perf_counter() - began
        if held:  # a re-plan without an update (updates are counted where they happen)
            self.decisions += x.shape[0]
        return holds, holds >= windows

    def choose_holds(self, observation: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        holds, to_window = self._plan(observation, held=False)
        return holds, to_window & (holds < self.remaining)  # at the episode's end: no re-plan

    def replan(self, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        holds, to_window = self._plan(observation, held=True)
        update = holds == 0  # the next hold is then chosen by choose_holds, at this update
        return update, np.maximum(holds, 1), to_window & ~update & (holds < self.remaining)

    def describe(self) -> dict[str, Any]:
        return {
            "rule": self.name,
            "rho": self.rho,
            "lookahead": self.lookahead,
            "candidates": self.candidates,
            "copies": self.ensemble.copies,
            "eps": self.ensemble.eps,
            "fine_integrator": self.ensemble.fine_integrator,
        }
