"""Integration of the plant under a held input.

:func:`integrate_held` is the fixed-step batched integrator every environment uses;
:func:`solve_ivp_held` is the tight-tolerance reference used to check it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from etc_gym.plants.numeric import Plant

__all__ = ["HeldStepResult", "integrate_held", "rk4_substep", "solve_ivp_held"]


@dataclass
class HeldStepResult:
    """Outcome of integrating ``x' = f(x, u)`` with ``u`` held over one check period.

    :param state: state at the end of the period, or at the first substep that left the domain
        (for a non-finite substep: the last finite state).
    :param state_cost: ``int |x|^2 dt`` over the period (trapezoidal rule on the substeps).
    :param failed: the trajectory left the domain or became non-finite during the period.
    :param non_finite: the integration produced a non-finite value.
    """

    state: np.ndarray
    state_cost: np.ndarray
    failed: np.ndarray
    non_finite: np.ndarray


def rk4_substep(plant: Plant, x: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
    """One classical Runge-Kutta step of length ``h`` with ``u`` held, batched over ``x``."""
    k1 = plant.vector_field(x, u)
    k2 = plant.vector_field(x + (0.5 * h) * k1, u)
    k3 = plant.vector_field(x + (0.5 * h) * k2, u)
    k4 = plant.vector_field(x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def integrate_held(plant: Plant, x: np.ndarray, u: np.ndarray, dt: float, substeps: int) -> HeldStepResult:
    """Advance a batch ``x`` (shape ``(B, n)``) by ``dt`` with ``u`` (``(B, m)``) held.

    ``substeps`` RK4 steps of ``dt / substeps``.  A batch element that leaves the domain stops at
    the first substep outside it (its state is reported there, its cost up to there).
    """
    h = dt / substeps
    alive = np.ones(x.shape[0], dtype=bool)
    failed = np.zeros(x.shape[0], dtype=bool)
    non_finite = np.zeros(x.shape[0], dtype=bool)
    cost = np.zeros(x.shape[0])
    sq_prev = np.einsum("bi,bi->b", x, x)
    for _ in range(substeps):
        with np.errstate(all="ignore"):
            x_new = rk4_substep(plant, x, u, h)
        finite = np.all(np.isfinite(x_new), axis=-1)
        if not finite.all():
            non_finite |= alive & ~finite
            x_new = np.where(finite[:, None], x_new, x)
        inside = plant.in_domain(x_new) & finite
        x_new = np.where(alive[:, None], x_new, x)
        sq_new = np.einsum("bi,bi->b", x_new, x_new)
        cost = cost + np.where(alive, 0.5 * h * (sq_prev + sq_new), 0.0)
        failed |= alive & ~inside
        alive &= inside
        x, sq_prev = x_new, sq_new
        if not alive.any():
            break
    return HeldStepResult(state=x, state_cost=cost, failed=failed, non_finite=non_finite)


def solve_ivp_held(
    plant: Plant, x0: np.ndarray, u: np.ndarray, t_span: float, rtol: float = 1e-11, atol: float = 1e-13
) -> np.ndarray:
    """Reference solution of ``x' = f(x, u)`` with ``u`` held, by ``scipy.integrate.solve_ivp`` (DOP853)."""
    u = np.asarray(u, dtype=float)

    def rhs(_t: float, state: np.ndarray) -> np.ndarray:
        return plant.vector_field(state[None, :], u[None, :])[0]

    sol = solve_ivp(rhs, (0.0, t_span), np.asarray(x0, dtype=float), method="DOP853", rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return sol.y[:, -1]
