"""An independent numpy reference of the check period, the oracle of the tests (not part of etc-gym).

The package runs one step, :func:`etc_gym.envs.step.check_period`, compiled on tuples.  This module
computes the same check period the way the environment was first written: on whole ``(B, n)``
arrays with masks, from the paper's definitions (RK4 with the input held, the failure rule,
``V`` and the norms from the plant's array kernels, the reward, the observation), nominal and under
every scenario (disturbance, noise, mismatch, delay, lost updates, with the draws taken in the
environment's order from the episodes' buffers).  Where a plant's vector field calls a
transcendental function, its values are libm's (the float kernels, row by row), as the compiled
step's are; everything else is numpy arithmetic in the order the definitions are written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.scenario import Scenario
from etc_gym.envs.step_observation import log10_values
from etc_gym.plants.numeric import Plant

LOG_FLOOR, LOG_LOW, LOG_HIGH = 1e-12, -12.0, 6.0


def vector_field(plant: Plant, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``f(x, u)`` on ``(B, n)`` rows; libm's values for a vector field with transcendental functions."""
    kernel = plant.kernels.vector_field
    names = plant.kernels.scalar_source().names - {"numpy.sqrt"}
    if names:  # row by row on floats: libm's functions (numpy's SIMD loops may differ in the last bit)
        return np.array([kernel.scalar_fn(*xi, *ui) for xi, ui in zip(x.tolist(), u.tolist())], dtype=float).reshape(
            x.shape
        )
    return np.stack(np.broadcast_arrays(*kernel(*x.T, *u.T)), axis=-1).reshape(x.shape)


def rk4(plant: Plant, x: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
    k1 = vector_field(plant, x, u)
    k2 = vector_field(plant, x + (0.5 * h) * k1, u)
    k3 = vector_field(plant, x + (0.5 * h) * k2, u)
    k4 = vector_field(plant, x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def closed_loop_rk4(plant: Plant, true_plant: Plant, x: np.ndarray, d: np.ndarray | None, h: float) -> np.ndarray:
    def field(z: np.ndarray) -> np.ndarray:
        u = plant.control(z)
        return vector_field(true_plant, z, u if d is None else u + d)

    k1 = field(x)
    k2 = field(x + (0.5 * h) * k1)
    k3 = field(x + (0.5 * h) * k2)
    k4 = field(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def square_norm(x: np.ndarray) -> np.ndarray:
    total = x[:, 0] * x[:, 0]
    for i in range(1, x.shape[1]):
        total = total + x[:, i] * x[:, i]
    return total


@dataclass
class Held:
    state: np.ndarray
    cost: np.ndarray
    failed: np.ndarray
    non_finite: np.ndarray


def integrate(plant: Plant, x: np.ndarray, u: np.ndarray, h: float, substeps: int) -> Held:
    """``substeps`` RK4 steps of ``h`` with ``u`` held, rows stopping at the first substep that
    leaves the domain (a non-finite one keeps its last finite state and costs staying there)."""
    rows = x.shape[0]
    alive = np.ones(rows, dtype=bool)
    failed = np.zeros(rows, dtype=bool)
    non_finite = np.zeros(rows, dtype=bool)
    cost = np.zeros(rows)
    with np.errstate(all="ignore"):
        for _ in range(substeps):
            new = rk4(plant, x, u, h)
            increment = (0.5 * h) * (square_norm(x) + square_norm(new))
            inside = plant.in_domain(new)
            finite = np.all(np.isfinite(new), axis=1)
            stuck = ~finite
            new = np.where(stuck[:, None], x, new)
            increment = np.where(stuck, (0.5 * h) * (square_norm(x) + square_norm(x)), increment)
            non_finite |= alive & stuck
            cost = cost + np.where(alive, increment, 0.0)
            x = np.where(alive[:, None], new, x)
            failed |= alive & ~inside
            alive &= inside
    return Held(x, cost, failed, non_finite)


def lyapunov(plant: Plant, x: np.ndarray) -> np.ndarray:
    return np.asarray(plant.kernels.lyapunov(*x.T)[0], dtype=float).reshape(x.shape[0])


def diagnostics(plant: Plant, x: np.ndarray, z: np.ndarray) -> list[np.ndarray]:
    with np.errstate(all="ignore"):
        return [np.asarray(v, dtype=float).reshape(x.shape[0]) for v in plant.kernels.diagnostics(*x.T, *z.T)]


def observation(plant: Plant, seen: np.ndarray, z: np.ndarray, since: np.ndarray) -> np.ndarray:
    """The float32 observation (the log features with the step's ``log10``,
    :func:`etc_gym.envs.step_observation.log10_values`, tested against libm's in tests/test_step.py; clipped)."""
    _, _, ev, ts, yw = diagnostics(plant, seen, z)

    def feature(values: np.ndarray) -> np.ndarray:
        logs = np.empty(values.shape[0])
        log10_values(np.asarray(values, dtype=float) + LOG_FLOOR, logs)
        return np.array([LOG_LOW if v < LOG_LOW else (LOG_HIGH if v > LOG_HIGH else v) for v in logs.tolist()])

    columns = [seen, z - seen, since[:, None], feature(ev)[:, None], feature(ts)[:, None], feature(yw)[:, None]]
    return np.concatenate(columns, axis=1).astype(np.float32)


@dataclass
class OracleBatch:
    """The oracle's episodes: the state and what the step needs, with the draws' buffers."""

    state: np.ndarray
    held_state: np.ndarray
    held_input: np.ndarray
    measured: np.ndarray
    disturbance: np.ndarray
    time: np.ndarray
    last_event_time: np.ndarray
    steps: np.ndarray
    lyapunov: np.ndarray


class OracleStep:
    """The check period of ``plant`` under ``config`` on arrays (see the module docstring).

    :param draws: ``(noise, disturbance, loss)`` callables ``take(kind, rows, count)`` returning the
        next ``count`` draws of each row in ``rows`` (advancing them), or None for a nominal model.
    """

    def __init__(self, plant: Plant, config: EnvConfig) -> None:
        self.plant = plant
        self.config = config.resolved(plant)
        self.scenario: Scenario = self.config.scenario
        self.dt = float(self.config.dt)
        self.substeps = int(self.config.substeps)
        self.h = self.dt / self.substeps
        self.true_plant = plant
        if self.scenario.mismatched:
            self.true_plant = plant.integrating(plant.spec.with_parameters(self.scenario.mismatch))
        self.delay = self.scenario.delay_substeps(self.dt, self.substeps)

    def start(self, x0: np.ndarray, take=None) -> OracleBatch:
        x0 = np.array(x0, dtype=float)
        measured = x0.copy()
        if self.scenario.noisy and take is not None:
            measured = x0 + take("noise", np.arange(len(x0)), self.plant.n) * self.scenario.noise_vector(self.plant.n)
        zeros = np.zeros(len(x0))
        return OracleBatch(
            x0, measured.copy(), self.plant.control(measured), measured, np.zeros((len(x0), self.plant.m)),
            zeros.copy(), zeros.copy(), np.zeros(len(x0), dtype=np.int64), lyapunov(self.plant, x0),
        )  # fmt: skip

    def _disturbance(self, b: OracleBatch, take) -> np.ndarray:
        sc, m = self.scenario, self.plant.m
        if not sc.disturbed or take is None:
            return b.disturbance
        d = b.disturbance.copy()
        amplitude = sc.disturbance_amplitude
        for r in range(len(d)):
            first = b.steps[r] == 0
            if sc.disturbance == "piecewise_constant":
                switched = first or take("disturbance", [r], 1)[0, 0] < 1.0 - math.exp(-sc.disturbance_rate * self.dt)
                if switched:
                    d[r] = -amplitude + (amplitude - -amplitude) * take("disturbance", [r], m)[0]
            else:
                a = math.exp(-2.0 * math.pi * sc.disturbance_rate * self.dt)
                xi = take("disturbance", [r], m)[0]
                d[r] = amplitude * xi if first else a * d[r] + math.sqrt(1.0 - a * a) * amplitude * xi
        return d

    def step(self, b: OracleBatch, update: np.ndarray, take=None) -> dict[str, np.ndarray]:
        plant, cfg, sc = self.plant, self.config, self.scenario
        nominal = sc.is_nominal
        update = np.asarray(update, dtype=bool)
        rows = b.state.shape[0]
        d = b.disturbance if nominal else self._disturbance(b, take)
        lost = np.zeros(rows, dtype=bool)
        if sc.loss_probability > 0 and take is not None:
            for r in np.flatnonzero(update).tolist():
                lost[r] = take("loss", [r], 1)[0, 0] < sc.loss_probability
        effective = update & ~lost
        inter = np.where(effective, b.time - b.last_event_time, np.nan)
        z = np.where(effective[:, None], b.measured, b.held_state)
        u_new = np.where(effective[:, None], plant.control(b.measured), b.held_input)
        last = np.where(effective, b.time, b.last_event_time)
        if nominal:
            held = integrate(self.true_plant, b.state, u_new, self.h, self.substeps)
        elif self.delay == 0:
            held = integrate(self.true_plant, b.state, u_new + d, self.h, self.substeps)
        else:
            j, s = self.delay, self.substeps
            first = integrate(self.true_plant, b.state, b.held_input + d, (self.h * j) / j, j)
            held = first
            if j < s:
                second = integrate(self.true_plant, first.state, u_new + d, (self.h * (s - j)) / (s - j), s - j)
                stop = first.failed
                held = Held(
                    np.where(stop[:, None], first.state, second.state),
                    first.cost + np.where(stop, 0.0, second.cost),
                    stop | second.failed,
                    first.non_finite | (~stop & second.non_finite),
                )
        x = held.state
        t = b.time + self.dt
        seen = x.copy()
        if sc.noisy and take is not None:
            seen = x + take("noise", np.arange(rows), plant.n) * sc.noise_vector(plant.n)
        v_after, error_norm, error_v, scale, yw = diagnostics(plant, x, z)
        t_update = -cfg.update_cost * update
        t_state = -cfg.state_cost * held.cost
        t_failure = -cfg.failure_penalty * held.failed
        with np.errstate(all="ignore"):
            t_error = np.where(
                held.failed | (cfg.error_cost == 0.0), 0.0, -cfg.error_cost * (error_norm * error_norm) * self.dt
            )
        reward = ((t_update + t_state) + t_failure) + t_error
        obs = observation(plant, seen, z, t - last)
        if held.failed.any():  # a failed row's observation is kept finite and in the space
            bound = plant.observation_bound
            high = np.concatenate([bound, 2 * bound, [float(cfg.horizon) + self.dt], np.full(3, LOG_HIGH)])
            low = np.concatenate([-bound, -2 * bound, [0.0], np.full(3, LOG_LOW)])
            rows = np.flatnonzero(held.failed)
            obs[rows] = np.clip(np.nan_to_num(obs[rows], nan=0.0), low.astype(np.float32), high.astype(np.float32))
        out = {
            "observation": obs,
            "reward": reward,
            "updated": update,
            "time": t,
            "inter_event_time": inter,
            "error_norm": error_norm,
            "error_v_norm": error_v,
            "threshold": cfg.sigma * scale,
            "lyapunov_before": b.lyapunov,
            "lyapunov_after": v_after,
            "stability_violation": v_after > b.lyapunov * (1.0 + cfg.violation_tolerance) + 1e-12,
            "failed": held.failed,
            "non_finite": held.non_finite,
            "state_cost": held.cost,
            "reward_terms": {"update": t_update, "state": t_state, "failure": t_failure, "error": t_error},
            "lost": lost,
        }
        b.state, b.held_state, b.held_input, b.measured, b.disturbance = x, z, u_new, seen, d
        b.time, b.last_event_time, b.steps, b.lyapunov = t, last, b.steps + 1, v_after
        return out


def certificate(plant: Plant, config: EnvConfig, x: np.ndarray, z: np.ndarray, rho: float, margin: float) -> dict:
    """The certificate's test from states ``x`` and held states ``z`` (as a trigger decodes them):
    ``V`` after one check period holding ``K(z)`` (or updating) against ``V - rho (V - V_cont)
    - margin |V|``, a period that leaves the domain never passing."""
    cfg = config.resolved(plant)
    dt, substeps = float(cfg.dt), int(cfg.substeps)
    h = dt / substeps
    v = lyapunov(plant, x)
    target = v
    if rho:
        xc = x
        for _ in range(substeps):
            xc = closed_loop_rk4(plant, plant, xc, None, h)
        target = v - rho * (v - lyapunov(plant, xc))

    def passes(u: np.ndarray) -> np.ndarray:
        held = integrate(plant, x, u, h, substeps)
        with np.errstate(invalid="ignore"):
            return ~held.failed & (lyapunov(plant, held.state) <= target - margin * np.abs(v))

    return {"V": v, "target": target, "hold_ok": passes(plant.control(z)), "update_ok": passes(plant.control(x))}
