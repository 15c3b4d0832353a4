"""The batched step under a scenario: noise, disturbance, mismatch, delay and lost updates (methods
of :class:`~etc_gym.envs.core.EventTriggeredCore`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from etc_gym.envs.batch import BatchState, StepOutput
from etc_gym.envs.draws import ScenarioDraws
from etc_gym.envs.integrator import HeldStepResult, integrate_held_unchecked

if TYPE_CHECKING:
    from etc_gym.envs.core import EventTriggeredCore


def _measure(core: EventTriggeredCore, x: np.ndarray, streams: ScenarioDraws | None) -> np.ndarray:
    """``x`` as the sensor sees it: plus Gaussian noise drawn from each episode's noise stream
    (``standard_normal(n)`` per episode and check instant)."""
    if not core.scenario.noisy or streams is None:
        return x.copy()
    return x + streams.noise.take(core.plant.n) * core._noise


def _next_disturbance(core: EventTriggeredCore, batch: BatchState) -> np.ndarray:
    """The input disturbance over the coming check period, ``(B, m)`` (drawn per episode)."""
    sc = core.scenario
    assert batch.disturbance is not None
    if not sc.disturbed or batch.streams is None:
        return batch.disturbance
    m, amplitude = core.plant.m, sc.disturbance_amplitude
    first = batch.steps == 0
    draws = batch.streams.disturbance
    if sc.disturbance == "piecewise_constant":
        # Per episode: ``random() < switch`` (not at its first step), then, at the first step
        # or on a switch, ``uniform(-A, A, size=m)`` = ``-A + (A - -A) random()``, as numpy computes it.
        switch = core._switch  # 1.0 - np.exp(-sc.disturbance_rate * core.dt)
        draws.ensure(1 + m)
        tested = ~first
        switched = first | (draws.peek(1)[:, 0] < switch)
        fresh = draws.peek(m, tested.astype(np.int64))
        draws.position += tested + m * switched
        low = -amplitude
        return np.where(switched[:, None], low + (amplitude - low) * fresh, batch.disturbance)
    # band_limited: first-order low-pass filtered white noise, stationary std = amplitude
    a = np.exp(-2.0 * np.pi * sc.disturbance_rate * core.dt)
    xi = draws.take(m)
    return np.where(first[:, None], amplitude * xi, a * batch.disturbance + np.sqrt(1.0 - a * a) * amplitude * xi)


def _step_scenario(core: EventTriggeredCore, batch: BatchState, update: np.ndarray) -> StepOutput:
    """:meth:`~etc_gym.envs.core.EventTriggeredCore.step` under a scenario: noise, disturbance, mismatch, delay and lost updates."""
    cfg, kernels = core.config, core.plant.kernels
    n_batch = batch.state.shape[0]
    assert batch.measured is not None
    with np.errstate(all="ignore"):
        v_before = core._cached_lyapunov(batch)
        if v_before is None:
            v_before = kernels.lyapunov.rows((np.asarray(batch.state, dtype=float),))[0]
        disturbance = core._next_disturbance(batch)
        batch.disturbance = disturbance
        lost = np.zeros(n_batch, dtype=bool)
        if core.scenario.loss_probability > 0 and batch.streams is not None:
            # ``random() < p`` per episode that asked for an update
            lost = update & (batch.streams.loss.take(1, update)[:, 0] < core.scenario.loss_probability)
        effective = update & ~lost
        control = np.asarray(kernels.control.rows((batch.measured,)))  # on the measured state, (m, B)
        old_input = batch.held_input
        new_input = np.where(effective, control, old_input.T).T  # selected on rows, as in step
        inter_event = np.where(effective, batch.time - batch.last_event_time, np.nan)
        batch.held_state = np.where(effective, batch.measured.T, batch.held_state.T).T
        batch.last_event_time = np.where(effective, batch.time, batch.last_event_time)
        batch.held_input = new_input
        result = core._integrate_delayed(batch.state, old_input + disturbance, new_input + disturbance)
        batch.state = result.state
        batch.time = batch.time + core.dt
        batch.steps = batch.steps + 1
        batch.measured = core._measure(batch.state, batch.streams)
        v_after, error_norm, error_v_norm, threshold_scale, yw_norm = kernels.diagnostics.rows(
            (batch.state, batch.held_state)
        )
        if core.scenario.noisy:  # the observation is of what the sensor sees
            _, _, obs_error_v, obs_scale, obs_yw = kernels.diagnostics.rows((batch.measured, batch.held_state))
        else:
            obs_error_v, obs_scale, obs_yw = error_v_norm, threshold_scale, yw_norm
        batch.cache["lyapunov"] = (batch.state, np.array(v_after, dtype=float))
        violation = v_after > v_before * (1.0 + cfg.violation_tolerance) + 1e-12
        observation = core.codec.assemble(
            batch.measured,
            batch.held_state,
            batch.time - batch.last_event_time,
            obs_error_v,
            obs_scale,
            obs_yw,
            errors_ignored=True,
        )
    extra = {"lost": lost, "state": batch.state.copy(), "disturbance": disturbance.copy()}
    error_norm = np.asarray(error_norm)
    terms, reward = core._rewards(update, result, error_norm)
    return core._outputs(
        batch,
        update,
        inter_event,
        result,
        observation,
        np.asarray(v_before),
        np.asarray(v_after),
        error_norm,
        np.asarray(error_v_norm),
        cfg.sigma * np.asarray(threshold_scale),
        violation,
        terms,
        reward,
        extra,
    )


def _integrate_delayed(
    core: EventTriggeredCore, x: np.ndarray, u_before: np.ndarray, u_after: np.ndarray
) -> HeldStepResult:
    """One check period on the integrated (possibly mismatched) plant; the input switches from
    ``u_before`` to ``u_after`` after the scenario's delay (rows that did not update have both equal)."""
    plant, substeps = core.true_plant, core.config.substeps
    j = core._delay_substeps
    if j == 0:
        return integrate_held_unchecked(plant, x, u_after, core.dt, substeps)
    h = core.dt / substeps
    first = integrate_held_unchecked(plant, x, u_before, h * j, j)
    if j == substeps:
        return first
    second = integrate_held_unchecked(plant, first.state, u_after, h * (substeps - j), substeps - j)
    stopped = first.failed
    return HeldStepResult(
        state=np.where(stopped[:, None], first.state, second.state),
        state_cost=first.state_cost + np.where(stopped, 0.0, second.state_cost),
        failed=stopped | second.failed,
        non_finite=first.non_finite | (~stopped & second.non_finite),
    )
