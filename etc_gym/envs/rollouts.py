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

from typing import Any

import numpy as np

from etc_gym.checks import positive_integer, real_number
from etc_gym.envs.compiled import CompiledPlant, compiled_plant
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.step import StepSettings
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant

__all__ = ["ON_UNAVOIDABLE", "CertifiedModel", "certified_hold_limits", "lookahead_holds", "check_rho", "ShieldError"]

ON_UNAVOIDABLE = ("update", "hold")
"""What a schedule does where holding and updating both break the certificate."""


class ShieldError(InvalidInputError):
    """Bad input to a certified trigger: rho, a policy without ``predict``, or a plant / environment mismatch."""


def check_rho(rho: Any) -> float:
    """``rho`` as a float in ``[0, 1)``.

    :raises ShieldError: for anything else (also NaN, booleans and strings).
    """
    return real_number(rho, "rho", minimum=0.0, maximum=1.0, high_open=True, error=ShieldError)


class CertifiedModel:
    """The environment's nominal step at check instants and the certificate, on batches ``(B, n)``.

    :param plant: the plant (its nominal model is simulated).
    :param config: the environment's settings (check period, substeps; the plant's task defaults
        where None): the same the environment runs with.
    :param rho: the certificate's ``rho`` in ``[0, 1)``.
    :param on_unavoidable: ``"update"`` (where holding breaks the certificate a schedule updates,
        as the shield does) or ``"hold"`` (it may hold where updating would break it too).
    :param rtol: relative tolerance of "updating would keep it" for ``on_unavoidable="hold"``.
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
    ) -> None:
        if not isinstance(plant, Plant):
            raise InvalidTypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
        config = EnvConfig() if config is None else config
        if not isinstance(config, EnvConfig):
            raise InvalidTypeError(f"config must be an EnvConfig, got {type(config).__name__}")
        if on_unavoidable not in ON_UNAVOIDABLE:
            raise InvalidInputError(f"on_unavoidable must be one of {ON_UNAVOIDABLE}, got {on_unavoidable!r}")
        self.plant = plant
        self.config = config.resolved(plant)
        self.rho = check_rho(rho)
        self.on_unavoidable = on_unavoidable
        self.rtol = real_number(rtol, "rtol", minimum=0.0)
        self.settings: StepSettings = self.config.step_settings(plant, rho=self.rho)
        self.dt = self.settings.dt
        self.substeps = self.settings.substeps
        self.row_steps = 0
        """Check periods simulated by the rollouts so far (the search's cost)."""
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

    def control(self, x: np.ndarray) -> np.ndarray:
        """``K(x)``, ``(B, m)``: the value an update computes."""
        x = _rows(x, self.plant.n)
        out = np.empty((x.shape[0], self.plant.m))
        self.loops.control_rows(x, self.settings, out)
        return out

    def lyapunov(self, x: np.ndarray) -> np.ndarray:
        """``V(x)``, ``(B,)``."""
        x = _rows(x, self.plant.n)
        out = np.empty(x.shape[0])
        self.loops.lyapunov_rows(x, self.settings, out)
        return out

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One check period with ``u`` held: the new states and where the period left the domain
        (or became non-finite), as the environment's step computes them."""
        x = _rows(x, self.plant.n)
        u = _rows(u, self.plant.m)
        rows = x.shape[0]
        out, cost = np.empty_like(x), np.empty(rows)
        failed, non_finite = np.empty(rows, dtype=bool), np.empty(rows, dtype=bool)
        self.loops.advance_rows(x, u, self.settings, out, cost, failed, non_finite)
        return out, failed

    def _hold(
        self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray, greedy: bool, cap: int = 256
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        x, u = _rows(x, self.plant.n), _rows(u, self.plant.m)
        rows = x.shape[0]
        start, end = np.ascontiguousarray(start, dtype=np.int64), np.ascontiguousarray(end, dtype=np.int64)
        stop, failed = np.empty(rows, dtype=np.int64), np.empty(rows, dtype=bool)
        counts = np.zeros(rows, dtype=np.int64)
        steps = np.empty((rows, cap if greedy else 1), dtype=np.int64)
        self.loops.hold_rows(
            x, u, start, end, greedy, self.settings, self.on_unavoidable == "hold", self.rtol,
            stop, failed, counts, steps, np.empty_like(x),
        )  # fmt: skip
        done = np.where(stop < end, stop - start + 1, end - start)
        self.row_steps += int(done.sum())
        if greedy and counts.max(initial=0) > cap:  # more updates than room: those rows again, with room
            again = np.flatnonzero(counts > cap)
            self.row_steps -= int(done[again].sum())
            redo = self._hold(x[again], u[again], start[again], end[again], True, int(counts.max()))
            stop[again], failed[again], counts[again] = redo[0], redo[1], redo[2]
            wide = np.empty((rows, redo[3].shape[1]), dtype=np.int64)
            wide[:, :cap] = steps
            wide[again] = redo[3]
            steps = wide
        return stop, failed, counts, steps

    def expand(self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per row, the first check from ``start`` where holding ``u`` is not allowed (``end`` if
        none) and whether the state left the domain on the way."""
        stop, failed, _, _ = self._hold(x, u, start, end, greedy=False)
        return stop, failed

    def greedy(
        self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray
    ) -> tuple[list[list[int]], np.ndarray]:
        """Per row, the greedy rule's update steps from ``start`` to ``end`` and whether it failed."""
        _, failed, counts, steps = self._hold(x, u, start, end, greedy=True)
        return [steps[r, : counts[r]].tolist() for r in range(steps.shape[0])], failed

    def states_at(self, x: np.ndarray, u: np.ndarray, start: np.ndarray, picks: list[np.ndarray]) -> list[np.ndarray]:
        """Per row, the states at the checks ``picks[r]`` (increasing, from ``start[r]``) holding ``u``."""
        x, u = _rows(x, self.plant.n), _rows(u, self.plant.m)
        rows, n = x.shape
        width = max(len(p) for p in picks)
        grid = np.zeros((rows, width), dtype=np.int64)
        counts = np.array([len(p) for p in picks], dtype=np.int64)
        for r, p in enumerate(picks):
            grid[r, : len(p)] = p
        out = np.full((rows, width, n), np.nan)
        self.loops.states_at_rows(x, u, np.ascontiguousarray(start, dtype=np.int64), grid, counts, self.settings, out)
        return [out[r, : counts[r]] for r in range(rows)]


def _rows(values: np.ndarray, width: int) -> np.ndarray:
    """``values`` as a C-ordered float64 ``(B, width)`` array."""
    return np.ascontiguousarray(np.asarray(values, dtype=float).reshape(-1, width))


def certified_hold_limits(model: CertifiedModel, states: np.ndarray, window: int) -> np.ndarray:
    """Per state, the longest certified hold after an update there, in check periods: the update
    (``u = K(x)``) and its period, then holding while holding is allowed, up to ``window`` periods
    (the greedy certified rule's next hold; at least 1).

    :raises ValueError: a non-positive ``window``.
    """
    window = positive_integer(window, "window")
    x = _rows(states, model.plant.n)
    out = np.empty(x.shape[0], dtype=np.int64)
    model.loops.certified_hold_rows(x, window, model.settings, out)
    return out


def lookahead_holds(
    model: CertifiedModel, states: np.ndarray, fractions: np.ndarray, window: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per state and fraction: the hold ``max(1, round(f m))`` (``m`` the certified hold after an
    update at the state, :func:`certified_hold_limits`) and the certified hold after the next
    update, made at its end, ``(B, K)`` each: what each choice of fraction leads to, one update ahead.
    """
    x = _rows(states, model.plant.n)
    rows = x.shape[0]
    fractions = np.asarray(fractions, dtype=float)
    limits = certified_hold_limits(model, x, window)
    holds = np.maximum(1, np.round(fractions[None, :] * limits[:, None])).astype(np.int64)
    u = model.control(x)
    after, _ = model.step(x, u)
    picks = [np.unique(h) for h in holds]
    on_the_way = model.states_at(after, u, np.ones(rows, dtype=np.int64), picks)
    next_limits = certified_hold_limits(model, np.concatenate(on_the_way), window)
    following = np.empty_like(holds)
    at = 0
    for r, p in enumerate(picks):
        following[r] = next_limits[at + np.searchsorted(p, holds[r])]
        at += p.size
    return holds, following
