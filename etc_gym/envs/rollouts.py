"""Rollouts of the nominal step from given states: what the certified triggers plan with.

:class:`CertifiedModel` is the environment's step on the nominal model at check instants (the
very functions of :mod:`etc_gym.envs.step`, compiled: :mod:`etc_gym.envs.loops`) with the
certificate ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``: holding is *allowed* at a check
instant where it keeps the certificate over the next check period (:func:`~etc_gym.envs.step.hold_test`)
and the state stays in the domain.  Its rollouts run many rows at once, each to its own end:

* :meth:`CertifiedModel.expand`: hold while allowed, and stop at the first check where it is not;
* :meth:`CertifiedModel.greedy`: the greedy certified rule (update where holding is not allowed);
* :meth:`CertifiedModel.states_at`: the states on the way of a hold;
* :func:`certified_hold_limits`: the longest allowed hold after an update (the greedy rule's next hold);
* :func:`lookahead_holds`: a fraction of it, and the certified hold one update later.

Used by the schedule search and the planner (:mod:`etc_gym.baselines.schedules`,
:mod:`etc_gym.baselines.planner`) and the event-level environment (:mod:`etc_gym.envs.event_env`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from etc_gym.checks import integer, positive_integer, real_number
from etc_gym.envs.compiled import CompiledPlant, compiled_plant
from etc_gym.envs.config import MAX_SUBSTEPS, EnvConfig
from etc_gym.envs.step import StepSettings
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant

__all__ = [
    "ON_UNAVOIDABLE",
    "Ensemble",
    "CertifiedModel",
    "certified_hold_limits",
    "lookahead_holds",
    "following_holds",
    "check_rho",
    "ShieldError",
]

ON_UNAVOIDABLE = ("update", "hold")
"""What a schedule does where holding and updating both break the certificate."""


class ShieldError(InvalidInputError):
    """Bad input to a certified trigger: rho, a policy without ``predict``, or a plant / environment mismatch."""


def check_rho(rho: Any) -> float:
    """``rho`` as a float in ``[0, 1)``.

    :raises ShieldError: for anything else (also NaN, booleans and strings).
    """
    return real_number(rho, "rho", minimum=0.0, maximum=1.0, high_open=True, error=ShieldError)


@dataclass(frozen=True)
class Ensemble:
    """How a plan is made robust to what an exact model does not know: its members are the nominal
    state, ``copies`` perturbed copies ``x + eps |x| d_k`` (``d_k`` unit directions drawn once from
    ``seed``), and with ``fine_integrator`` the nominal state integrated with twice the substeps.
    Each member takes its control from its own state at an update; a hold is allowed where it is
    allowed for every member.  ``Ensemble()`` (no copies, no finer integrator) is the exact model.

    :raises ValueError: a negative ``copies`` or ``eps``, or ``copies`` without a positive ``eps``.
    """

    copies: int = 0
    eps: float = 0.0
    fine_integrator: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        integer(self.copies, "copies", minimum=0, maximum=MAX_COPIES)
        real_number(self.eps, "eps", minimum=0.0, maximum=1.0)
        integer(self.seed, "seed", minimum=0, maximum=2**63 - 1)
        if self.copies and self.eps == 0.0:
            raise InvalidInputError("copies need a positive eps (the relative size of their perturbation)")
        if not isinstance(self.fine_integrator, bool):
            raise InvalidTypeError(f"fine_integrator must be True or False, got {self.fine_integrator!r}")

    @property
    def size(self) -> int:
        """Members: the nominal state, the copies and the finer integrator's."""
        return 1 + self.copies + int(self.fine_integrator)

    def directions(self, n: int) -> np.ndarray:
        """The copies' unit directions, ``(copies, n)`` (the same for a seed)."""
        d = np.random.default_rng(self.seed).standard_normal((self.copies, n))
        return d / np.linalg.norm(d, axis=1, keepdims=True).clip(1e-300)

    def perturb(self, x: np.ndarray) -> np.ndarray:
        """The copies of states ``x`` (``(P, n)``): ``(P, copies, n)``, ``x + eps |x| d_k``."""
        x = np.asarray(x, dtype=float)
        scale = self.eps * np.linalg.norm(x, axis=1)
        return x[:, None, :] + scale[:, None, None] * self.directions(x.shape[1])[None]


MAX_COPIES = 256
"""Most perturbed copies an :class:`Ensemble` may have."""


class CertifiedModel:
    """The environment's nominal step at check instants and the certificate, on batches of plans.

    A plan's states are ``(P, n)`` for the exact model, or ``(P, E, n)``: one state per member of
    the :class:`Ensemble` (:meth:`members` makes them from the plans' states).

    :param plant: the plant (its nominal model is simulated).
    :param config: the environment's settings (check period, substeps; the plant's task defaults
        where None): the same the environment runs with.
    :param rho: the certificate's ``rho`` in ``[0, 1)``.
    :param on_unavoidable: ``"update"`` (where holding breaks the certificate a schedule updates,
        as the shield does) or ``"hold"`` (it may hold where updating would break it too).
    :param rtol: relative tolerance of "updating would keep it" for ``on_unavoidable="hold"``.
    :param ensemble: the members of a robust plan (:class:`Ensemble`; None: the exact model).
    :raises ValueError: bad ``rho``, ``on_unavoidable`` or ``rtol``.
    """

    def __init__(
        self,
        plant: Plant,
        config: EnvConfig | None = None,
        *,
        rho: float = 0.0,
        on_unavoidable: str = "update",
        rtol: float = 0.0,
        ensemble: Ensemble | None = None,
    ) -> None:
        if not isinstance(plant, Plant):
            raise InvalidTypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
        config = EnvConfig() if config is None else config
        if not isinstance(config, EnvConfig):
            raise InvalidTypeError(f"config must be an EnvConfig, got {type(config).__name__}")
        if on_unavoidable not in ON_UNAVOIDABLE:
            raise InvalidInputError(f"on_unavoidable must be one of {ON_UNAVOIDABLE}, got {on_unavoidable!r}")
        if ensemble is not None and not isinstance(ensemble, Ensemble):
            raise InvalidTypeError(f"ensemble must be an Ensemble or None, got {type(ensemble).__name__}")
        self.plant = plant
        self.config = config.resolved(plant)
        self.rho = check_rho(rho)
        self.on_unavoidable = on_unavoidable
        self.rtol = real_number(rtol, "rtol", minimum=0.0)
        self.ensemble = Ensemble() if ensemble is None else ensemble
        self.settings: StepSettings = self.config.step_settings(plant, rho=self.rho)
        fine_substeps = min(2 * int(self.config.substeps), MAX_SUBSTEPS)
        self.fine_settings: StepSettings = replace(self.config, substeps=fine_substeps).step_settings(
            plant, rho=self.rho
        )
        size = self.ensemble.size
        self.fine = tuple(e >= 1 + self.ensemble.copies for e in range(size))
        """Per member, whether it runs with the finer integrator."""
        self._like = ((0.0,) * plant.n,) * size, ((0.0,) * plant.m,) * size, (0.0,) * size
        self.dt = self.settings.dt
        self.substeps = self.settings.substeps
        self.row_steps = 0
        """Check periods simulated by the rollouts so far, per plan (the search's cost)."""
        self._loops: CompiledPlant | None = None

    @property
    def loops(self) -> CompiledPlant:
        """The plant's compiled loops."""
        if self._loops is None:
            self._loops = compiled_plant(self.plant)
        return self._loops

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_loops"] = None
        return state

    # -- members ---------------------------------------------------------------------------------
    def members(self, x: np.ndarray) -> np.ndarray:
        """The members' states of plans at states ``x`` (``(P, n)``): ``(P, E, n)``."""
        x = _rows(x, self.plant.n)
        out = np.repeat(x[:, None, :], self.ensemble.size, axis=1)
        if self.ensemble.copies:
            out[:, 1 : 1 + self.ensemble.copies] = self.ensemble.perturb(x)
        return out

    def _ensembles(self, x: np.ndarray, width: int) -> np.ndarray:
        """``x`` as ``(P, E, width)``: a plan's members as given, or (``(P, width)``) one plan per row
        whose members are all that row (an input held by every member)."""
        arr = np.asarray(x, dtype=float)
        if arr.ndim == 3:
            return np.ascontiguousarray(arr)
        arr = _rows(arr, width)
        return np.ascontiguousarray(np.repeat(arr[:, None, :], self.ensemble.size, axis=1))

    # -- one check period ------------------------------------------------------------------------
    def control(self, x: np.ndarray) -> np.ndarray:
        """``K(x)`` of every state (``(..., n)`` -> ``(..., m)``): the value an update computes."""
        arr = np.asarray(x, dtype=float)
        flat = _rows(arr, self.plant.n)
        out = np.empty((flat.shape[0], self.plant.m))
        self.loops.control_rows(flat, self.settings, out)
        return out.reshape(arr.shape[:-1] + (self.plant.m,))

    def lyapunov(self, x: np.ndarray) -> np.ndarray:
        """``V(x)`` of every state (``(..., n)`` -> ``(...)``)."""
        arr = np.asarray(x, dtype=float)
        flat = _rows(arr, self.plant.n)
        out = np.empty(flat.shape[0])
        self.loops.lyapunov_rows(flat, self.settings, out)
        return out.reshape(arr.shape[:-1])

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One check period with ``u`` held, as the environment's step computes it: the new states
        and where a state left the domain (or became non-finite).  For ensembles ``(P, E, n)``
        every member runs with its own integrator, and a plan fails where a member does."""
        arr = np.asarray(x, dtype=float)
        if arr.ndim == 3:
            out = np.empty_like(arr)
            failed = np.zeros(arr.shape[0], dtype=bool)
            for e in range(arr.shape[1]):
                settings = self.fine_settings if self.fine[e] else self.settings
                out[:, e], member_failed = self._advance(arr[:, e], np.asarray(u)[:, e], settings)
                failed |= member_failed
            return out, failed
        return self._advance(arr, u, self.settings)

    def _advance(self, x: np.ndarray, u: np.ndarray, settings: StepSettings) -> tuple[np.ndarray, np.ndarray]:
        x = _rows(x, self.plant.n)
        u = _rows(u, self.plant.m)
        rows = x.shape[0]
        out, cost = np.empty_like(x), np.empty(rows)
        failed, non_finite = np.empty(rows, dtype=bool), np.empty(rows, dtype=bool)
        self.loops.advance_rows(x, u, settings, out, cost, failed, non_finite)
        return out, failed

    # -- rollouts --------------------------------------------------------------------------------
    def _hold(
        self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray, greedy: bool, cap: int = 256
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        xe, ue = self._ensembles(x, self.plant.n), self._ensembles(u, self.plant.m)
        rows = xe.shape[0]
        start, end = np.ascontiguousarray(start, dtype=np.int64), np.ascontiguousarray(end, dtype=np.int64)
        stop, failed = np.empty(rows, dtype=np.int64), np.empty(rows, dtype=bool)
        counts = np.zeros(rows, dtype=np.int64)
        steps = np.empty((rows, cap if greedy else 1), dtype=np.int64)
        self.loops.hold_rows(
            xe, ue, start, end, greedy, self.settings, self.fine_settings, self.fine, *self._like,
            self.on_unavoidable == "hold", self.rtol, stop, failed, counts, steps,
        )  # fmt: skip
        done = np.where(stop < end, stop - start + 1, end - start)
        self.row_steps += int(done.sum())
        if greedy and counts.max(initial=0) > cap:  # more updates than room: those rows again, with room
            again = np.flatnonzero(counts > cap)
            self.row_steps -= int(done[again].sum())
            redo = self._hold(xe[again], ue[again], start[again], end[again], True, int(counts.max()))
            stop[again], failed[again], counts[again] = redo[0], redo[1], redo[2]
            wide = np.empty((rows, redo[3].shape[1]), dtype=np.int64)
            wide[:, :cap] = steps
            wide[again] = redo[3]
            steps = wide
        return stop, failed, counts, steps

    def expand(self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per plan, the first check from ``start`` where holding ``u`` is not allowed (``end`` if
        none) and whether a state left the domain on the way."""
        stop, failed, _, _ = self._hold(x, u, start, end, greedy=False)
        return stop, failed

    def greedy(
        self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray
    ) -> tuple[list[list[int]], np.ndarray]:
        """Per plan, the greedy rule's update steps from ``start`` to ``end`` and whether it failed."""
        _, failed, counts, steps = self._hold(x, u, start, end, greedy=True)
        return [steps[r, : counts[r]].tolist() for r in range(steps.shape[0])], failed

    def states_at(self, x: np.ndarray, u: np.ndarray, start: np.ndarray, picks: list[np.ndarray]) -> list[np.ndarray]:
        """Per plan, the states at the checks ``picks[r]`` (increasing, from ``start[r]``) holding
        ``u``: ``(len(picks[r]), n)``, or ``(len(picks[r]), E, n)`` for ensembles ``(P, E, n)``."""
        ensemble = np.asarray(x).ndim == 3
        xe, ue = self._ensembles(x, self.plant.n), self._ensembles(u, self.plant.m)
        rows, size, n = xe.shape
        width = max(len(p) for p in picks)
        grid = np.zeros((rows, width), dtype=np.int64)
        counts = np.array([len(p) for p in picks], dtype=np.int64)
        for r, p in enumerate(picks):
            grid[r, : len(p)] = p
        out = np.full((rows, width, size, n), np.nan)
        self.loops.states_at_rows(
            xe, ue, np.ascontiguousarray(start, dtype=np.int64), grid, counts, self.settings, self.fine_settings,
            self.fine, *self._like[:2], out,
        )  # fmt: skip
        return [out[r, : counts[r]] if ensemble else out[r, : counts[r], 0] for r in range(rows)]

    def certified_holds(self, x: np.ndarray, window: int) -> np.ndarray:
        """Per plan, the longest allowed hold after an update at its states, in check periods (at
        least 1, at most ``window``)."""
        window = positive_integer(window, "window")
        xe = self._ensembles(x, self.plant.n) if np.asarray(x).ndim == 3 else self.members(x)
        out = np.empty(xe.shape[0], dtype=np.int64)
        self.loops.certified_hold_rows(xe, window, self.settings, self.fine_settings, self.fine, *self._like, out)
        return out

    def plan(
        self, x: np.ndarray, windows: np.ndarray | int, stride: int = 1, held_inputs: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The receding-horizon planner's next update instant from each plan's states (its members
        made by :meth:`members`), over ``windows`` check periods, every ``stride``-th instant tried
        (:func:`etc_gym.envs.loops.plan_rows`): ``(holds, scores)``.  Without ``held_inputs`` the
        plan updates now and ``holds`` are the check periods to its next update (at least 1); with
        them (``(P, m)``, held by every member) it may go on holding, and a hold of 0 means
        "update now".  A hold equal to its window: holding is certified to the window's end."""
        stride = positive_integer(stride, "stride")
        xe = self.members(x)
        update_now = held_inputs is None
        inputs = np.zeros((xe.shape[0], self.plant.m)) if held_inputs is None else held_inputs
        ue = self._ensembles(inputs, self.plant.m)
        windows = np.ascontiguousarray(np.broadcast_to(np.asarray(windows, dtype=np.int64), (xe.shape[0],)))
        holds, scores = np.empty(xe.shape[0], dtype=np.int64), np.empty(xe.shape[0], dtype=np.int64)
        self.loops.plan_rows(
            xe, ue, windows, stride, update_now, self.settings, self.fine_settings, self.fine, *self._like, holds,
            scores,
        )  # fmt: skip
        return holds, scores


def _rows(values: np.ndarray, width: int) -> np.ndarray:
    """``values`` as a C-ordered float64 ``(B, width)`` array."""
    return np.ascontiguousarray(np.asarray(values, dtype=float).reshape(-1, width))


def certified_hold_limits(model: CertifiedModel, states: np.ndarray, window: int) -> np.ndarray:
    """Per state, the longest certified hold after an update there, in check periods: the update
    (``u = K(x)``) and its period, then holding while holding is allowed, up to ``window`` periods
    (the greedy certified rule's next hold; at least 1; :meth:`CertifiedModel.certified_holds`).

    :raises ValueError: a non-positive ``window``.
    """
    return model.certified_holds(_rows(states, model.plant.n), window)


def lookahead_holds(
    model: CertifiedModel, states: np.ndarray, fractions: np.ndarray, window: int, limits: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per state and fraction: the hold ``max(1, round(f m))`` (``m`` the certified hold after an
    update at the state, :func:`certified_hold_limits`, or ``limits`` where the caller has them)
    and the certified hold after the next update, made at its end, ``(B, K)`` each: what each
    choice of fraction leads to, one update ahead.
    """
    x = _rows(states, model.plant.n)
    fractions = np.asarray(fractions, dtype=float)
    if limits is None:
        limits = certified_hold_limits(model, x, window)
    holds = np.maximum(1, np.round(fractions[None, :] * limits[:, None])).astype(np.int64)
    return holds, following_holds(model, x, holds, window)


def following_holds(model: CertifiedModel, states: np.ndarray, holds: Any, window: int) -> Any:
    """Per state and hold ``holds[b, a]`` after an update there: the certified hold after the next
    update, made at the hold's end (:func:`certified_hold_limits`), ``(B, K)``; ``holds`` may also
    be a list of one array of holds per state (then a list of arrays is returned)."""
    x = _rows(states, model.plant.n)
    rows = x.shape[0]
    per_row = [np.asarray(h, dtype=np.int64) for h in holds]
    if not rows:
        return [] if isinstance(holds, list) else np.zeros((0, np.shape(holds)[-1]), dtype=np.int64)
    u = model.control(x)
    after, _ = model.step(x, u)
    picks = [np.unique(h) for h in per_row]
    on_the_way = model.states_at(after, u, np.ones(rows, dtype=np.int64), picks)
    next_limits = certified_hold_limits(model, np.concatenate(on_the_way), window)
    following = []
    at = 0
    for h, p in zip(per_row, picks):
        following.append(next_limits[at + np.searchsorted(p, h)])
        at += p.size
    return following if isinstance(holds, list) else np.array(following, dtype=np.int64).reshape(rows, -1)
