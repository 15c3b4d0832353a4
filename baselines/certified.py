"""Certified triggers: a shield for any trigger, the greedy certified rule, dynamic triggering.

* :class:`Shield` wraps any trigger policy (the batched SB3 ``predict``) and forces an update at
  a check instant where holding the control would break the certificate

      ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``,   ``rho`` in ``[0, 1)``,

  predicted with the nominal model over one check period: ``V`` held / updated with the plant's
  generated RK4 step (:attr:`PlantKernels.substep`, the function the environment integrates
  with, the same ``substeps``), ``V_cont`` with the closed-loop step
  (:attr:`PlantKernels.closed_loop_substep`: ``x' = f(x, K(x))``, ``K`` recomputed at every RK4
  stage) from the *current* state.  ``rho = 0`` asks only that ``V`` not grow.
* :class:`GreedyCertified` (rule ``"greedy_certified"``) is the shield around "never update":
  update only where holding would break the certificate.
* :class:`DynamicSigmaSF` (rule ``"dynamic_sigma_sf"``) is Girard's dynamic event triggering
  (IEEE TAC 2015) on the paper's threshold of eq. ``sigma_sf``.

``V = |y| + sqrt(w' P w)`` is the Lyapunov function of eq. ``lyap_prop2``.

**What the certificate guarantees, and what it does not.**

* Only at check instants: at every check instant where *some* action keeps the certificate for
  the nominal model, the shield's action keeps it.  Nothing is said about ``V`` between check
  instants.
* Only with the nominal model: the prediction integrates the plant's own equations with the
  environment's RK4 kernel; a plant that differs from its model (disturbances, parameter error,
  another integrator) is not covered.
* ``V`` is only a *local* Lyapunov function: far from the origin (the MIP's start, Example 2's
  ``P2`` set) ``V`` can grow under every action, even under continuous control.  There the
  breach is *unavoidable*; the shield counts such instants (``unavoidable``) and, by default,
  updates (the continuous controller's choice, ``on_unavoidable="update"``).
* The decisions are made on the observation (float32): the certificate is evaluated at the
  float32-rounded state.  :mod:`etc_gym.evaluation.certificate` measures it on the exact states.

These rules act at check instants only: they declare ``monitoring = "check_instants"``, which
continuous monitoring (:mod:`etc_gym.evaluation.continuous`) refuses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from contextlib import nullcontext
from typing import Any

import numpy as np

from etc_gym.baselines.rules import NeverUpdate, SigmaSF, TriggeringRule
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.jit import jit_requested
from etc_gym.envs.jit import shield_decisions as jit_shield_decisions
from etc_gym.envs.jit import shield_predictions as jit_shield_predictions
from etc_gym.envs.observation import finite_observations
from etc_gym.errors import EtcGymError
from etc_gym.plants.numeric import Plant

__all__ = [
    "CHECK_INSTANTS",
    "DynamicSigmaSF",
    "GreedyCertified",
    "Shield",
    "ShieldError",
    "certificate",
    "check_rho",
    "dynamic_gain",
    "predict_closed_loop",
    "predict_held",
]

CHECK_INSTANTS = "check_instants"
"""The ``monitoring`` of rules that decide only at check instants (refused by continuous monitoring)."""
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


class ShieldError(EtcGymError, ValueError):
    """Bad shield input: rho, a policy without ``predict``, or a plant / environment mismatch."""


# -- nominal-model predictions, batched over (B, n) ------------------------------------------------
def predict_held(plant: Plant, x: np.ndarray, u: np.ndarray, dt: float, substeps: int = 1) -> np.ndarray:
    """``x(t + dt)`` with ``u`` held: ``substeps`` steps of :attr:`PlantKernels.substep` (the
    environment's own step; its new state alone, :attr:`PlantKernels.rk4`), ``(B, n)``; no domain check."""
    kernel, n = plant.kernels.rk4, plant.n  # substep's new state alone (no domain check, no cost)
    h = dt / substeps
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    with np.errstate(all="ignore"):
        for _ in range(substeps):
            x = np.asarray(kernel.rows((x, u), (h,))[:n], dtype=float).T.reshape(x.shape)
    return x


def predict_closed_loop(plant: Plant, x: np.ndarray, dt: float, substeps: int = 1) -> np.ndarray:
    """``x_cont(t + dt)`` of the continuous controller: ``substeps`` steps of
    :attr:`PlantKernels.closed_loop_substep` (RK4 on ``f(x, K(x))``; its new state alone,
    :attr:`PlantKernels.closed_loop_rk4`), ``(B, n)``; no domain check."""
    kernel, n = plant.kernels.closed_loop_rk4, plant.n
    h = dt / substeps
    x = np.asarray(x, dtype=float)
    with np.errstate(all="ignore"):
        for _ in range(substeps):
            x = np.asarray(kernel.rows((x,), (h,))[:n], dtype=float).T.reshape(x.shape)
    return x


def _lyapunov_now_and_held(plant: Plant, x: np.ndarray, x_held: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``V(x)`` and ``V`` after one RK4 step of ``dt`` with ``K(x_held)`` held, ``(B,)`` each: the
    values of :attr:`PlantKernels.lyapunov_now_and_held`; a batch evaluates ``V`` once, on both
    states side by side (fewer array operations; elementwise, so the same values)."""
    kernels = plant.kernels
    if x.shape[0] == 1:
        return kernels.lyapunov_now_and_held.rows((x, x_held), (dt,))  # type: ignore[return-value]
    columns = list(x.T)
    new = kernels.rk4.array_fn(*columns, *kernels.control.array_fn(*x_held.T), dt)
    (both,) = kernels.lyapunov.array_fn(*[np.concatenate((a, b)) for a, b in zip(columns, new)])
    b = x.shape[0]
    return both[:b], both[b:]


def _lyapunov(plant: Plant, x: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):
        return np.asarray(plant.kernels.lyapunov.rows((np.asarray(x, dtype=float),))[0], dtype=float).reshape(-1)


def certificate(
    plant: Plant,
    x: np.ndarray,
    x_held: np.ndarray,
    dt: float,
    substeps: int = 1,
    rho: float = 0.0,
    rtol: float = 0.0,
    lazy: bool = False,
) -> dict[str, np.ndarray]:
    """The certificate at a check instant for states ``x`` and held states ``x_held`` (``(B, n)``).

    :param lazy: with ``rho = 0``, predict ``V_update`` only where holding breaks the
        certificate (``update_ok`` True and ``V_update``, ``V_cont`` not computed elsewhere:
        ``V_update`` NaN, ``V_cont`` set to ``V``): what counting breaches needs, at a third of the cost.
    :returns: ``V`` now, the predicted ``V_hold`` / ``V_update`` after one check period,
        ``V_cont`` of the continuous controller, ``target = V - rho (V - V_cont)``, and
        ``hold_ok`` / ``update_ok`` (``V_next <= target + rtol |V|``; False where not finite).
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    x_held = np.atleast_2d(np.asarray(x_held, dtype=float))
    if x.shape[0] == 1 and x_held.shape[0] == 1:
        try:
            values = _certificate_floats(plant, x[0].tolist(), x_held[0].tolist(), dt, substeps)
        except (ArithmeticError, ValueError, TypeError):
            pass  # e.g. a division by zero on floats: the arrays give inf / nan, as for any batch
        else:
            v_now, v_hold, v_update, v_cont = (np.array([v]) for v in values)
            return _certificate_dict(v_now, v_hold, v_update, v_cont, rho, rtol)
    v_now = _lyapunov(plant, x)
    v_hold = _lyapunov(plant, predict_held(plant, x, plant.control(x_held), dt, substeps))
    if rho == 0.0 and lazy:  # the target is V itself; V_update only where holding breaks it
        slack = rtol * np.abs(v_now)
        with np.errstate(invalid="ignore"):
            rows = np.flatnonzero(~(np.isfinite(v_hold) & (v_hold <= v_now + slack)))
        v_update = np.full_like(v_now, np.nan)
        if rows.size:
            v_update[rows] = _lyapunov(plant, predict_held(plant, x[rows], plant.control(x[rows]), dt, substeps))
        out = _certificate_dict(v_now, v_hold, v_update, v_now, 0.0, rtol)
        out["update_ok"][out["hold_ok"]] = True
        return out
    v_update = _lyapunov(plant, predict_held(plant, x, plant.control(x), dt, substeps))
    v_cont = _lyapunov(plant, predict_closed_loop(plant, x, dt, substeps))
    return _certificate_dict(v_now, v_hold, v_update, v_cont, rho, rtol)


def _certificate_floats(
    plant: Plant, x: list[float], x_held: list[float], dt: float, substeps: int
) -> tuple[float, float, float, float]:
    """``V``, ``V_hold``, ``V_update``, ``V_cont`` of one state on Python floats: the generated
    kernels' float forms, which give the array path's values bit for bit (a batch of one)."""
    control, lyapunov = plant.kernels.control.scalar_fn, plant.kernels.lyapunov.scalar_fn
    with np.errstate(all="ignore"):
        return (
            float(lyapunov(*x)[0]),
            _v_held_floats(plant, x, control(*x_held), dt, substeps),
            _v_held_floats(plant, x, control(*x), dt, substeps),
            _v_closed_loop_floats(plant, x, dt, substeps),
        )


def _v_held_floats(plant: Plant, x: Sequence[float], u: Sequence[float], dt: float, substeps: int) -> float:
    """``V`` after one check period of ``substeps`` RK4 steps with ``u`` held, on Python floats."""
    rk4, h = plant.kernels.rk4.scalar_fn, dt / substeps
    for _ in range(substeps):
        x = rk4(*x, *u, h)
    return float(plant.kernels.lyapunov.scalar_fn(*x)[0])


def _v_closed_loop_floats(plant: Plant, x: Sequence[float], dt: float, substeps: int) -> float:
    """``V`` after one check period of the continuous controller's closed loop, on Python floats."""
    step, h = plant.kernels.closed_loop_rk4.scalar_fn, dt / substeps
    for _ in range(substeps):
        x = step(*x, h)
    return float(plant.kernels.lyapunov.scalar_fn(*x)[0])


def _certificate_dict(
    v_now: np.ndarray, v_hold: np.ndarray, v_update: np.ndarray, v_cont: np.ndarray, rho: float, rtol: float
) -> dict[str, np.ndarray]:
    target = v_now - rho * (v_now - v_cont)
    slack = rtol * np.abs(v_now)
    with np.errstate(invalid="ignore"):
        hold_ok = np.isfinite(v_hold) & (v_hold <= target + slack)
        update_ok = np.isfinite(v_update) & (v_update <= target + slack)
    return {
        "V": v_now,
        "V_hold": v_hold,
        "V_update": v_update,
        "V_cont": v_cont,
        "target": target,
        "hold_ok": hold_ok,
        "update_ok": update_ok,
    }


def check_rho(rho: Any) -> float:
    """``rho`` as a float in ``[0, 1)``.

    :raises ShieldError: for anything else (also NaN, booleans and strings).
    """
    if isinstance(rho, bool) or not isinstance(rho, (int, float, np.integer, np.floating)):
        raise ShieldError(f"rho must be a number in [0, 1), got {rho!r}")
    value = float(rho)
    if not 0.0 <= value < 1.0:
        raise ShieldError(f"rho must lie in [0, 1) (0: V non-increasing at check instants), got {rho!r}")
    return value


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ShieldError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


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
        proposed = np.asarray(proposed).reshape(-1).astype(np.int64)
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
        unavoidable = not hold_ok and not update_ok
        need = not hold_ok if self.on_unavoidable == "update" else (not hold_ok and update_ok)
        forced = action == 0 and need
        self.checks += 1
        self.policy_updates += int(action != 0)
        self.forced += int(forced)
        self.unavoidable += int(unavoidable)
        masks = {
            "hold_ok": np.array([hold_ok]),
            "update_ok": np.array([update_ok]),
            "forced": np.array([forced]),
            "unavoidable": np.array([unavoidable]),
        }
        return np.array([1 if forced else action], dtype=np.int64), masks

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
        hold_ok = np.isfinite(v_hold) & (v_hold <= target)
        if self.margin:
            hold_ok &= v_hold <= target - self.margin * np.abs(v_now)
        return hold_ok, target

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
        hold_ok = math.isfinite(v_hold) and v_hold <= target
        if self.margin:
            hold_ok = hold_ok and v_hold <= target - self.margin * abs(v_now)
        return bool(hold_ok), target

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
        raise TypeError("a shield decides from the wrapped policy's actions; call predict()")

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


class GreedyCertified(Shield):
    """The greedy certified rule: the shield around "never update" (update only where holding
    would break ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``); myopic, one check period ahead.

    :param plant: the plant; :param rho: in ``[0, 1)``; other parameters as :class:`Shield`.
    """

    name = "greedy_certified"

    def __init__(
        self,
        plant: Plant,
        rho: float = 0.0,
        dt: float | None = None,
        substeps: int = 1,
        on_unavoidable: str = "update",
    ) -> None:
        if not isinstance(plant, Plant):
            raise ShieldError(f"plant must be an etc_gym Plant, got {type(plant)!r}")
        super().__init__(NeverUpdate(plant), plant, rho=rho, dt=dt, substeps=substeps, on_unavoidable=on_unavoidable)

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rule": self.name, "rho": self.rho}
        if self.on_unavoidable != "update":
            out["on_unavoidable"] = self.on_unavoidable
        return out


# -- dynamic event triggering (Girard 2015) on the threshold of eq. sigma_sf -----------------------
def dynamic_gain(plant: Plant) -> float:
    """``m_p2 = ||P B_2 K_11|| / sqrt(lmin(P))``, the gain of ``|e_v|`` in ``V'`` (proof of Proposition
    ``second_new_proposition``); exact where ``N_1, N_2`` do not depend on ``e_v`` (Examples 1, 2)."""
    a = plant.analysis
    b2k11 = np.asarray(a.B2K1, dtype=float)[:, plant.k :]
    p = np.asarray(a.P, dtype=float)
    return float(np.linalg.norm(p @ b2k11, 2) / math.sqrt(np.linalg.eigvalsh(p).min()))


class DynamicSigmaSF(TriggeringRule):
    """Dynamic triggering on eq. ``sigma_sf`` (Girard, IEEE TAC 2015).

    ``r = sigma S(x) - |e_v|`` with ``S = |w| + |y|^(p+1)``; an internal variable
    ``eta' = -lam eta + r``, ``eta(0) = eta0 >= 0``; hold while ``eta + theta r >= 0``, update when
    ``eta + theta r < 0``.  ``theta -> inf`` is the static rule ``sigma_sf``.

    **Certificate.**  From eq. ``comp_3``, for any error, ``V' <= -w_s - g r`` with
    ``g = m_p2 + kappa_e`` (``kappa_e``: the part of ``kappa`` from the ``e_v``-dependence of
    ``N_1, N_2``) and ``w_s >= 0`` under the paper's conditions on ``sigma`` (eqs. ``sigma_sf``,
    ``ensure``, ``ensure_2``).  Girard's lemma gives ``eta >= 0``, and for ``W = V + c eta``:
    ``W' <= -w_s - c lam eta + (c - g) r``.  With ``c = g`` this decreases for **every**
    ``lam > 0, theta > 0``; with ``c < g`` it needs ``c >= g / (1 + lam theta)``.  For Examples 1
    and 2 (input linear, ``K`` linear) ``kappa_e = 0``, so ``c = m_p2`` (:attr:`gain`:
    2 for Example 1, 5.546 for Example 2) and any ``lam, theta > 0`` work; with ``eta0 = 0``,
    ``V(t) <= W(t) <= V(0)`` keeps the paper's sub-level set.  For a plant with ``kappa_e > 0``
    (the MIP) the guarantee needs ``lam theta >= kappa_e / m_p2``, not checked here.  The static
    rule's ``tau_1`` remains a lower bound on inter-event times (``eta >= 0``).

    **At check instants** (what is implemented): ``eta_{k+1} = a eta_k + b r_k^+``,
    ``a = exp(-lam dt)``, ``b = (1 - a) / lam``, ``r_k^+`` after the decision at ``t_k``
    (``sigma S(x_k)`` after an update); update at ``t_k`` iff ``eta_k + theta r_k^- < 0``.  With
    ``theta >= theta_min = (exp(lam dt) - 1) / lam`` (about ``dt``) ``eta_k >= 0`` exactly; the
    decrease of ``W`` between check instants is the continuous one up to the ``O(dt^2)`` error of
    the left-point quadrature, checked numerically (tests).  As for the static rule, nothing is
    claimed outside the region where ``V`` is a Lyapunov function (Example 2's ``P2`` start).

    SB3 ``predict``; the recurrent ``state`` is a ``(B, 2)`` array ``(eta_k, r_k^+)``: pass it back
    (:func:`etc_gym.evaluation.evaluate` does).  ``state=None`` or ``episode_start`` True starts an
    episode (``eta = eta0``).

    :param plant: the plant; ``sigma``, ``manifold``, ``order``: as for ``sigma_sf``.
    :param lam: decay rate ``lambda > 0`` [1/s]; :param theta: ``theta > 0`` [s];
    :param eta0: ``eta(0) >= 0``; :param dt: check period (the plant's task default if None).
    :raises ValueError: for non-positive ``lam`` / ``theta`` or negative ``eta0``.
    """

    name = "dynamic_sigma_sf"
    monitoring = CHECK_INSTANTS

    def __init__(
        self,
        plant: Plant,
        lam: float = 1.0,
        theta: float = 1.0,
        eta0: float = 0.0,
        sigma: float | str | None = None,
        manifold: str | None = None,
        order: int | None = None,
        dt: float | None = None,
    ) -> None:
        super().__init__(plant)
        for label, val in (("lam", lam), ("theta", theta)):
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val <= 0:
                raise ValueError(f"{label} must be a positive finite number, got {val!r}")
        if isinstance(eta0, bool) or not isinstance(eta0, (int, float)) or not math.isfinite(eta0) or eta0 < 0:
            raise ValueError(f"eta0 must be a non-negative number, got {eta0!r}")
        self.lam, self.theta, self.eta0 = float(lam), float(theta), float(eta0)
        self.static = SigmaSF(plant, sigma=sigma, manifold=manifold, order=order)
        self.sigma = self.static.sigma
        dt = plant.task.dt if dt is None else dt
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        self.a = math.exp(-self.lam * self.dt)
        self.b = -math.expm1(-self.lam * self.dt) / self.lam
        self.gain = dynamic_gain(plant)

    @property
    def theta_min(self) -> float:
        """``(exp(lam dt) - 1) / lam``: for ``theta >= theta_min``, ``eta_k >= 0`` at every check instant."""
        return self.b / self.a

    def margin(self, x: np.ndarray, x_held: np.ndarray) -> np.ndarray:
        """``r = sigma S(x) - |e_v|``, ``(B,)``."""
        x = np.atleast_2d(x)
        return -self.static.trigger_function(x, x_held, np.zeros(x.shape[0]))

    def trigger_function(self, x: np.ndarray, x_held: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        raise TypeError("the dynamic rule has an internal variable; call predict() with its state")

    def step(
        self, x: np.ndarray, x_held: np.ndarray, state: np.ndarray | None, episode_start: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions and the new ``(B, 2)`` state ``(eta_k, r_k^+)`` for states / held states ``(B, n)``."""
        x = np.atleast_2d(x)
        batch = x.shape[0]
        r_minus = self.margin(x, x_held)
        eta = np.full(batch, self.eta0)
        if state is not None:
            prev = np.asarray(state, dtype=float).reshape(batch, 2)
            integrated = self.a * prev[:, 0] + self.b * prev[:, 1]
            start = np.zeros(batch, bool) if episode_start is None else np.asarray(episode_start, bool).reshape(batch)
            eta = np.where(start, self.eta0, integrated)
        update = eta + self.theta * r_minus < 0
        r_plus = np.where(update, self.margin(x, x), r_minus)
        return update.astype(np.int64), np.stack([eta, r_plus], axis=1)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        decoded, single = self.decode_observation(observation)
        actions, new_state = self.step(decoded.state, decoded.held_state, state, episode_start)
        return (actions[0] if single else actions), new_state

    def describe(self) -> dict[str, Any]:
        return {"rule": self.name, "sigma": self.sigma, "lam": self.lam, "theta": self.theta, "eta0": self.eta0}
