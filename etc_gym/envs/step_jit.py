"""The nominal batched step through the compiled loop of :mod:`etc_gym.envs.jit` (methods of
:class:`~etc_gym.envs.core.EventTriggeredCore`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from etc_gym.envs.batch import BatchState, StepOutput
from etc_gym.envs.integrator import HeldStepResult
from etc_gym.envs.jit import nominal_step as jit_nominal_step
from etc_gym.envs.jit import store_log_features as jit_store_log_features
from etc_gym.envs.jit import use_threads
from etc_gym.envs.observation import LOG_BOUNDS
from etc_gym.envs.reward import REWARD_TERMS

if TYPE_CHECKING:
    from etc_gym.envs.core import EventTriggeredCore


def _build_jit(core: EventTriggeredCore) -> None:
    core._jit = jit_nominal_step(core.plant, core._jit_threads)
    core._jit_logs = jit_store_log_features()
    core._jit_staged = bool(getattr(core._jit, "staged", False))


def _step_jit(core: EventTriggeredCore, batch: BatchState, update: np.ndarray) -> StepOutput:
    """:meth:`~etc_gym.envs.core.EventTriggeredCore.step` (nominal) through the compiled loop of :mod:`etc_gym.envs.jit`.

    The loop also computes the reward terms, the threshold and the violation flags (the float
    operations of :meth:`~etc_gym.envs.core.EventTriggeredCore._outputs`, in their order); the observation's log features stay
    numpy's ``log10``.
    """
    cfg, plant = core.config, core.plant
    n_batch, n, m = batch.state.shape[0], plant.n, plant.m
    v_before = core._cached_lyapunov(batch)
    if v_before is None:
        with np.errstate(all="ignore"):
            v_before = plant.kernels.lyapunov.rows((np.asarray(batch.state, dtype=float),))[0]
    # The compiled loops raise no floating-point warnings (the staged step's numpy ufuncs run under
    # errstate), and the log features' arguments are at least LOG_FLOOR (or NaN).
    if core._jit_threads > 1:
        use_threads(core._jit_threads)  # numba's count is per calling thread
    state, held_state, held_input = np.empty((n_batch, n)), np.empty((n_batch, n)), np.empty((n_batch, m))
    time, last_event, steps = np.empty(n_batch), np.empty(n_batch), np.empty(n_batch, dtype=np.int64)
    inter_event, cost = np.empty(n_batch), np.empty(n_batch)
    failed, non_finite = np.empty(n_batch, dtype=bool), np.empty(n_batch, dtype=bool)
    diag, logs, terms = np.empty((5, n_batch)), np.empty((3, n_batch)), np.empty((4, n_batch))
    reward, threshold, violation = np.empty(n_batch), np.empty(n_batch), np.empty(n_batch, dtype=bool)
    observation = np.empty((n_batch, core.codec.dim), dtype=np.float32)
    outputs = (
        batch.state, batch.held_state, batch.held_input, batch.time, batch.last_event_time, batch.steps,
        v_before, update, core._substep_length, cfg.substeps, core.dt, core._jit_weights, state, held_state,
        held_input, time, last_event, steps, inter_event, cost, failed, non_finite, diag, observation, logs,
        terms, reward, threshold, violation,
    )  # fmt: skip
    if core._jit_staged:  # the staged step: the next step's first arguments, computed at its end
        entry = batch.cache.get("jit_arguments")
        arguments = core._jit(*outputs, args=entry[1] if entry is not None and entry[0] is batch.state else None)
    else:
        core._jit(*outputs)
    batch.state, batch.held_state, batch.held_input = state, held_state, held_input
    batch.time, batch.last_event_time, batch.steps = time, last_event, steps
    v_after, error_norm, error_v_norm = diag[0], diag[1], diag[2]
    batch.cache["lyapunov"] = (state, v_after.copy())
    if core._jit_staged and arguments is not None:
        batch.cache["jit_arguments"] = (state, arguments)
    np.log10(logs, out=logs)  # as ObservationCodec.assemble: numpy's log10, then the bounds
    core._jit_logs(logs, LOG_BOUNDS[0], LOG_BOUNDS[1], observation, 2 * n + 1)
    return core._outputs(
        batch,
        update,
        inter_event,
        HeldStepResult(state=state, state_cost=cost, failed=failed, non_finite=non_finite),
        observation,
        v_before,
        v_after,
        error_norm,
        error_v_norm,
        threshold,
        violation,
        dict(zip(REWARD_TERMS, terms)),
        reward,
    )
