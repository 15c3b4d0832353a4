"""The state of a batch of episodes, the step's output, and the actions' check."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etc_gym.envs.draws import ScenarioDraws
from etc_gym.errors import InvalidInputError

__all__ = ["RESET_OPTIONS", "BatchState", "StepOutput", "validate_actions", "update_mask"]

RESET_OPTIONS = ("initial_state", "initial_set", "index")
"""Keys accepted in ``reset(options=...)`` by every environment."""


@dataclass
class BatchState:
    """Mutable state of ``B`` episodes.

    :param state: plant state ``x(t)``, ``(B, n)``.
    :param held_state: state at the last update ``x(t_i)``, ``(B, n)``.
    :param held_input: the held control ``u = K(x(t_i))``, ``(B, m)``.
    :param time: simulated time, ``(B,)``.
    :param last_event_time: time of the last update, ``(B,)``.
    :param steps: check periods elapsed, ``(B,)``.
    :param cache: values the core derived from ``state`` (``V`` at the end of the last step, reused
        as the next step's ``V`` before), valid only for the very array object they were computed
        from: assigning a new ``state`` invalidates them; after editing ``state`` in place, call
        ``cache.clear()``.
    """

    state: np.ndarray
    held_state: np.ndarray
    held_input: np.ndarray
    time: np.ndarray
    last_event_time: np.ndarray
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    measured: np.ndarray | None = None
    disturbance: np.ndarray | None = None
    streams: ScenarioDraws | None = field(default=None, repr=False, compare=False)

    def row_fields(self) -> tuple[str, ...]:
        """The per-episode array fields that are set (the scenario's only under a scenario)."""
        names = ("state", "held_state", "held_input", "time", "last_event_time", "steps", "measured", "disturbance")
        return tuple(name for name in names if getattr(self, name) is not None)

    def select(self, keep: np.ndarray) -> None:
        """Keep only the rows where ``keep`` is True (in place; the evaluator drops ended episodes)."""
        for name in self.row_fields():
            setattr(self, name, getattr(self, name)[keep])
        if self.streams is not None:
            self.streams.select(keep)
        self.cache.clear()


@dataclass
class StepOutput:
    """Batched result of one check period (arrays of shape ``(B,)`` unless noted)."""

    observation: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray | dict[str, np.ndarray]]


def validate_actions(actions: np.ndarray, batch: int) -> np.ndarray:
    """Actions as an int array of shape ``(batch,)``, or a clear error (booleans are 0 and 1).

    :raises ValueError: if an action is not 0 (hold) or 1 (update), or the shape is wrong.
    """
    arr = np.asarray(actions)
    if arr.shape == () and batch == 1:
        arr = arr.reshape(1)
    if arr.shape != (batch,):
        raise InvalidInputError(f"expected {batch} action(s) of shape ({batch},), got shape {arr.shape}")
    if not (arr.dtype == bool or np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise InvalidInputError(f"actions must be 0 (hold) or 1 (update), got {actions!r}")
    as_int = arr.astype(np.int64)
    if not np.all((as_int == 0) | (as_int == 1)) or not np.all(as_int == arr):
        raise InvalidInputError(f"actions must be 0 (hold the last control) or 1 (update it), got {actions!r}")
    return as_int


def update_mask(actions: np.ndarray, batch: int) -> np.ndarray:
    """``validate_actions(actions, batch)`` as a bool mask, with a fast path for integer arrays."""
    if isinstance(actions, np.ndarray) and actions.shape == (batch,) and actions.dtype.kind in "iu":
        if batch <= 8:  # a few values: checking them in Python is cheaper than array operations
            if all(a == 0 or a == 1 for a in actions.tolist()):
                return actions != 0
        elif not np.count_nonzero(
            actions.view(np.uint64) > 1 if actions.dtype == np.int64 else actions.astype(np.uint64) > 1
        ):
            return actions != 0
    return validate_actions(actions, batch).astype(bool)
