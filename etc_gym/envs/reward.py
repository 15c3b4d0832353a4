"""The reward of one check period, written once for every step path.

``reward = -update_cost [updated] - state_cost * (integral of |x|^2) - failure_penalty [failed]
- error_cost |e|^2 dt`` (the error term 0 on a failed step), summed in the order of
:data:`REWARD_TERMS`.  :func:`reward_terms` is the formula: the numpy step calls it on arrays, the
float step (a single env) on Python floats, and the compiled step (:mod:`etc_gym.envs.jit`)
compiles its source with numba, so every path gets the same float operations in the same order.
The error term's mask (none on a failed step, none at zero cost) is :func:`error_term_one` for one
episode and :func:`error_term_rows` for a batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["REWARD_TERMS", "reward_terms", "error_term", "error_term_one", "error_term_rows"]

REWARD_TERMS = ("update", "state", "failure", "error")
"""Names of the reward terms reported in ``info["reward_terms"]``."""


def reward_terms(
    updated: Any,
    state_cost: Any,
    failed: Any,
    error: Any,
    update_cost: float,
    state_weight: float,
    failure_penalty: float,
) -> tuple[Any, Any, Any, Any, Any]:
    """The terms of :data:`REWARD_TERMS` and the reward (floats, or arrays of rows).

    :param updated: whether the update took effect (a bool, or a bool array).
    :param state_cost: the integral of ``|x|^2`` over the check period.
    :param failed: whether the step failed (left the domain or became non-finite).
    :param error: the error term, from :func:`error_term_one` or :func:`error_term_rows`.
    :returns: ``(update, state, failure, error, reward)``.
    """
    t_update = -update_cost * updated
    t_state = -state_weight * state_cost
    t_failure = -failure_penalty * failed
    return t_update, t_state, t_failure, error, ((t_update + t_state) + t_failure) + error


def error_term(error_norm: Any, error_cost: float, dt: float) -> Any:
    """``-error_cost |e|^2 dt``, the cost of the measurement error ``e = x(t_k) - x`` over a period."""
    return -error_cost * (error_norm * error_norm) * dt


def error_term_one(failed: bool, error_norm: float, error_cost: float, dt: float) -> float:
    """:func:`error_term` of one episode: 0 where the step failed (its error may be non-finite) or at zero cost."""
    return 0.0 if (failed or error_cost == 0.0) else error_term(error_norm, error_cost, dt)


def error_term_rows(failed: np.ndarray, error_norm: np.ndarray, error_cost: float, dt: float) -> np.ndarray:
    """:func:`error_term_one` per row."""
    if not error_cost:
        return np.zeros(np.shape(error_norm))
    with np.errstate(invalid="ignore", over="ignore"):
        term = error_term(error_norm, error_cost, dt)
    return np.where(failed, 0.0, term)
