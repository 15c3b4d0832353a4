"""Integration of the plant under a held input.

:func:`integrate_held` is the fixed-step batched integrator every environment uses;
:func:`solve_ivp_held` is the tight-tolerance reference used to check it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from etc_gym.errors import EtcGymWarning
from etc_gym.plants.numeric import Plant

__all__ = [
    "HeldStepResult",
    "IntegratorAccuracyWarning",
    "ACCURATE_STEP",
    "integrate_held",
    "integrate_held_unchecked",
    "rk4_substep",
    "solve_ivp_held",
    "fastest_rate",
    "suggested_substeps",
]

ACCURATE_STEP = 0.15
"""Largest ``h * lambda`` the guard accepts for the fastest linear mode of rate ``lambda``: RK4's
local relative error ``(h lambda)^5 / 120`` is then below 1e-6, and over one check period the
state stays within about 2e-5 of ``solve_ivp`` on the paper's plants (tests/test_numerical_honesty.py).
The plants' default and training check periods are well inside it (the MIP's 20 ms training
period: ``h lambda = 0.11``, 2e-8 off over one period)."""


class IntegratorAccuracyWarning(EtcGymWarning):
    """The RK4 step ``dt / substeps`` is long against the plant's fastest linear mode."""


def fastest_rate(plant: Plant) -> float:
    """The largest ``|lambda|`` of the linearization held (``A``) or updated every step (``A + B K``), 1/s."""
    a = plant.analysis
    held = np.abs(np.linalg.eigvals(a.A)).max()
    closed = np.abs(np.linalg.eigvals(a.A + a.B @ a.K)).max()
    return float(max(held, closed))


def suggested_substeps(plant: Plant, dt: float) -> int:
    """The fewest RK4 steps per check period with ``h * fastest_rate <= ACCURATE_STEP``."""
    return max(1, int(np.ceil(dt * fastest_rate(plant) / ACCURATE_STEP - 1e-12)))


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
    """One classical Runge-Kutta step of length ``h`` with ``u`` held, batched over ``x`` (``(..., n)``).

    Evaluates the plant's generated RK4 step (:attr:`Plant.kernels.substep`), the function
    :func:`integrate_held` uses.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    out = plant.kernels.substep(*[x[..., i] for i in range(plant.n)], *[u[..., j] for j in range(plant.m)], h)
    return np.stack(np.broadcast_arrays(*out[: plant.n]), axis=-1)


def integrate_held(plant: Plant, x: np.ndarray, u: np.ndarray, dt: float, substeps: int) -> HeldStepResult:
    """Advance a batch ``x`` (shape ``(B, n)``) by ``dt`` with ``u`` (``(B, m)``) held.

    ``substeps`` RK4 steps of ``dt / substeps``.  A batch element that leaves the domain stops at
    the first substep outside it (its state is reported there, its cost up to there).
    """
    with np.errstate(all="ignore"):
        return integrate_held_unchecked(plant, np.asarray(x, dtype=float), np.asarray(u, dtype=float), dt, substeps)


def integrate_held_unchecked(plant: Plant, x: np.ndarray, u: np.ndarray, dt: float, substeps: int) -> HeldStepResult:
    """:func:`integrate_held` for float arrays, to be called with floating-point errors ignored (the hot path)."""
    n = plant.n
    kernel = plant.kernels.substep
    h = dt / substeps
    scalars = (h,)
    cost = None
    alive = None  # None while every element is alive and finite (the common case, no masks needed)
    for _ in range(substeps):
        out = kernel.rows((x, u), scalars)
        x_new = np.asarray(out[:n]).T
        inside = np.asarray(out[n], dtype=bool)
        increment = out[n + 1]  # h/2 (|x|^2 + |x_new|^2): the trapezoidal rule on this substep
        if alive is None and np.count_nonzero(inside) == inside.shape[0]:
            x = x_new
            cost = increment if cost is None else cost + increment
            continue
        if alive is None:
            alive = np.ones(x.shape[0], dtype=bool)
            failed = np.zeros(x.shape[0], dtype=bool)
            non_finite = np.zeros(x.shape[0], dtype=bool)
            if cost is None:
                cost = np.zeros(x.shape[0])
        finite = np.all(np.isfinite(x_new), axis=-1)
        if not finite.all():
            non_finite |= alive & ~finite
            x_new = np.where(finite[:, None], x_new, x)
            sq = x[:, 0] * x[:, 0]  # |x|^2 summed left to right, as the compiled step (etc_gym/envs/jit.py) sums it
            for i in range(1, x.shape[1]):
                sq = sq + x[:, i] * x[:, i]
            increment = np.where(finite, increment, (0.5 * h) * (sq + sq))
        x_new = np.where(alive[:, None], x_new, x)
        cost = cost + np.where(alive, increment, 0.0)
        failed |= alive & ~inside
        alive &= inside
        x = x_new
        if not alive.any():
            break
    if alive is None:
        failed = np.zeros(x.shape[0], dtype=bool)
        non_finite = np.zeros(x.shape[0], dtype=bool)
    if cost is None:  # substeps >= 1 always sets it; for the type checker
        cost = np.zeros(x.shape[0])
    return HeldStepResult(state=x, state_cost=cost, failed=failed, non_finite=non_finite)


def solve_ivp_held(
    plant: Plant, x0: np.ndarray, u: np.ndarray, t_span: float, rtol: float = 1e-11, atol: float = 1e-13
) -> np.ndarray:
    """Reference solution of ``x' = f(x, u)`` with ``u`` held, by ``scipy.integrate.solve_ivp`` (DOP853)."""
    from scipy.integrate import solve_ivp  # lazy: it costs ~0.5 s at import and only references need it

    u = np.asarray(u, dtype=float)

    def rhs(_t: float, state: np.ndarray) -> np.ndarray:
        return plant.vector_field(state[None, :], u[None, :])[0]

    sol = solve_ivp(rhs, (0.0, t_span), np.asarray(x0, dtype=float), method="DOP853", rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return sol.y[:, -1]
