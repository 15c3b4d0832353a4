"""The certified model a schedule search runs: the environment's step, its ``V`` and the
certificate's bound, on many candidate schedules at once.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etc_gym.baselines.certified import _lyapunov, check_rho, predict_closed_loop
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.integrator import integrate_held_unchecked
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant

ON_UNAVOIDABLE = ("update", "hold")
"""What a schedule does where holding and updating both break the certificate."""


class CertifiedModel:
    """The environment's nominal step at check instants and the certificate, on batches ``(B, n)``.

    :param plant: the plant (its nominal model is simulated).
    :param dt: check period [s]; :param substeps: RK4 steps per check period (the environment's).
    :param rho: the certificate's ``rho`` in ``[0, 1)``.
    :param on_unavoidable: ``"update"`` (where holding breaks the certificate the schedule updates,
        as the shield does) or ``"hold"`` (it may hold where updating would break it too).
    :param rtol: relative tolerance of "updating would keep it" for ``on_unavoidable="hold"``
        (:func:`etc_gym.evaluation.evaluate_certified`'s, so that a hold the search allows is not
        counted as an avoidable breach there).
    :raises ValueError: bad ``dt``, ``substeps``, ``rho`` or ``on_unavoidable``.
    """

    def __init__(
        self,
        plant: Plant,
        dt: float,
        substeps: int = 1,
        rho: float = 0.0,
        on_unavoidable: str = "update",
        rtol: float = 1e-9,
    ) -> None:
        if not isinstance(plant, Plant):
            raise InvalidTypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise InvalidInputError(f"dt must be a positive number of seconds, got {dt!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise InvalidInputError(f"substeps must be a positive integer, got {substeps!r}")
        if on_unavoidable not in ON_UNAVOIDABLE:
            raise InvalidInputError(f"on_unavoidable must be one of {ON_UNAVOIDABLE}, got {on_unavoidable!r}")
        self.plant = plant
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.rho = check_rho(rho)
        self.on_unavoidable = on_unavoidable
        self.rtol = float(rtol)

    @classmethod
    def for_config(cls, plant: Plant, config: EnvConfig | None = None, **kwargs: Any) -> CertifiedModel:
        """The model of an environment with ``config`` (the plant's task defaults where None)."""
        resolved = (EnvConfig() if config is None else config).resolved(plant)
        return cls(plant, float(resolved.dt), int(resolved.substeps), **kwargs)  # type: ignore[arg-type]

    def control(self, x: np.ndarray) -> np.ndarray:
        """``K(x)``, ``(B, m)``: the value an update computes (the environment's kernel)."""
        return np.asarray(self.plant.kernels.control.rows((x,))).T.reshape(x.shape[0], self.plant.m)

    def lyapunov(self, x: np.ndarray) -> np.ndarray:
        """``V(x)``, ``(B,)``."""
        return _lyapunov(self.plant, x)

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One check period with ``u`` held: the new states and where the step left the domain (or
        became non-finite), as the environment's step computes them."""
        with np.errstate(all="ignore"):
            out = integrate_held_unchecked(self.plant, x, u, self.dt, self.substeps)
        return np.asarray(out.state, dtype=float).reshape(x.shape), np.asarray(out.failed, dtype=bool)

    def target(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``V - rho (V - V_cont(t + dt))`` at states ``x`` with ``V(x) = v``."""
        if self.rho == 0.0:
            return v
        v_cont = _lyapunov(self.plant, predict_closed_loop(self.plant, x, self.dt, self.substeps))
        return v - self.rho * (v - v_cont)

    def hold(self, x: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hold ``u`` for one check period from ``x`` (``V(x) = v``): ``(x_next, V(x_next), allowed)``,
        ``allowed`` where the schedule may hold (see the class docstring)."""
        nxt, failed = self.step(x, u)
        v_next = self.lyapunov(nxt)
        target = self.target(x, v)
        with np.errstate(invalid="ignore"):
            allowed = np.isfinite(v_next) & (v_next <= target) & ~failed
        if self.on_unavoidable == "hold" and not allowed.all():
            rows = np.flatnonzero(~allowed & ~failed)
            if rows.size:
                updated, failed_u = self.step(x[rows], self.control(x[rows]))
                v_u = self.lyapunov(updated)
                slack = self.rtol * np.abs(v[rows])
                with np.errstate(invalid="ignore"):
                    update_ok = np.isfinite(v_u) & (v_u <= target[rows] + slack) & ~failed_u
                allowed[rows[~update_ok]] = True  # unavoidable: holding is no avoidable breach
        return nxt, v_next, allowed


class _Simulator:
    """The search's runs over rows of (state, held input, first check to decide, end check):
    :meth:`expand` (hold while allowed), :meth:`states_at` (the states on the way) and
    :meth:`greedy` (the greedy rule to the end).  Compiled loops (:mod:`etc_gym.envs.jit_schedule`)
    where numba is installed and the JIT is not switched off, for ``rho = 0`` and
    ``on_unavoidable="update"``; numpy arrays otherwise.  ``row_steps`` counts the simulated
    check periods."""

    def __init__(self, model: CertifiedModel, compiled: bool | None = None) -> None:
        self.model = model
        self.row_steps = 0
        usable = model.rho == 0.0 and model.on_unavoidable == "update"
        self.loops = None
        if usable and (compiled if compiled is not None else _jit_default()):
            try:
                from etc_gym.envs.jit_schedule import schedule_loops

                self.loops = schedule_loops(model.plant)
            except ImportError:
                if compiled:
                    raise
        self.h = model.dt / model.substeps

    def _compiled_run(
        self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray, greedy: bool, cap: int = 256
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        assert self.loops is not None
        rows = x.shape[0]
        x, u = np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float)
        start, end = np.ascontiguousarray(start, dtype=np.int64), np.ascontiguousarray(end, dtype=np.int64)
        stop, failed = np.empty(rows, dtype=np.int64), np.empty(rows, dtype=bool)
        counts = np.zeros(rows, dtype=np.int64)
        steps = np.empty((rows, cap if greedy else 1), dtype=np.int64)
        out = np.empty_like(x)
        v = self.model.lyapunov(x)
        self.loops[0](
            x, u, v, start, end, greedy, self.h, self.model.substeps, stop, failed, counts, steps, steps.shape[1], out
        )
        self.row_steps += int(np.sum(np.where(stop < end, stop - start + 1, end - start)))
        if greedy and counts.max(initial=0) > cap:  # more updates than room: those rows again, with room
            again = np.flatnonzero(counts > cap)
            self.row_steps -= int(
                np.sum(np.where(stop[again] < end[again], stop[again] - start[again] + 1, end[again] - start[again]))
            )
            redo = self._compiled_run(x[again], u[again], start[again], end[again], True, int(counts.max()))
            stop[again], failed[again], counts[again] = redo[0], redo[1], redo[2]
            wide = np.empty((rows, redo[3].shape[1]), dtype=np.int64)
            wide[:, :cap] = steps
            wide[again] = redo[3]
            steps = wide
        return stop, failed, counts, steps

    def expand(self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per row, the first check from ``start`` where holding ``u`` is not allowed (``end`` if
        none) and whether the state left the domain on the way."""
        if self.loops is not None:
            stop, failed, _, _ = self._compiled_run(x, u, start, end, greedy=False)
            return stop, failed
        return self._numpy_run(x, u, start, end, greedy=False)[:2]

    def greedy(
        self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray
    ) -> tuple[list[list[int]], np.ndarray]:
        """Per row, the greedy rule's update steps from ``start`` to ``end`` and whether it failed."""
        if self.loops is not None:
            _, failed, counts, steps = self._compiled_run(x, u, start, end, greedy=True)
            return [steps[r, : counts[r]].tolist() for r in range(x.shape[0])], failed
        _, failed, updates = self._numpy_run(x, u, start, end, greedy=True)
        return updates, failed

    def states_at(self, x: np.ndarray, u: np.ndarray, start: np.ndarray, picks: list[np.ndarray]) -> list[np.ndarray]:
        """Per row, the states at the checks ``picks[r]`` (increasing, from ``start[r]``) holding ``u``."""
        rows, n = x.shape
        width = max(len(p) for p in picks)
        grid = np.zeros((rows, width), dtype=np.int64)
        counts = np.array([len(p) for p in picks], dtype=np.int64)
        for r, p in enumerate(picks):
            grid[r, : len(p)] = p
        out = np.full((rows, width, n), np.nan)
        if self.loops is not None:
            self.loops[1](
                np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float),
                np.asarray(start, dtype=np.int64), grid, counts, self.h, self.model.substeps, out,
            )  # fmt: skip
        else:
            cur, at = np.array(x, dtype=float), np.array(start, dtype=np.int64)
            last = grid[np.arange(rows), counts - 1]
            seen = np.zeros(rows, dtype=np.int64)
            while True:
                hit = np.flatnonzero((seen < counts) & (grid[np.arange(rows), np.minimum(seen, width - 1)] == at))
                out[hit, seen[hit]] = cur[hit]
                seen[hit] += 1
                alive = np.flatnonzero(at < last)
                if not alive.size:
                    break
                cur[alive] = self.model.step(cur[alive], u[alive])[0]
                at[alive] += 1
        return [out[r, : counts[r]] for r in range(rows)]

    def _numpy_run(
        self, x: np.ndarray, u: np.ndarray, start: np.ndarray, end: np.ndarray, greedy: bool
    ) -> tuple[np.ndarray, np.ndarray, list[list[int]]]:
        model = self.model
        rows = x.shape[0]
        x, u = np.array(x, dtype=float), np.array(u, dtype=float)
        at = np.array(start, dtype=np.int64)
        end = np.asarray(end, dtype=np.int64)
        stop, failed = end.copy(), np.zeros(rows, dtype=bool)
        updates: list[list[int]] = [[] for _ in range(rows)]
        v = model.lyapunov(x)
        alive = np.flatnonzero(at < end)
        while alive.size:
            self.row_steps += alive.size
            nxt, v_next, allowed = model.hold(x[alive], u[alive], v[alive])
            if not allowed.all():
                bad = np.flatnonzero(~allowed)
                where = alive[bad]
                if greedy:
                    fresh = model.control(x[where])
                    updated, failed_u = model.step(x[where], fresh)
                    u[where] = fresh
                    nxt[bad], v_next[bad] = updated, model.lyapunov(updated)
                    failed[where] |= failed_u
                    stop[where[failed_u]] = at[where[failed_u]]
                    for r, k in zip(where.tolist(), at[where].tolist()):
                        updates[r].append(k)
                else:
                    stop[where] = at[where]
                    keep = np.ones(alive.size, dtype=bool)
                    keep[bad] = False
                    alive, nxt, v_next = alive[keep], nxt[keep], v_next[keep]
            x[alive], v[alive] = nxt, v_next
            at[alive] += 1
            alive = alive[(at[alive] < end[alive]) & ~failed[alive]]
        return stop, failed, updates


def _jit_default() -> bool:
    """The compiled loops unless ``ETC_GYM_JIT=0``."""
    import os

    return os.environ.get("ETC_GYM_JIT", "").strip() != "0"
