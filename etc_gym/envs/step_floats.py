"""The step of one episode on Python floats, nominal and under a scenario (methods of
:class:`~etc_gym.envs.core.EventTriggeredCore`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym.envs.batch import SingleEpisode, scalar_info
from etc_gym.envs.draws import BufferedDraws
from etc_gym.envs.reward import error_term_one, reward_terms

if TYPE_CHECKING:
    from etc_gym.envs.core import EventTriggeredCore


def step_one(
    core: EventTriggeredCore, episode: SingleEpisode, action: int
) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
    """:meth:`~etc_gym.envs.core.EventTriggeredCore.step` of one nominal episode (a batch of one) on Python floats; mutates ``episode``.

    The same generated kernels on floats, in the same order of operations as :meth:`~etc_gym.envs.core.EventTriggeredCore.step`, so
    every value is bit for bit the batched one (tests/test_fast_paths.py).  A step the float
    path does not cover (the state leaves the domain or a float operation raises, e.g. a
    division by zero) is done by :meth:`~etc_gym.envs.core.EventTriggeredCore.step` on a batch of one instead.

    Under a scenario the episode's random numbers come from the same buffered streams
    (:class:`ScenarioDraws`), in the same order, as the batched step takes them.

    :param action: 0 (hold) or 1 (update), already validated.
    :returns: the single env's ``(observation, reward, terminated, truncated, info)``.
    """
    body = core._step_floats if core.nominal else core._step_floats_scenario
    try:
        if core._floats_need_errstate:
            with np.errstate(all="ignore"):
                out = body(episode, action)
        else:
            out = body(episode, action)
    except (ArithmeticError, ValueError, TypeError):
        out = None
    if out is None:
        batch = episode.to_batch()
        result = core.step(batch, np.array([action], dtype=np.int64))
        episode.state, episode.held_state = batch.state[0].tolist(), batch.held_state[0].tolist()
        episode.held_input = batch.held_input[0].tolist()
        episode.time, episode.last_event_time = float(batch.time[0]), float(batch.last_event_time[0])
        episode.steps = int(batch.steps[0])
        if batch.measured is not None and batch.disturbance is not None:
            episode.measured, episode.disturbance = batch.measured[0].tolist(), batch.disturbance[0].tolist()
        episode.lyapunov = float(result.info["lyapunov_after"][0])  # type: ignore[index]
        return (
            result.observation[0],
            float(result.reward[0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            scalar_info(result.info),
        )
    return out


def _step_floats(
    core: EventTriggeredCore, ep: SingleEpisode, action: int
) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]] | None:
    """The body of :meth:`~etc_gym.envs.core.EventTriggeredCore.step_one`; None (and ``ep`` untouched) where the float path stops."""
    cfg, kernels = core.config, core.plant.kernels
    x, time = ep.state, ep.time
    held_input: Sequence[float]
    if action:
        inter_event = time - ep.last_event_time
        held_state, held_input, last_event = x, kernels.control.scalar_fn(*x), time
    else:
        held_state, held_input, last_event = ep.held_state, ep.held_input, ep.last_event_time
    substep, h = kernels.substep.scalar_fn, core._substep_length
    cost = 0.0
    for i in range(cfg.substeps):
        *x, inside, increment = substep(*x, *held_input, h)
        if not inside:
            return None  # leaving the domain (or non-finite): the batched step handles it
        cost = increment if i == 0 else cost + increment
    time = time + core.dt
    steps = ep.steps + 1
    v_before = ep.lyapunov
    v_after, error_norm, error_v_norm, threshold_scale, yw_norm = kernels.diagnostics.scalar_fn(*x, *held_state)
    observation = core.codec.assemble_one(x, held_state, time - last_event, error_v_norm, threshold_scale, yw_norm)
    ep.state, ep.held_state, ep.held_input = x, held_state, held_input
    ep.time, ep.last_event_time, ep.steps, ep.lyapunov = time, last_event, steps, v_after
    info, reward = core._float_info(
        action,
        time,
        inter_event if action else None,
        error_norm,
        error_v_norm,
        threshold_scale,
        v_before,
        v_after,
        cost,
    )
    return observation, reward, False, steps >= core.max_steps, info


def _float_info(
    core: EventTriggeredCore,
    action: int,
    time: float,
    inter_event: float | None,
    error_norm: float,
    error_v_norm: float,
    threshold_scale: float,
    v_before: float,
    v_after: float,
    cost: float,
) -> tuple[dict[str, Any], float]:
    """The info dict and reward of a float step that did not fail (the batched step's keys, in
    its order); ``inter_event`` None where no update took effect."""
    cfg = core.config
    error = error_term_one(False, error_norm, cfg.error_cost, core.dt)
    t_update, t_state, t_failure, t_error, reward = reward_terms(
        action, cost, False, error, cfg.update_cost, cfg.state_cost, cfg.failure_penalty
    )
    terms = {"update": t_update, "state": t_state, "failure": t_failure, "error": t_error}  # REWARD_TERMS
    info: dict[str, Any] = {"updated": action == 1, "time": time}
    if inter_event is not None:
        info["inter_event_time"] = inter_event
    info["error_norm"] = error_norm
    info["error_v_norm"] = error_v_norm
    assert cfg.sigma is not None  # EnvConfig.resolved sets it
    info["threshold"] = cfg.sigma * threshold_scale
    info["lyapunov_before"] = v_before
    info["lyapunov_after"] = v_after
    info["stability_violation"] = v_after > v_before * (1.0 + cfg.violation_tolerance) + 1e-12
    info["failed"] = False
    info["non_finite"] = False
    info["state_cost"] = cost
    info["reward_terms"] = terms
    return info, reward


def _integrate_floats(
    core: EventTriggeredCore, x: list[float], u: Sequence[float], dt: float, substeps: int
) -> tuple[list[float], float] | None:
    """``integrate_held_unchecked`` of the integrated plant for one episode on floats; None if it leaves the domain."""
    substep, h = core.true_plant.kernels.substep.scalar_fn, dt / substeps
    cost = 0.0
    for i in range(substeps):
        *x, inside, increment = substep(*x, *u, h)
        if not inside:
            return None
        cost = increment if i == 0 else cost + increment
    return x, cost


def _step_floats_scenario(
    core: EventTriggeredCore, ep: SingleEpisode, action: int
) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]] | None:
    """:meth:`~etc_gym.envs.core.EventTriggeredCore._step_scenario` for one episode on floats; None (and ``ep`` untouched) where it stops."""
    cfg, sc, kernels = core.config, core.scenario, core.plant.kernels
    draws, n, m = ep.streams, core.plant.n, core.plant.m
    assert ep.measured is not None and ep.disturbance is not None
    if core._stochastic and draws is None:
        return None
    # Every draw of this step is read ahead and committed only at the end (a fallback redraws).
    if draws is not None:
        for kind, need in core._draw_needs:
            buffer = getattr(draws, kind)
            if buffer.position[0] > buffer.width - need:
                buffer.ensure(need)
    disturbance = ep.disturbance
    moves: list[tuple[BufferedDraws, int]] = []
    first = ep.steps == 0
    if core._disturbed and draws is not None:
        buffer = draws.disturbance
        at = int(buffer.position[0])
        row = buffer.values[0]
        if sc.disturbance == "piecewise_constant":
            skip = 0 if first else 1
            if first or row[at] < core._switch:
                low = -sc.disturbance_amplitude
                width = sc.disturbance_amplitude - low
                disturbance = [low + width * v for v in row[at + skip : at + skip + m].tolist()]
                moves.append((buffer, skip + m))
            else:
                moves.append((buffer, skip))
        else:
            amplitude = sc.disturbance_amplitude
            xi = row[at : at + m].tolist()
            if first:
                disturbance = [amplitude * v for v in xi]
            else:
                a, gain = core._band
                disturbance = [a * d + gain * v for d, v in zip(disturbance, xi)]
            moves.append((buffer, m))
    lost = False
    if sc.loss_probability > 0 and draws is not None and action:
        lost = bool(draws.loss.values[0, int(draws.loss.position[0])] < sc.loss_probability)
        moves.append((draws.loss, 1))
    effective = action == 1 and not lost
    old_input = ep.held_input
    x, time = ep.state, ep.time
    new_input: Sequence[float]
    if effective:
        inter_event = time - ep.last_event_time
        held_state, new_input, last_event = ep.measured, kernels.control.scalar_fn(*ep.measured), time
    else:
        held_state, new_input, last_event = ep.held_state, old_input, ep.last_event_time
    u_before = [u + d for u, d in zip(old_input, disturbance)]
    u_after = [u + d for u, d in zip(new_input, disturbance)]
    j, substeps = core._delay_substeps, cfg.substeps
    if j == 0:
        result = core._integrate_floats(x, u_after, core.dt, substeps)
    else:
        h = core.dt / substeps
        result = core._integrate_floats(x, u_before, h * j, j)
        if result is not None and j < substeps:
            second = core._integrate_floats(result[0], u_after, h * (substeps - j), substeps - j)
            result = None if second is None else (second[0], result[1] + second[1])
    if result is None:
        return None
    x, cost = result
    if core._noisy and draws is not None:
        at = int(draws.noise.position[0])
        noise = draws.noise.values[0, at : at + n].tolist()
        measured = [v + e * s for v, e, s in zip(x, noise, core._noise_list)]
        moves.append((draws.noise, n))
    else:
        measured = list(x)
    time = time + core.dt
    steps = ep.steps + 1
    v_before = ep.lyapunov
    v_after, error_norm, error_v_norm, threshold_scale, yw_norm = kernels.diagnostics.scalar_fn(*x, *held_state)
    if core._noisy:
        _, _, obs_error_v, obs_scale, obs_yw = kernels.diagnostics.scalar_fn(*measured, *held_state)
    else:
        obs_error_v, obs_scale, obs_yw = error_v_norm, threshold_scale, yw_norm
    observation = core.codec.assemble_one(measured, held_state, time - last_event, obs_error_v, obs_scale, obs_yw)
    for buffer, count in moves:  # commit the draws
        buffer.position[0] += count
    ep.state, ep.held_state, ep.held_input, ep.measured, ep.disturbance = (
        x, held_state, new_input, measured, disturbance
    )  # fmt: skip
    ep.time, ep.last_event_time, ep.steps, ep.lyapunov = time, last_event, steps, v_after
    info, reward = core._float_info(
        action,
        time,
        inter_event if effective else None,
        error_norm,
        error_v_norm,
        threshold_scale,
        v_before,
        v_after,
        cost,
    )
    info["lost"] = lost
    info["state"] = np.array(x)
    info["disturbance"] = np.array(disturbance, dtype=float)
    return observation, reward, False, steps >= core.max_steps, info
