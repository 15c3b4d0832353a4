"""The shield: any trigger policy, forced to update where holding would break the certificate.

:class:`Shield` wraps a trigger policy (the batched SB3 ``predict``) and forces an update at a
check instant where holding the control would break the certificate of
:mod:`etc_gym.baselines.nominal` (``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``; what it
guarantees and what it does not: :mod:`etc_gym.baselines.certified`).  It decides on Python
floats for one observation, on arrays for a batch, and in the JIT's compiled loops
(:func:`etc_gym.envs.jit.shield_decisions`) for batches with ``rho = 0``: the same actions.
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from typing import Any

import numpy as np

from etc_gym.baselines.nominal import (
    ShieldError,
    _check_positive_int,
    _lyapunov,
    _lyapunov_now_and_held,
    _v_closed_loop_floats,
    _v_held_floats,
    check_rho,
    predict_closed_loop,
    predict_held,
)
from etc_gym.baselines.registry import CHECK_INSTANTS
from etc_gym.baselines.rules import TriggeringRule
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.jit import jit_requested
from etc_gym.envs.jit import shield_decisions as jit_shield_decisions
from etc_gym.envs.jit import shield_predictions as jit_shield_predictions
from etc_gym.envs.observation import finite_observations
from etc_gym.errors import InvalidTypeError
from etc_gym.plants.numeric import Plant

__all__ = ["PENDING_ROWS", "Shield", "find_core"]

PENDING_ROWS = 4096
"""States a :class:`Shield` keeps before counting their unavoidable breaches (see :attr:`Shield.unavoidable`)."""


class _Pending:
    """Rows of floats kept for later, one at a time (lists) or in batches (column blocks)."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []
        self.blocks: list[np.ndarray] = []
        self.count = 0

    def add(self, rows: np.ndarray | list[float]) -> None:
        """Keep one row (a list of floats) or a column block ``(k, B)`` of ``B`` rows."""
        if isinstance(rows, list):
            self.rows.append(rows)
            self.count += 1
        else:
            self.blocks.append(rows)
            self.count += rows.shape[1]

    def take(self) -> np.ndarray | None:
        """Every row kept, as columns ``(k, count)`` (C order: each column of the rows contiguous,
        as the kernels read them), or None; empties the store."""
        parts = list(self.blocks)
        if self.rows:
            parts.append(np.array(self.rows, dtype=float).T)
        self.rows, self.blocks, self.count = [], [], 0
        return np.ascontiguousarray(np.concatenate(parts, axis=1)) if parts else None


class _Kept:
    """States (rows of ``x``, C order) and their targets kept by the compiled decisions, in
    buffers that grow to the largest batch seen (:func:`etc_gym.envs.jit.shield_decisions`)."""

    def __init__(self) -> None:
        self.x = np.empty((0, 0))
        self.target = np.empty(0)
        self.count = 0

    def __getstate__(self) -> dict[str, Any]:
        """The kept rows only (not the buffers' free room)."""
        return {"x": self.x[: self.count].copy(), "target": self.target[: self.count].copy(), "count": self.count}

    def has_room(self, n: int, batch: int) -> bool:
        """Whether the buffers hold ``batch`` more rows of ``n`` values."""
        return self.x.shape[0] >= self.count + batch and self.x.shape[1] == n

    def make_room(self, n: int, batch: int) -> None:
        """New, empty buffers for ``PENDING_ROWS + batch`` rows of ``n`` values (call once the kept
        rows are counted)."""
        size = PENDING_ROWS + batch
        self.x, self.target, self.count = np.empty((size, n)), np.empty(size), 0


def find_core(env: Any) -> EventTriggeredCore | None:
    """The :class:`EventTriggeredCore` behind a single, vector, SB3-adapted or wrapped etc-gym env."""
    seen = 0
    while env is not None and seen < 32:
        seen += 1
        core = getattr(env, "core", None)
        if isinstance(core, EventTriggeredCore):
            return core
        unwrapped = getattr(env, "unwrapped", None)
        if unwrapped is not None and unwrapped is not env:
            core = getattr(unwrapped, "core", None)
            if isinstance(core, EventTriggeredCore):
                return core
        env = getattr(env, "venv", None) or getattr(env, "env", None)
    return None


class Shield(TriggeringRule):
    """Wrap a trigger ``policy`` so that ``V`` never breaks the certificate at a check instant where
    updating would keep it (see the module docstring for what that does and does not guarantee).

    At each check instant the observation is decoded (state ``x``, held state ``x_held``) and the
    certificate predicted (:func:`certificate`).  Where the policy holds and holding breaks the
    certificate, the shield forces an update (counted in ``forced``).  Where updating breaks it
    too the breach is *unavoidable* (counted in ``unavoidable`` whatever the policy chose);
    ``on_unavoidable`` says what to do then: ``"update"`` (default) or ``"policy"`` (keep the
    policy's choice).

    :param policy: object with ``predict(obs, state=None, episode_start=None, deterministic=True)``.
    :param plant: the plant of the environment.
    :param rho: in ``[0, 1)``.
    :param dt: check period (the plant's task default if None): must be the environment's.
    :param substeps: RK4 steps per check period: must be the environment's.
    :param on_unavoidable: ``"update"`` or ``"policy"``.
    :param margin: relative safety margin of the hold test (``V_hold <= target - margin |V|``).
    :raises ShieldError: ``rho`` outside ``[0, 1)``, a policy without ``predict``, a policy made
        for another plant, bad ``dt`` / ``substeps`` / ``on_unavoidable`` / ``margin``.
    """

    name = "shield"
    monitoring = CHECK_INSTANTS

    def __init__(
        self,
        policy: Any,
        plant: Plant,
        rho: float = 0.0,
        dt: float | None = None,
        substeps: int = 1,
        on_unavoidable: str = "update",
        margin: float = 0.0,
    ) -> None:
        if not callable(getattr(policy, "predict", None)):
            raise ShieldError(
                "policy must have a predict(observation, state=None, episode_start=None, deterministic=True) "
                f"method (the SB3 signature), got {type(policy)!r}"
            )
        if not isinstance(plant, Plant):
            raise ShieldError(f"plant must be an etc_gym Plant, got {type(plant)!r}")
        super().__init__(plant)
        own = getattr(policy, "plant", None)
        if isinstance(own, Plant) and not own.same_model(plant):
            raise ShieldError(f"the policy was made for plant {own!r}, the shield for {plant!r}")
        self.policy = policy
        self.rho = check_rho(rho)
        dt = plant.task.dt if dt is None else dt
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise ShieldError(f"dt must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        self.substeps = _check_positive_int("substeps", substeps)
        if on_unavoidable not in ("update", "policy"):
            raise ShieldError(f"on_unavoidable must be 'update' or 'policy', got {on_unavoidable!r}")
        self.on_unavoidable = on_unavoidable
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not math.isfinite(margin) or margin < 0:
            raise ShieldError(f"margin must be a non-negative number, got {margin!r}")
        self.margin = float(margin)
        self._floats_use_numpy = plant.kernels.numpy_on_floats  # numpy's errors are then to be ignored
        # The JIT (where numba is installed, unless ETC_GYM_JIT=0): batches predict V through the compiled
        # loops of etc_gym/envs/jit.py (one RK4 step; more substeps stay numpy's), compiled at the first
        # batch and looked up per call, so a pickled shield needs no numba.
        self._jit = self.substeps == 1 and jit_requested()
        self.reset_counters()

    # -- counters ------------------------------------------------------------------------------
    def reset_counters(self) -> None:
        """Zero ``checks``, ``policy_updates``, ``forced`` and ``unavoidable``."""
        self.checks = 0
        self.policy_updates = 0
        self.forced = 0
        self._unavoidable = 0
        self._pending_full = _Pending()  # states whose hold_ok and update_ok are both still to be predicted
        self._pending_update = _Pending()  # states whose holding breaks the certificate, with their targets
        self._kept = _Kept()  # the same, kept by the compiled decisions (the JIT)

    @property
    def unavoidable(self) -> int:
        """Check instants where holding and updating both break the certificate (whatever the policy chose).

        :meth:`predict` decides without knowing ``update_ok`` where the decision does not need it (the
        policy updates, or holding breaks the certificate with ``on_unavoidable="update"``): those
        states are kept and their certificate evaluated here, batched, when the count is read (or
        when :data:`PENDING_ROWS` of them are waiting, or, under the JIT, when the
        compiled decisions' buffer has no room for the next batch): the same count as deciding
        eagerly."""
        if self._pending_count:
            self._flush_pending()
        return self._unavoidable

    @unavoidable.setter
    def unavoidable(self, value: int) -> None:
        self._pending_full, self._pending_update, self._kept = _Pending(), _Pending(), _Kept()
        self._unavoidable = int(value)

    @property
    def _pending_count(self) -> int:
        return self._pending_full.count + self._pending_update.count + self._kept.count

    def _defer(self, pending: _Pending, rows: np.ndarray | list[float]) -> None:
        """Keep ``rows`` (``[x, x_held]`` or ``[x, target]``: one state as floats, or ``B`` states as
        the columns of a ``(k, B)`` block) to count their unavoidable breaches later (:attr:`unavoidable`)."""
        pending.add(rows)
        if self._pending_count >= PENDING_ROWS:
            self._flush_pending()

    def _flush_pending(self) -> None:
        n, full, update = self.plant.n, self._pending_full.take(), self._pending_update.take()
        if full is not None:  # columns [x; x_held]
            hold_ok, update_ok = self._hold_and_update_ok(full[:n].T, full[n:].T)
            self._unavoidable += int(np.count_nonzero(~hold_ok & ~update_ok))
        if update is not None:  # columns [x; target]
            with np.errstate(all="ignore"):
                update_ok = self._update_ok(update[:n].T, update[n])
            self._unavoidable += int(np.count_nonzero(~update_ok))
        if self._kept.count:
            count, self._kept.count = self._kept.count, 0
            with np.errstate(all="ignore"):
                update_ok = self._update_ok(self._kept.x[:count], self._kept.target[:count])
            self._unavoidable += int(np.count_nonzero(~update_ok))

    @property
    def counters(self) -> dict[str, int]:
        """``checks``, ``policy_updates`` (the wrapped policy's own), ``forced``, ``unavoidable``."""
        return {
            "checks": self.checks,
            "policy_updates": self.policy_updates,
            "forced": self.forced,
            "unavoidable": self.unavoidable,
        }

    # -- environment compatibility -----------------------------------------------------------
    def check_env(self, env: Any) -> Shield:
        """``self`` if ``env`` (single, vector, SB3-adapted or wrapped) simulates this shield's plant
        with the same check period and substeps.

        :raises ShieldError: otherwise, saying what differs.
        """
        core = find_core(env)
        if core is None:
            raise ShieldError(f"cannot find the EventTriggeredCore of {type(env)!r} (expected an etc-gym env)")
        self.check_core(core)
        return self

    def check_core(self, core: EventTriggeredCore) -> None:
        """:meth:`check_env` on a core."""
        if not core.plant.same_model(self.plant):
            raise ShieldError(f"the shield was made for plant {self.plant!r}, the env simulates {core.plant!r}")
        if not math.isclose(core.dt, self.dt, rel_tol=1e-12):
            raise ShieldError(f"the shield predicts over dt={self.dt:g} s, the env's check period is {core.dt:g} s")
        if core.config.substeps != self.substeps:
            raise ShieldError(f"the shield integrates {self.substeps} substep(s), the env {core.config.substeps}")

    # -- decisions -------------------------------------------------------------------------------
    def decide(
        self, x: np.ndarray, x_held: np.ndarray, proposed: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Shielded actions for states ``x``, held states ``x_held`` and the policy's ``proposed``
        actions (batched); updates the counters.

        Only what the decision needs is predicted: ``V_hold`` always, ``V_cont`` only for
        ``rho > 0`` (with ``rho = 0`` the target is ``V`` itself), ``V_update`` only where holding
        breaks the certificate.  The decisions and counters are those of the full
        :func:`certificate` (tested equal).

        :returns: ``(actions, masks)``: ``hold_ok``, ``update_ok`` (meaningful where ``hold_ok`` is
            False; True elsewhere), ``forced`` and ``unavoidable``.
        """
        if len(x) == 1 and len(x_held) == 1 and np.size(proposed) == 1:
            decided = self._decide_one(x, x_held, proposed)
            if decided is not None:
                return decided
        hold_ok, update_ok = self._hold_and_update_ok(x, x_held)
        return self._tally(np.asarray(proposed).reshape(-1).astype(np.int64), hold_ok, update_ok)

    def _tally(
        self, proposed: np.ndarray, hold_ok: np.ndarray, update_ok: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """:meth:`decide`'s actions, masks and counters from the policy's actions and the certificate."""
        unavoidable = ~hold_ok & ~update_ok
        need = ~hold_ok if self.on_unavoidable == "update" else (~hold_ok & update_ok)
        forced = (proposed == 0) & need
        actions = np.where(forced, 1, proposed).astype(np.int64)
        self.checks += int(proposed.size)
        self.policy_updates += int(np.count_nonzero(proposed))
        self.forced += int(np.count_nonzero(forced))
        self.unavoidable += int(np.count_nonzero(unavoidable))
        return actions, {"hold_ok": hold_ok, "update_ok": update_ok, "forced": forced, "unavoidable": unavoidable}

    def _decide_one(
        self, x: np.ndarray | list[float], x_held: np.ndarray | list[float], proposed: Any
    ) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """:meth:`decide` for one state on Python values (None where the float path cannot run)."""
        now = x if isinstance(x, list) else np.asarray(x, dtype=float).reshape(-1).tolist()
        held = x_held if isinstance(x_held, list) else np.asarray(x_held, dtype=float).reshape(-1).tolist()
        try:
            hold_ok, update_ok = self._hold_and_update_ok_floats(now, held)
        except (ArithmeticError, ValueError, TypeError):
            return None
        action = int(proposed) if isinstance(proposed, (int, np.integer)) else int(np.asarray(proposed).reshape(-1)[0])
        return self._tally(np.array([action], dtype=np.int64), np.array([hold_ok]), np.array([update_ok]))

    def _hold_ok(self, x: np.ndarray, x_held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``hold_ok`` (with the margin) and the target, on arrays ``(B, n)``; call with errors ignored."""
        plant, dt, substeps, rho = self.plant, self.dt, self.substeps, self.rho
        if self._jit and x.shape[0] > 1:
            v_now, v_hold = np.empty(x.shape[0]), np.empty(x.shape[0])
            # The loops read row b of both (numpy broadcasts a single held state; so does this).
            jit_shield_predictions(plant)[0](x, np.broadcast_to(x_held, x.shape), dt, v_now, v_hold)
        elif substeps == 1:  # V now and after holding from the generated kernels (the same values)
            v_now, v_hold = _lyapunov_now_and_held(plant, x, x_held, dt)
        else:
            v_now = _lyapunov(plant, x)
            v_hold = _lyapunov(plant, predict_held(plant, x, plant.control(x_held), dt, substeps))
        target = v_now
        if rho != 0.0:
            target = v_now - rho * (v_now - _lyapunov(plant, predict_closed_loop(plant, x, dt, substeps)))
        return self._hold_test(v_now, v_hold, target, np.isfinite), target

    def _hold_test(self, v_now: Any, v_hold: Any, target: Any, isfinite: Any) -> Any:
        """``V_hold`` finite and at most the target (less the margin): on arrays (``np.isfinite``)
        or Python floats (``math.isfinite``), the same comparisons."""
        hold_ok = isfinite(v_hold) & (v_hold <= target)
        if self.margin:
            hold_ok = hold_ok & (v_hold <= target - self.margin * abs(v_now))
        return hold_ok

    def _update_ok(self, x: np.ndarray, target: np.ndarray) -> np.ndarray:
        """``update_ok`` of states ``x`` against their targets, on arrays; call with errors ignored."""
        plant = self.plant
        if self._jit and x.shape[0] > 1:
            v_update = np.empty(x.shape[0])
            jit_shield_predictions(plant)[1](x, self.dt, v_update)
        elif self.substeps == 1:
            v_update = plant.kernels.lyapunov_updated.rows((x,), (self.dt,))[0]
        else:
            v_update = _lyapunov(plant, predict_held(plant, x, plant.control(x), self.dt, self.substeps))
        return np.isfinite(v_update) & (v_update <= target)

    def _hold_and_update_ok(self, x: np.ndarray, x_held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``hold_ok`` (with the margin) and ``update_ok`` where holding fails (True elsewhere), on
        arrays (one state goes through :meth:`_decide_one` first, on floats)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        x_held = np.atleast_2d(np.asarray(x_held, dtype=float))
        with np.errstate(all="ignore"):
            hold_ok, target = self._hold_ok(x, x_held)
            update_ok = np.ones_like(hold_ok)
            rows = np.flatnonzero(~hold_ok)
            if rows.size:
                update_ok[rows] = self._update_ok(x[rows], target[rows])
        return hold_ok, update_ok

    def _hold_ok_floats(self, x: list[float], x_held: list[float]) -> tuple[bool, float]:
        """:meth:`_hold_ok` of one state on Python floats (the generated kernels' float forms, bit
        for bit the array path); call with numpy's errors ignored where the kernels use numpy."""
        plant, dt, substeps = self.plant, self.dt, self.substeps
        if substeps == 1:
            v_now, v_hold = plant.kernels.lyapunov_now_and_held.scalar_fn(*x, *x_held, dt)
        else:
            v_now = plant.kernels.lyapunov.scalar_fn(*x)[0]
            v_hold = _v_held_floats(plant, x, plant.kernels.control.scalar_fn(*x_held), dt, substeps)
        v_now, v_hold = float(v_now), float(v_hold)
        target = v_now
        if self.rho != 0.0:
            target = v_now - self.rho * (v_now - _v_closed_loop_floats(plant, x, dt, substeps))
        return bool(self._hold_test(v_now, v_hold, target, math.isfinite)), target

    def _update_ok_floats(self, x: list[float], target: float) -> bool:
        plant = self.plant
        if self.substeps == 1:
            v_update = float(plant.kernels.lyapunov_updated.scalar_fn(*x, self.dt)[0])
        else:
            v_update = _v_held_floats(plant, x, plant.kernels.control.scalar_fn(*x), self.dt, self.substeps)
        return math.isfinite(v_update) and v_update <= target

    def _hold_and_update_ok_floats(self, x: list[float], x_held: list[float]) -> tuple[bool, bool]:
        """:meth:`_hold_and_update_ok` of one state on Python floats."""
        with np.errstate(all="ignore"):
            hold_ok, target = self._hold_ok_floats(x, x_held)
            return hold_ok, True if hold_ok else self._update_ok_floats(x, target)

    # -- the lazy decision of predict (unavoidable breaches counted later, see `unavoidable`) ------
    def _act_one(self, x: list[float], x_held: list[float], action: int) -> int:
        """The shielded action of one state on floats; only what the action needs is predicted now.

        :raises ArithmeticError, ValueError, TypeError: where a float operation raises (the caller
            decides on arrays instead; the counters are then untouched)."""
        if action:  # the policy updates: the certificate matters only for the count of unavoidable breaches
            self.checks += 1
            self.policy_updates += 1
            self._defer(self._pending_full, x + x_held)
            return 1
        with np.errstate(all="ignore") if self._floats_use_numpy else nullcontext():
            hold_ok, target = self._hold_ok_floats(x, x_held)
            update_ok = None if hold_ok or self.on_unavoidable == "update" else self._update_ok_floats(x, target)
        self.checks += 1
        if hold_ok:
            return 0
        if update_ok is None:  # on_unavoidable == "update": update; whether it keeps the certificate is counted later
            self.forced += 1
            self._defer(self._pending_update, [*x, target])
            return 1
        if update_ok:
            self.forced += 1
            return 1
        self._unavoidable += 1
        return 0

    def _act(self, x: np.ndarray, x_held: np.ndarray, proposed: np.ndarray) -> np.ndarray:
        """:meth:`decide`'s actions (and counters) for arrays, predicting only what the actions need.

        ``hold_ok`` of every state (cheaper than selecting the held ones, unless few hold; then the
        others' certificate is counted later), ``update_ok`` now only where the action needs it
        (``on_unavoidable="policy"``), else later (:attr:`unavoidable`).  ``x`` and ``x_held`` are
        ``(B, n)``; the transposed views of ``(n, B)`` columns are read without copies."""
        actions = proposed.astype(np.int64)  # a copy: the shielded actions
        holding = actions == 0
        n_rows = actions.size
        n_holding = int(np.count_nonzero(holding))
        n_forced = n_unavoidable = 0
        if n_holding:
            with np.errstate(all="ignore"):
                if 4 * n_holding >= n_rows:
                    rows = None
                    hold_ok, target = self._hold_ok(x, x_held)
                    failing = np.flatnonzero(~hold_ok)
                else:  # few hold: predict theirs now, count the others' later
                    rows = np.flatnonzero(holding)
                    hold_ok, target = self._hold_ok(x[rows], x_held[rows])
                    failing = np.flatnonzero(~hold_ok)
                    others = np.flatnonzero(~holding)
                    self._defer(self._pending_full, np.concatenate((x.T[:, others], x_held.T[:, others])))
                if failing.size:
                    where = failing if rows is None else rows[failing]  # the rows of x
                    if self.on_unavoidable == "update":
                        forced = where[holding[where]]
                        actions[forced] = 1
                        n_forced = forced.size
                        later = np.empty((x.shape[1] + 1, where.size))  # columns [x; target]
                        later[:-1], later[-1] = x.T[:, where], target[failing]
                        self._defer(self._pending_update, later)
                    else:
                        update_ok = self._update_ok(x[where], target[failing])
                        forced = holding[where] & update_ok
                        actions[where[forced]] = 1
                        n_forced = int(np.count_nonzero(forced))
                        n_unavoidable = int(np.count_nonzero(~update_ok))
        else:
            self._defer(self._pending_full, np.concatenate((x.T, x_held.T)))
        self.checks += int(n_rows)
        self.policy_updates += int(n_rows - n_holding)
        self.forced += n_forced
        self._unavoidable += n_unavoidable
        return actions

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        raise InvalidTypeError("a shield decides from the wrapped policy's actions; call predict()")

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3 signature: ``(d,)`` -> an action of shape ``()``, ``(B, d)`` -> ``(B,)``; the wrapped
        policy's recurrent state is passed through.

        :raises ShieldError: an observation of another length (another plant's env), or a policy
            that returns the wrong number of actions.
        :raises ValueError: an observation that is not finite (NaN, infinite, ``None``), before the
            wrapped policy is asked (:func:`etc_gym.envs.observation.finite_observations`).
        """
        obs = np.asarray(observation)
        d = self.codec.dim
        if obs.ndim not in (1, 2) or obs.shape[-1] != d:
            raise ShieldError(
                f"the shield for plant {self.plant.name!r} expects observations of shape ({d},) or (B, {d}), "
                f"got {obs.shape}: is the env simulating another plant?"
            )
        single = obs.ndim == 1
        batch = finite_observations(obs.reshape(-1, d), f"the shield for plant {self.plant.name!r}")
        proposed, state = self.policy.predict(
            batch, state=state, episode_start=episode_start, deterministic=deterministic
        )
        proposed = np.asarray(proposed).reshape(-1)
        if proposed.shape != (batch.shape[0],):
            raise ShieldError(f"the wrapped policy returned {proposed.shape} actions for {batch.shape[0]} observations")
        if single:  # one observation: decoded on Python floats (the same float64 sums as decode)
            values = (obs if obs.dtype.kind == "f" else obs.astype(np.float64)).tolist()  # exact either way
            n = self.plant.n
            x = values[:n]
            proposal = proposed.item()
            action = int(proposal) if proposal == 0 or proposal == 1 else None
            if action is not None:
                try:
                    return np.int64(self._act_one(x, [xi + ei for xi, ei in zip(x, values[n : 2 * n])], action)), state
                except (ArithmeticError, ValueError, TypeError):
                    pass  # decided on arrays below
        if self._jit and batch.shape[0] > 1 and self.rho == 0.0 and self.on_unavoidable == "update":
            if batch.dtype != np.float32 and batch.dtype != np.float64:  # e.g. float16, big-endian, int, object
                batch = np.asarray(batch, dtype=np.float64)  # exact, as the decode below
            actions = self._act_compiled(batch, proposed)
        else:  # the codec's decode (x, x + e in float64), as rows (n, B): the kernels read the columns of x
            n = self.plant.n
            rows = np.ascontiguousarray(batch[:, : 2 * n].T, dtype=np.float64)
            actions = self._act(rows[:n].T, (rows[:n] + rows[n : 2 * n]).T, proposed)
        return (actions[0] if single else actions), state

    def _act_compiled(self, batch: np.ndarray, proposed: np.ndarray) -> np.ndarray:
        """:meth:`_act` under the JIT (one RK4 step per check period) for batches of two or
        more observations (float32 or float64), ``rho = 0`` and ``on_unavoidable="update"``: the
        observations decoded, ``V`` predicted and the actions decided in compiled loops
        (:func:`etc_gym.envs.jit.shield_decisions`); the states whose hold breaks the certificate
        are kept for the count of unavoidable breaches.  The same actions and counters."""
        decode, decide = jit_shield_decisions()
        b, n = batch.shape[0], self.plant.n
        x, z = np.empty((b, n)), np.empty((b, n))  # C order: the compiled loops read row b's values together
        decode(batch, x, z)
        v_now, v_held = np.empty(b), np.empty(b)
        jit_shield_predictions(self.plant)[0](x, z, self.dt, v_now, v_held)
        actions = proposed.astype(np.int64)
        n_updates = int(np.count_nonzero(actions))
        kept = self._kept
        if not kept.has_room(n, b):
            if kept.count:
                self._flush_pending()
            kept.make_room(n, b)
        kept.count, n_forced = decide(v_now, v_held, self.margin, actions, x, kept.x, kept.target, kept.count)
        self.checks += b
        self.policy_updates += n_updates
        self.forced += n_forced
        if self._pending_count >= PENDING_ROWS:
            self._flush_pending()
        return actions

    def describe(self) -> dict[str, Any]:
        inner = getattr(self.policy, "describe", None)
        try:
            inner_d = dict(inner()) if callable(inner) else {"policy": type(self.policy).__name__}
        except Exception:
            inner_d = {"policy": type(self.policy).__name__}
        out: dict[str, Any] = {"rule": self.name, "rho": self.rho, "inner": inner_d}
        if self.on_unavoidable != "update":
            out["on_unavoidable"] = self.on_unavoidable
        return out
