"""Integration of the plant under a held input: the accuracy guard of the fixed step, and references.

:func:`integrate_held` runs the environment's own integration (the RK4 substeps of
:func:`etc_gym.envs.step.advance`) on a batch; :func:`solve_ivp_held` is the tight-tolerance
reference used to check it; :func:`suggested_substeps` is the guard every environment applies.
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


def integrate_held(plant: Plant, x: np.ndarray, u: np.ndarray, dt: float, substeps: int) -> HeldStepResult:
    """Advance a batch ``x`` (shape ``(B, n)``) by ``dt`` with ``u`` (``(B, m)``) held: the
    environment's own integration (:func:`etc_gym.envs.step.advance`, compiled,
    :func:`etc_gym.envs.loops.advance_rows`), ``substeps`` RK4 steps of ``dt / substeps``.

    A batch element that leaves the domain stops at the first substep outside it (its state is
    reported there, its cost up to there; a non-finite one at its last finite state).

    :raises ValueError: a bad ``dt`` or ``substeps``.
    """
    from etc_gym.envs.compiled import compiled_plant
    from etc_gym.envs.config import EnvConfig

    settings = EnvConfig(dt=dt, horizon=dt, substeps=substeps).step_settings(plant)
    x = np.ascontiguousarray(np.atleast_2d(np.asarray(x, dtype=float)))
    u = np.ascontiguousarray(np.asarray(u, dtype=float).reshape(x.shape[0], plant.m))
    rows = x.shape[0]
    state, cost = np.empty_like(x), np.empty(rows)
    failed, non_finite = np.empty(rows, dtype=bool), np.empty(rows, dtype=bool)
    compiled_plant(plant).advance_rows(x, u, settings, state, cost, failed, non_finite)
    return HeldStepResult(state=state, state_cost=cost, failed=failed, non_finite=non_finite)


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
