"""The observation encoding shared by every environment, analytic rule and user.

Layout for a plant with ``n`` states (``d = 2 n + 4`` entries, float32):

=========  ===============================  ============================================
index      meaning                          range
=========  ===============================  ============================================
0..n-1     state ``x(t)`` (physical)        ``+- observation_bound``
n..2n-1    error ``e = x(t_i) - x(t)``      ``+- 2 observation_bound``
2n         time since the last update [s]   ``[0, horizon + dt]``
2n+1       ``log10(|e_v| + 1e-12)``         ``[-12, 6]``
2n+2       ``log10(|w| + |y|^(p+1) + 1e-12)``  ``[-12, 6]``
2n+3       ``log10(|(y; w)| + 1e-12)``       ``[-12, 6]``
=========  ===============================  ============================================

``t_i`` is the last update instant, ``(y; v) = M^{-1} x`` and ``w = v - h(y)`` with the plant's
default manifold (exact where known).  The first ``2 n + 1`` entries are the physical values
themselves, so :func:`ObservationCodec.decode` recovers the state, the error and the time since
the update exactly (to float32 precision); the three logarithmic features put the quantities
that decide an event, which live between 1e-6 and 1e-2 near the origin, on a scale a neural
network can use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from etc_gym.envs.step_observation import LOG_HIGH, LOG_LOW
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

__all__ = ["ObservationCodec", "DecodedObservation", "LOG_BOUNDS", "finite_observations"]

LOG_BOUNDS = (LOG_LOW, LOG_HIGH)
"""The range the logarithmic features are clipped to."""


def finite_observations(batch: np.ndarray, who: str) -> np.ndarray:
    """``batch`` (observations ``(B, d)``) if every entry is a finite number; the one check every
    trigger of etc-gym (the analytic rules, the shield, the greedy and dynamic rules, the learned
    triggers) applies before deciding.

    A trigger refuses what it cannot decide on instead of holding silently: NaN, an infinity, or
    ``None`` (an object array is converted as ``numpy.asarray(..., float)`` would: ``None`` is NaN).
    The environments never produce such an observation: a step that diverges ends the episode
    and its observation is made finite (``info["failed"]`` says why), and the evaluator and the
    vector env do not decide on the observation of an ended episode.  Numeric arrays are
    returned as they are (same dtype, no copy); other dtypes as float64.

    :raises ValueError: naming the first offending rows and entries, and what is allowed.
    """
    if batch.dtype.kind not in "biuf":
        try:
            batch = np.asarray(batch, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(
                f"{who}: observations must be numbers, got an array of {batch.dtype} ({exc})"
            ) from None
    if batch.dtype.kind != "f":
        return batch
    # A NaN or an infinity makes the sum non-finite: the cheap test (on Python floats for a few
    # entries, one call per decision of a single env); a sum that overflows is checked entry by entry.
    total = sum(batch.ravel().tolist()) if batch.size <= 64 else batch.sum()
    if math.isfinite(total) or np.isfinite(batch).all():
        return batch
    rows, entries = np.nonzero(~np.isfinite(batch))
    shown = ", ".join(f"row {r} entry {e}" for r, e in zip(rows[:5].tolist(), entries[:5].tolist()))
    more = f" and {rows.size - 5} more" if rows.size > 5 else ""
    raise InvalidInputError(
        f"{who}: observations must be finite numbers; got NaN or infinite (or missing) values at {shown}{more} "
        f"(of a batch of {batch.shape[0]})"
    )


@dataclass
class DecodedObservation:
    """The physical content of a (batch of) observation(s)."""

    state: np.ndarray
    error: np.ndarray
    time_since_update: np.ndarray

    @property
    def held_state(self) -> np.ndarray:
        """``x(t_i)``, the state the held control was computed from."""
        return self.state + self.error


class ObservationCodec:
    """Encode and decode observations for one plant.

    :param plant: the numeric plant.
    :param horizon: episode length in seconds (bounds the time-since-update entry).
    :param dt: check period in seconds.
    """

    def __init__(self, plant: Plant, horizon: float, dt: float) -> None:
        self.plant = plant
        self.n = plant.n
        self.dim = 2 * plant.n + 4
        bound = plant.observation_bound
        high = np.concatenate([bound, 2 * bound, [horizon + dt], np.full(3, LOG_HIGH)]).astype(np.float32)
        low = np.concatenate([-bound, -2 * bound, [0.0], np.full(3, LOG_LOW)]).astype(np.float32)
        self.space = spaces.Box(low=low, high=high, dtype=np.float32)

    def encode(self, state: np.ndarray, held_state: np.ndarray, time_since_update: np.ndarray) -> np.ndarray:
        """Observation(s) of shape ``(..., 2 n + 4)`` as float32: what the environments observe at
        these states (the step's own encoding, :func:`etc_gym.envs.step_observation.write_observation`, compiled)."""
        from etc_gym.envs.compiled import compiled_plant
        from etc_gym.envs.config import EnvConfig

        state = np.asarray(state, dtype=float)
        held_state = np.asarray(held_state, dtype=float)
        tau = np.asarray(time_since_update, dtype=float)
        shape = np.broadcast_shapes(state.shape[:-1], held_state.shape[:-1], tau.shape)
        state = np.ascontiguousarray(np.broadcast_to(state, shape + (self.n,)).reshape(-1, self.n))
        held_state = np.ascontiguousarray(np.broadcast_to(held_state, shape + (self.n,)).reshape(-1, self.n))
        tau = np.ascontiguousarray(np.broadcast_to(tau, shape).reshape(-1))
        obs = np.empty((state.shape[0], self.dim), dtype=np.float32)
        settings = EnvConfig().step_settings(self.plant)
        compiled_plant(self.plant).observe_rows(state, held_state, tau, np.zeros_like(tau), settings, obs)
        return obs.reshape(shape + (self.dim,))

    def decode(self, observation: np.ndarray) -> DecodedObservation:
        """Recover state, error and time since update from observation(s).

        :raises ValueError: if the last axis does not have the plant's observation length.
        """
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape[-1] != self.dim:
            raise InvalidInputError(
                f"observation for plant {self.plant.name!r} must have {self.dim} entries on its last axis, "
                f"got shape {obs.shape}"
            )
        n = self.n
        return DecodedObservation(state=obs[..., :n], error=obs[..., n : 2 * n], time_since_update=obs[..., 2 * n])
