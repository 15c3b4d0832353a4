"""The certificate of the certified triggers, predicted with the nominal model.

At a check instant the certificate asks ``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``,
``rho`` in ``[0, 1)``: ``V`` held / updated after one check period with the plant's generated RK4
step (:attr:`PlantKernels.substep`, the function the environment integrates with, the same
``substeps``), ``V_cont`` with the closed-loop step (:attr:`PlantKernels.closed_loop_substep`) from
the *current* state.  :func:`certificate` evaluates it for a batch (and on Python floats for one
state, the same values bit for bit); :class:`~etc_gym.baselines.shield.Shield` decides with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from etc_gym.errors import EtcGymError
from etc_gym.plants.numeric import Plant

__all__ = [
    "ShieldError",
    "certificate",
    "check_rho",
    "predict_closed_loop",
    "predict_held",
]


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
