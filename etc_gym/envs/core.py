"""The one batched update-or-hold step shared by the single env, the vector env and the evaluator.

:class:`EventTriggeredCore` holds a plant and a resolved :class:`~etc_gym.envs.config.EnvConfig`;
:meth:`EventTriggeredCore.step` advances a :class:`BatchState` (the mutable state of ``B``
episodes) by one check period in place and returns a :class:`StepOutput`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.integrator import IntegratorAccuracyWarning, integrate_held_unchecked, suggested_substeps
from etc_gym.envs.observation import ObservationCodec
from etc_gym.plants.numeric import Plant

__all__ = [
    "BatchState",
    "StepOutput",
    "EventTriggeredCore",
    "validate_actions",
    "REWARD_TERMS",
    "RESET_OPTIONS",
]

REWARD_TERMS = ("update", "state", "failure")
"""Names of the reward terms reported in ``info["reward_terms"]``."""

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


@dataclass
class StepOutput:
    """Batched result of one check period (arrays of shape ``(B,)`` unless noted)."""

    observation: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray | dict[str, np.ndarray]]


def validate_actions(actions: np.ndarray, batch: int) -> np.ndarray:
    """Actions as an int array of shape ``(batch,)``, or a clear error.

    :raises ValueError: if an action is not 0 (hold) or 1 (update), or the shape is wrong.
    """
    arr = np.asarray(actions)
    if arr.shape == () and batch == 1:
        arr = arr.reshape(1)
    if arr.shape != (batch,):
        raise ValueError(f"expected {batch} action(s) of shape ({batch},), got shape {arr.shape}")
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"actions must be 0 (hold) or 1 (update), got {actions!r}")
    as_int = arr.astype(np.int64)
    if not np.all((as_int == 0) | (as_int == 1)) or not np.all(as_int == arr):
        raise ValueError(f"actions must be 0 (hold the last control) or 1 (update it), got {actions!r}")
    return as_int


def _update_mask(actions: np.ndarray, batch: int) -> np.ndarray:
    """``validate_actions(actions, batch)`` as a bool mask, with a fast path for integer arrays."""
    if isinstance(actions, np.ndarray) and actions.shape == (batch,) and actions.dtype.kind in "iu":
        if batch <= 8:  # a few values: checking them in Python is cheaper than array operations
            if all(a == 0 or a == 1 for a in actions.tolist()):
                return actions != 0
        elif not np.count_nonzero(actions.astype(np.uint64, copy=False) > 1):
            return actions != 0
    return validate_actions(actions, batch).astype(bool)


class EventTriggeredCore:
    """Plant, configuration and the batched step function.

    :param plant: the plant.
    :param config: settings (:class:`~etc_gym.envs.config.EnvConfig`; the plant's task
        defaults fill those left None).
    """

    def __init__(self, plant: Plant, config: EnvConfig | None = None) -> None:
        if not isinstance(plant, Plant):
            raise TypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
        config = EnvConfig() if config is None else config
        if not isinstance(config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig, got {type(config).__name__}")
        self.plant = plant
        self.config = config.resolved(plant)
        self.dt: float = float(self.config.dt)  # type: ignore[arg-type]
        self.horizon: float = float(self.config.horizon)  # type: ignore[arg-type]
        self.max_steps = self.config.max_steps
        needed = suggested_substeps(plant, self.dt)
        if self.config.substeps < needed:
            warnings.warn(
                f"plant {plant.name!r}: the RK4 step dt / substeps = {self.dt / self.config.substeps:.3g} s is long "
                f"against the plant's fastest linear mode (the integrated states may be far off: more than "
                f"2e-5 relative per check period); use substeps={needed} or more for dt = {self.dt:g} s",
                IntegratorAccuracyWarning,
                stacklevel=3,
            )
        self.codec = ObservationCodec(plant, self.horizon, self.dt)
        self.observation_space = self.codec.space

    # -- initial states ----------------------------------------------------------------------
    def check_initial_state(self, x0: np.ndarray) -> np.ndarray:
        """``x0`` as a float array of shape ``(n,)`` inside the domain, or a clear error."""
        x0 = np.asarray(x0, dtype=float)
        n = self.plant.n
        if x0.shape != (n,):
            raise ValueError(f"initial_state for plant {self.plant.name!r} must have shape ({n},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"initial_state must be finite, got {x0.tolist()}")
        if not self.plant.in_domain(x0[None, :])[0]:
            raise ValueError(
                f"initial_state {x0.tolist()} is outside the domain of {self.plant.name!r}: box "
                f"({self.plant.domain_low.tolist()}, {self.plant.domain_high.tolist()})"
                + (
                    f", |y| <= {self.plant.spec.yw_domain[0]:.4g}, |w| <= {self.plant.spec.yw_domain[1]:.4g}"
                    if self.plant.spec.yw_domain
                    else ""
                )
            )
        return x0

    def sample_initial_state(self, rng: np.random.Generator, options: dict[str, Any] | None = None) -> np.ndarray:
        """The initial state of one episode, as every environment draws it.

        :param rng: the episode's random stream (``env.np_random``); used only when ``options``
            leave a choice (the default distribution, or a random row of an initial set).
        :param options: ``reset`` options: ``{"initial_state": x0}``, ``{"initial_set": name,
            "index": i}`` (``index`` random if omitted) or nothing (the plant's distribution).
        :raises ValueError: for an unknown option, a bad combination, an unknown set, a bad index or
            an initial state outside the domain.
        """
        options = options or {}
        unknown = set(options) - set(RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: {list(RESET_OPTIONS)}")
        if "initial_state" in options:
            if "initial_set" in options or "index" in options:
                raise ValueError("give either 'initial_state' or 'initial_set' (with optional 'index'), not both")
            return self.check_initial_state(options["initial_state"])
        if "initial_set" in options:
            name = options["initial_set"]
            sets = self.plant.task.initial_sets
            if not isinstance(name, str) or (name not in sets and name != "reference"):
                allowed = sorted({*sets, "reference"})
                raise ValueError(f"unknown initial_set {name!r} for plant {self.plant.name!r}; allowed: {allowed}")
            rows = self.plant.initial_set(name)
            index = options.get("index")
            if index is None:
                index = int(rng.integers(len(rows)))
            if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
                raise ValueError(
                    f"index must be an integer row number of set {name!r} (0 to {len(rows) - 1}), got {index!r}"
                )
            if not 0 <= index < len(rows):
                raise ValueError(f"index must be an integer in [0, {len(rows) - 1}] for set {name!r}, got {index!r}")
            return self.check_initial_state(rows[index])
        if "index" in options:
            raise ValueError("'index' needs 'initial_set'")
        return self.check_initial_state(self.plant.initial_state(rng))

    def initial_batch(self, x0: np.ndarray) -> BatchState:
        """Fresh episodes starting at ``x0`` (``(B, n)``); ``t_0`` is an event: ``u = K(x0)``."""
        x0 = np.array(x0, dtype=float)
        batch = x0.shape[0]
        return BatchState(
            state=x0,
            held_state=x0.copy(),
            held_input=self.plant.control(x0),
            time=np.zeros(batch),
            last_event_time=np.zeros(batch),
            steps=np.zeros(batch, dtype=np.int64),
        )

    def reset_episodes(self, batch: BatchState, index: np.ndarray, x0: np.ndarray) -> None:
        """Start fresh episodes at ``x0`` (``(len(index), n)``) in rows ``index`` of ``batch``, in place.

        Each restarted row is exactly what :meth:`initial_batch` would give for its ``x0``.
        """
        x0 = np.array(x0, dtype=float).reshape(len(index), self.plant.n)
        cached = self._cached_lyapunov(batch)
        fresh = self.initial_batch(x0)
        for name in ("state", "held_state", "held_input", "time", "last_event_time", "steps"):
            getattr(batch, name)[index] = getattr(fresh, name)
        if cached is not None:
            lyapunov = cached.copy()
            lyapunov[index] = self.plant.lyapunov(x0)
            batch.cache["lyapunov"] = (batch.state, lyapunov)

    def observe(self, batch: BatchState) -> np.ndarray:
        """Observations of the batch, ``(B, 2 n + 4)`` float32."""
        return self.codec.encode(batch.state, batch.held_state, batch.time - batch.last_event_time)

    def threshold(self, state: np.ndarray) -> np.ndarray:
        """The paper's threshold ``sigma (|w| + |y|^(p+1))`` (eq. ``sigma_sf``) at ``state``."""
        state = np.asarray(state, dtype=float)
        columns = [state[..., i] for i in range(self.plant.n)]
        with np.errstate(all="ignore"):
            return self.config.sigma * self.plant.kernels.diagnostics(*columns, *columns)[3]

    # -- the step ------------------------------------------------------------------------------
    @staticmethod
    def _cached_lyapunov(batch: BatchState) -> np.ndarray | None:
        entry = batch.cache.get("lyapunov")
        return entry[1] if entry is not None and entry[0] is batch.state else None

    def step(self, batch: BatchState, actions: np.ndarray) -> StepOutput:
        """Advance every episode by one check period; mutates ``batch`` in place.

        Action 1 recomputes ``u = K(x(t_k))`` before integrating; action 0 keeps the held value.
        """
        plant = self.plant
        cfg = self.config
        n_batch = batch.state.shape[0]
        update = _update_mask(actions, n_batch)
        kernels = plant.kernels
        with np.errstate(all="ignore"):
            v_before = self._cached_lyapunov(batch)
            if v_before is None:
                v_before = kernels.lyapunov.rows((np.asarray(batch.state, dtype=float),))[0]
            n_update = np.count_nonzero(update)
            if n_update:
                # Computing K(x) on every row and selecting is cheaper than masked indexing; it is
                # the same elementwise function, so the updated rows get the same values either way.
                control = np.asarray(kernels.control.rows((batch.state,))).T
            if n_update == n_batch:
                inter_event = batch.time - batch.last_event_time
                batch.held_state = batch.state.copy()
                batch.held_input = control
                batch.last_event_time = batch.time.copy()
            elif n_update:
                column = update[:, None]
                inter_event = np.where(update, batch.time - batch.last_event_time, np.nan)
                batch.held_input = np.where(column, control, batch.held_input)
                batch.held_state = np.where(column, batch.state, batch.held_state)
                batch.last_event_time = np.where(update, batch.time, batch.last_event_time)
            else:
                inter_event = np.full(n_batch, np.nan)
            result = integrate_held_unchecked(plant, batch.state, batch.held_input, self.dt, cfg.substeps)
            batch.state = result.state
            batch.time = batch.time + self.dt
            batch.steps = batch.steps + 1
            v_after, error_norm, error_v_norm, threshold_scale, yw_norm = kernels.diagnostics.rows(
                (batch.state, batch.held_state)
            )
            batch.cache["lyapunov"] = (batch.state, v_after.copy())
            violation = v_after > v_before * (1.0 + cfg.violation_tolerance) + 1e-12
            observation = self.codec.assemble(
                batch.state,
                batch.held_state,
                batch.time - batch.last_event_time,
                error_v_norm,
                threshold_scale,
                yw_norm,
            )
        terminated = result.failed
        if terminated.any():
            # A diverging step may leave the observation box (or overflow float32): the failed
            # rows' observations are kept finite and in the space; info["failed"] says why.
            space = self.codec.space
            np.clip(np.nan_to_num(observation, nan=0.0), space.low, space.high, out=observation)
        truncated = ~terminated & (batch.steps >= self.max_steps)
        terms = {
            "update": -cfg.update_cost * update,
            "state": -cfg.state_cost * result.state_cost,
            "failure": -cfg.failure_penalty * terminated,
        }
        reward = terms["update"] + terms["state"] + terms["failure"]
        info = {
            "updated": update,
            "time": batch.time.copy(),
            "inter_event_time": inter_event,
            "error_norm": error_norm,
            "error_v_norm": error_v_norm,
            "threshold": cfg.sigma * threshold_scale,
            "lyapunov_before": v_before,
            "lyapunov_after": v_after,
            "stability_violation": violation,
            "failed": terminated.copy(),
            "non_finite": result.non_finite,
            "state_cost": result.state_cost,
            "reward_terms": terms,
        }
        return StepOutput(observation=observation, reward=reward, terminated=terminated, truncated=truncated, info=info)
