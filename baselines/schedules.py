"""Certified update schedules: the nominal model at check instants, a beam search over the next
update instant, and a trigger that replays a schedule.

A *schedule* is the list of check instants (steps ``k``, time ``k dt``) at which the control is
updated; the first is the episode's start (``t_0`` is an event).  It is *certified* when, at every
check instant where it holds, holding keeps the certificate of :mod:`etc_gym.baselines.certified`

    ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``

predicted with the nominal model over one check period (the shield's test, strict), and the state
never leaves the domain.  Where holding breaks it the schedule must update, also where updating
breaks it too (an unavoidable breach: the shield's default ``on_unavoidable="update"``), unless the
search is told that it may hold there (``on_unavoidable="hold"``).

The greedy certified rule holds for as long as holding keeps the certificate and updates at the
first check instant where it does not: the sparsest choice at each check instant, not over an
episode.  Updating *earlier*, at a state whose held value then stays certified for long, can save
updates later.  :func:`search_schedules` looks for such schedules:

* a **node** is a partial schedule ending with an update at step ``k``; holding from there is
  certified up to the first check instant ``m`` where it is not (found by simulation), so the next
  update may be at any ``j`` in ``(k, m]`` (greedy takes ``m``);
* each node has up to ``candidates`` children ``j`` spread evenly over ``(k, m]``, each scored by
  its updates so far plus those of the greedy rule from ``j`` to the end (a complete certified
  schedule, so every score is achieved by a real schedule);
* the ``width`` best children per start are kept per level (one update per level) until every
  node holds certified to the end; the best complete schedule seen is the result.  It is never
  worse than greedy (greedy's own schedule is the first completion).

Cost: per level and start, about ``width * candidates`` greedy completions of the remaining
horizon, i.e. ``width * candidates * levels * steps`` simulated check periods per start (the
levels are the updates of the schedule found); ``lookahead`` ends the completions that many
seconds after the node's last update instead of at the horizon (cheaper; scores then compare
the updates inside a window).  Every start of a batch is searched at once (one array step per
check period for all rows of all starts).

The simulation is the environment's own: the step of :mod:`etc_gym.envs.step` (its RK4 substeps
and ``V``, compiled, :class:`~etc_gym.envs.rollouts.CertifiedModel`) with its check period and
substeps; a schedule replayed in the environment (:class:`ScheduledTrigger`) meets the same states
bit for bit, so the certificate measured there (:func:`etc_gym.evaluation.evaluate_certified`)
agrees with the search's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from etc_gym.baselines.registry import CHECK_INSTANTS, register_rule
from etc_gym.baselines.rules import TriggeringRule
from etc_gym.checks import integer, short_repr
from etc_gym.envs import rollouts  # the module, not its names: the old path schedules.CertifiedModel warns
from etc_gym.envs.config import EnvConfig
from etc_gym.errors import InvalidInputError
from etc_gym.moved import module_getattr
from etc_gym.plants.numeric import Plant

__all__ = [
    "ScheduleSearchResult",
    "ScheduledTrigger",
    "check_schedule",
    "search_schedules",
    "MAX_WIDTH",
    "MAX_CANDIDATES",
]

MAX_WIDTH = 4096
"""Largest beam width of :func:`search_schedules` (partial schedules kept per level and start)."""
MAX_CANDIDATES = 4096
"""Largest number of next update instants tried per partial schedule."""


@dataclass
class ScheduleSearchResult:
    """The best schedule :func:`search_schedules` found from one start.

    :param update_steps: check instants of the updates (steps), increasing; the first is the
        start's own when it updates there.
    :param greedy_steps: the greedy certified schedule from the same start (the search's first completion).
    :param failed: no schedule keeps the state in the domain (both lists then end where it left it).
    :param levels: levels searched (one update each).
    :param row_steps: check periods simulated (the search's cost).
    """

    update_steps: np.ndarray
    greedy_steps: np.ndarray
    failed: bool
    levels: int
    row_steps: int

    @property
    def updates(self) -> int:
        """Updates of the schedule (the start's own included when it updates there)."""
        return int(self.update_steps.size)

    @property
    def greedy_updates(self) -> int:
        """Updates of the greedy certified schedule from the same start."""
        return int(self.greedy_steps.size)


@dataclass
class _Node:
    problem: int
    schedule: tuple[int, ...]  # the update steps so far
    check: int  # the first check instant still to decide
    state: np.ndarray  # the members' states there (E, n)
    held: np.ndarray  # their held inputs there (E, m)
    score: float = math.inf  # updates of schedule + greedy completion
    completion: tuple[int, ...] = ()  # the greedy completion's update steps


def search_schedules(
    model: rollouts.CertifiedModel,
    states: np.ndarray,
    end_steps: Sequence[int] | np.ndarray,
    *,
    start_steps: Sequence[int] | np.ndarray | None = None,
    held_inputs: np.ndarray | None = None,
    width: int = 16,
    candidates: int = 128,
    lookahead_steps: int | None = None,
    progress: Callable[[int, list[float]], None] | None = None,
) -> list[ScheduleSearchResult]:
    """The best certified schedule found by beam search from each of ``states`` (see the module docstring).

    :param model: the simulation and certificate (:class:`~etc_gym.envs.rollouts.CertifiedModel`;
        with an :class:`~etc_gym.envs.rollouts.Ensemble`, every schedule is certified for all
        of its members: a robust open-loop schedule).
    :param states: ``(P, n)`` states at the starts.
    :param end_steps: per start, the check instant where its episode (or window) ends.
    :param start_steps: per start, its check instant (default 0).
    :param held_inputs: ``(P, m)``: the input each start holds, deciding anew at its check instant
        (it may hold or update there); None: each start updates at its check instant (an event).
    :param width: partial schedules kept per level and start (1: greedy over the candidates).
    :param candidates: next update instants tried per partial schedule (at least 2).
    :param lookahead_steps: end the greedy completions of a start's candidates this many check
        periods after the latest candidate update (None: at ``end_steps``); the scores then count
        the updates up to that check, the same for every candidate of the start, and the result is
        the best schedule that reached the end.
    :param progress: called after each level with the level and the best score per start.
    :raises ValueError: bad shapes, width or candidates.
    """
    states = np.atleast_2d(np.asarray(states, dtype=float))
    problems, n = states.shape
    plant = model.plant
    if n != plant.n:
        raise InvalidInputError(f"states must have shape (P, {plant.n}) for plant {plant.name!r}, got {states.shape}")
    width = integer(width, "width", minimum=1, maximum=MAX_WIDTH)
    candidates = integer(candidates, "candidates", minimum=2, maximum=MAX_CANDIDATES)
    if lookahead_steps is not None:
        lookahead_steps = integer(lookahead_steps, "lookahead_steps", minimum=1, maximum=model.config.max_steps)
    start = np.zeros(problems, dtype=np.int64) if start_steps is None else np.asarray(start_steps, dtype=np.int64)
    end = np.asarray(end_steps, dtype=np.int64).reshape(-1)
    if start.shape != (problems,) or end.shape != (problems,) or np.any(end <= start):
        raise InvalidInputError(f"start_steps and end_steps must give each of the {problems} starts a non-empty window")
    sim = model
    row_steps_before = model.row_steps

    def stack(
        nodes: list[_Node], ends: list[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.array([nd.state for nd in nodes]).reshape(len(nodes), size, n),
            np.array([nd.held for nd in nodes]).reshape(len(nodes), size, plant.m),
            np.array([nd.check for nd in nodes], dtype=np.int64),
            np.array([end[nd.problem] for nd in nodes] if ends is None else ends, dtype=np.int64),
        )

    def complete(nodes: list[_Node], failed_before: np.ndarray, ends: list[int] | None = None) -> None:
        """Score ``nodes`` by their schedules plus the greedy rule's updates to ``ends`` (the end)."""
        updates, failed = sim.greedy(*stack(nodes, ends))
        for r, nd in enumerate(nodes):
            nd.completion = tuple(updates[r])
            nd.score = math.inf if failed[r] or failed_before[r] else len(nd.schedule) + len(nd.completion)

    members = model.members(states)  # (P, E, n): one member for the exact model
    size = members.shape[1]
    if held_inputs is None:  # each start is an event: it updates, then decides from the next check
        inputs = model.control(members)
        after, failed0 = model.step(members, inputs)
        roots = [_Node(p, (int(start[p]),), int(start[p]) + 1, after[p], inputs[p]) for p in range(problems)]
    else:  # every member holds the start's input
        held = np.asarray(held_inputs, dtype=float).reshape(problems, 1, plant.m)
        inputs = np.repeat(held, size, axis=1)
        roots = [_Node(p, (), int(start[p]), members[p], inputs[p]) for p in range(problems)]
        failed0 = np.zeros(problems, dtype=bool)
    complete(roots, failed0)  # the greedy schedule of every start: the first complete schedule
    greedy = [np.array(r.schedule + r.completion, dtype=np.int64) for r in roots]
    best = [r.schedule + r.completion for r in roots]
    best_score = np.array([r.score for r in roots], dtype=float)
    beams = [[r] if math.isfinite(r.score) else [] for r in roots]
    levels = 0
    while any(beams):
        levels += 1
        nodes = [nd for beam in beams for nd in beam]
        x, u, check, ends = stack(nodes)
        stops, _ = sim.expand(x, u, check, ends)
        for r, nd in enumerate(nodes):  # holding certified to the end: a complete schedule
            if stops[r] >= ends[r] and len(nd.schedule) < best_score[nd.problem]:
                best_score[nd.problem], best[nd.problem] = len(nd.schedule), nd.schedule
        expanding = [r for r in range(len(nodes)) if stops[r] < ends[r]]
        picks = [
            np.unique(
                np.round(np.linspace(check[r], stops[r], min(candidates, stops[r] - check[r] + 1))).astype(np.int64)
            )
            for r in expanding
        ]
        children: list[_Node] = []
        if expanding:
            on_the_way = sim.states_at(x[expanding], u[expanding], check[expanding], picks)
            parents = [(nodes[r], int(stops[r])) for r in expanding]
            pairs = [
                (nd, stop, j, xj)
                for (nd, stop), js, xs in zip(parents, picks, on_the_way)
                for j, xj in zip(js.tolist(), xs)
            ]
            x_j = np.array([p[3] for p in pairs])
            u_j = model.control(x_j)
            after, failed_j = model.step(x_j, u_j)  # each child's update and its step
            fresh: list[_Node] = []
            fresh_failed: list[bool] = []
            # With a lookahead the completions of one start's children all end at one check, so
            # their counts compare: lookahead_steps after the latest child's update (or the end).
            window: dict[int, int] = {}
            if lookahead_steps is not None:
                for nd, _, j, _ in pairs:
                    window[nd.problem] = max(window.get(nd.problem, 0), j)
                window = {p: int(min(end[p], j + lookahead_steps)) for p, j in window.items()}
            for r, (nd, stop, j, _) in enumerate(pairs):
                child = _Node(nd.problem, nd.schedule + (j,), j + 1, after[r], u_j[r])
                # greedy's own choice: the parent's completion goes on from it (to the same end)
                if lookahead_steps is None and j == stop and nd.completion[:1] == (stop,) and not failed_j[r]:
                    child.completion, child.score = nd.completion[1:], nd.score
                else:
                    fresh.append(child)
                    fresh_failed.append(bool(failed_j[r]))
                children.append(child)
            if fresh:
                ends_fresh = None if lookahead_steps is None else [window[c.problem] for c in fresh]
                complete(fresh, np.array(fresh_failed), ends_fresh)
        beams = [[] for _ in range(problems)]
        by_problem: dict[int, list[_Node]] = {}
        for child in children:
            by_problem.setdefault(child.problem, []).append(child)
        for p, group in by_problem.items():
            group.sort(key=lambda c: (c.score, -c.schedule[-1]))  # ties: the later update
            complete_to_end = lookahead_steps is None or window.get(p) == int(end[p])
            if complete_to_end and group[0].score < best_score[p]:
                best_score[p] = group[0].score
                best[p] = group[0].schedule + group[0].completion
            beams[p] = [c for c in group[:width] if math.isfinite(c.score)]
        if progress is not None:
            progress(levels, best_score.tolist())
    return [
        ScheduleSearchResult(
            update_steps=np.array(best[p], dtype=np.int64),
            greedy_steps=greedy[p],
            failed=not math.isfinite(best_score[p]),
            levels=levels,
            row_steps=sim.row_steps - row_steps_before,
        )
        for p in range(problems)
    ]


def check_schedule(steps: Any, max_steps: int | None = None, where: str = "schedule") -> np.ndarray:
    """``steps`` as an increasing array of check instants starting at 0.

    :raises ValueError: not integers, not increasing, not starting at step 0, or (with
        ``max_steps``) an update at or past the horizon's last check instant ``max_steps - 1``.
    """
    arr = np.asarray(steps)
    if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
        raise InvalidInputError(
            f"{where} must be a non-empty 1-d sequence of integer check instants, got {short_repr(steps)}"
        )
    arr = arr.astype(np.int64)
    if arr[0] != 0:
        raise InvalidInputError(
            f"{where} must start with the update at step 0 (t_0 is an event), got {arr[:3].tolist()}..."
        )
    if np.any(np.diff(arr) <= 0):
        raise InvalidInputError(f"{where} must be strictly increasing")
    if max_steps is not None and arr[-1] >= max_steps:
        raise InvalidInputError(
            f"{where} updates at step {int(arr[-1])}, past the horizon: the last check instant is {max_steps - 1}"
        )
    return arr


@register_rule
class ScheduledTrigger(TriggeringRule):
    """Replays fixed update schedules: in a batch, episode ``i`` updates at the check instants
    ``schedules[i]`` (steps from its start), whatever it observes.

    The evaluators run the episodes of their initial states in order (episode ``i`` from
    ``initial_states[i]``), so ``evaluate(ScheduledTrigger(plant, schedules), initial_states)``
    replays schedule ``i`` from start ``i``.  The recurrent state (``(B, 2)``: episode, step) is
    passed back in by :func:`etc_gym.evaluation.evaluate`; ``state=None`` starts episodes
    ``0..B-1`` at step 0.

    :param plant: the plant.
    :param schedules: one schedule per episode (:func:`check_schedule`: increasing steps from 0).
    :param config: the environment's settings (the plant's defaults where None): the horizon a
        schedule must end within.
    :raises ValueError: a schedule that is not increasing, does not start at 0 or updates past the horizon.
    """

    name = "scheduled"
    monitoring = CHECK_INSTANTS

    def __init__(self, plant: Plant, schedules: Sequence[Any], config: EnvConfig | None = None) -> None:
        super().__init__(plant)
        if isinstance(schedules, np.ndarray) and schedules.ndim == 1:
            schedules = [schedules]
        if len(schedules) == 0:
            raise InvalidInputError("schedules must hold at least one schedule")
        self.max_steps = (EnvConfig() if config is None else config).resolved(plant).max_steps
        self.schedules = [check_schedule(s, self.max_steps, where=f"schedule {i}") for i, s in enumerate(schedules)]
        self._sets = [frozenset(s.tolist()) for s in self.schedules]

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions: 1 where the episode's schedule updates at this step; the state ``(B, 2)``.

        :raises ValueError: more episodes than schedules, or a malformed state.
        """
        _, single = self.decode_observation(observation)
        batch = 1 if single else int(np.shape(observation)[0])
        if state is None:
            episodes, steps = np.arange(batch), np.zeros(batch, dtype=np.int64)
        else:
            arr = np.asarray(state)
            if arr.shape != (batch, 2):
                raise InvalidInputError(f"the scheduled trigger's state must have shape ({batch}, 2), got {arr.shape}")
            episodes, steps = arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64)
        if episode_start is not None and state is not None:
            steps = np.where(np.asarray(episode_start, dtype=bool).reshape(batch), 0, steps)
        if episodes.size and episodes.max() >= len(self.schedules):
            raise InvalidInputError(
                f"{batch} episodes but {len(self.schedules)} schedules: give one schedule per episode"
            )
        actions = np.array([int(k in self._sets[e]) for e, k in zip(episodes.tolist(), steps.tolist())], dtype=np.int64)
        new_state = np.stack([episodes, steps + 1], axis=1)
        return (actions[0] if single else actions), new_state

    def for_episodes(self, index: Sequence[int] | np.ndarray) -> ScheduledTrigger:
        """The trigger whose episode ``k`` replays schedule ``index[k]`` (e.g. every perturbed copy
        of a start replays that start's schedule: :func:`etc_gym.evaluation.check_robustness`).

        :raises ValueError: an index that names no schedule.
        """
        picks = np.asarray(index, dtype=np.int64).reshape(-1)
        if picks.size == 0 or picks.min() < 0 or picks.max() >= len(self.schedules):
            raise InvalidInputError(
                f"index must name schedules 0..{len(self.schedules) - 1}, got {short_repr(np.asarray(index).tolist())}"
            )
        out = ScheduledTrigger.__new__(ScheduledTrigger)
        out.__dict__.update(self.__dict__)
        out.schedules = [self.schedules[i] for i in picks.tolist()]
        out._sets = [self._sets[i] for i in picks.tolist()]
        return out

    def describe(self) -> dict[str, Any]:
        return {"rule": self.name, "schedules": len(self.schedules)}


__getattr__ = module_getattr(__name__)  # the names that moved away warn and resolve (etc_gym.moved.MOVED)
