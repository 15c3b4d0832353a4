"""The one batched update-or-hold step shared by the single env, the vector env and the evaluator.

:class:`EventTriggeredCore` holds a plant and a resolved :class:`~etc_gym.envs.config.EnvConfig`;
:meth:`EventTriggeredCore.step` advances a :class:`BatchState` (the mutable state of ``B``
episodes) by one check period in place and returns a :class:`StepOutput`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.integrator import (
    HeldStepResult,
    IntegratorAccuracyWarning,
    integrate_held_unchecked,
    suggested_substeps,
)
from etc_gym.envs.jit import jit_requested, jit_threads, use_threads
from etc_gym.envs.jit import nominal_step as jit_nominal_step
from etc_gym.envs.jit import store_log_features as jit_store_log_features
from etc_gym.envs.observation import LOG_BOUNDS, ObservationCodec
from etc_gym.envs.scenario import Scenario
from etc_gym.plants.numeric import Plant

__all__ = [
    "BatchState",
    "SingleEpisode",
    "StepOutput",
    "EventTriggeredCore",
    "validate_actions",
    "scalar_info",
    "REWARD_TERMS",
    "RESET_OPTIONS",
]

REWARD_TERMS = ("update", "state", "failure", "error")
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
class ScenarioStreams:
    """The random streams of one episode under a scenario, split so that the disturbance
    realisation does not depend on the actions (the same for every policy from the same seed)."""

    disturbance: np.random.Generator
    noise: np.random.Generator
    loss: np.random.Generator

    @classmethod
    def from_generator(cls, rng: np.random.Generator) -> ScenarioStreams:
        """Three independent streams seeded from one draw of the episode's generator."""
        seeds = np.random.SeedSequence(int(rng.integers(2**63))).spawn(3)
        return cls(*(np.random.default_rng(s) for s in seeds))


DRAW_BLOCK_STEPS = 32
"""Fewest check periods of random draws an episode's streams buffer at a time (:class:`BufferedDraws`)."""

DRAW_BUFFER_VALUES = 1 << 18
"""Values a batch buffers per kind of draw, beyond ``DRAW_BLOCK_STEPS`` periods' (2 MB): small
batches buffer more periods, so that refills (one generator call per episode) are rare."""


class BufferedDraws:
    """The next draws of one generator per episode, buffered so that a step takes them vectorised.

    Row ``i`` holds, in order, the next values generator ``i`` gives (``random()`` doubles, or
    ``standard_normal()`` values): numpy's ``Generator`` draws element by element, so a block of
    ``k`` values is exactly the next ``k`` single draws, and consuming the buffer in order gives
    every episode the numbers (and the order) of drawing from its own generator one call at a
    time.  A row is refilled (one generator call) when fewer than a step's draws are left.

    :param generators: one per episode; used by this buffer only.
    :param normal: standard normal values, else uniform doubles in ``[0, 1)``.
    :param width: values buffered per row.
    """

    def __init__(self, generators: list[np.random.Generator], normal: bool, width: int) -> None:
        self.generators = list(generators)
        self.normal = normal
        self.width = int(width)
        self.values = np.empty((len(self.generators), self.width))
        self.position = np.full(len(self.generators), self.width, dtype=np.int64)  # empty until used

    def ensure(self, count: int) -> None:
        """Every row holds at least ``count`` unused values (refilling the rows that do not)."""
        values, width = self.values, self.width
        for i in np.flatnonzero(self.position > width - count).tolist():
            used = int(self.position[i])
            left = width - used
            if left:
                values[i, :left] = values[i, used:].copy()
            if self.normal:
                self.generators[i].standard_normal(out=values[i, left:])
            else:
                self.generators[i].random(out=values[i, left:])
            self.position[i] = 0

    def peek(self, count: int, offset: np.ndarray | None = None) -> np.ndarray:
        """The next ``count`` unused values of every row (after skipping ``offset`` of them), ``(B, count)``."""
        start = self.position if offset is None else self.position + offset
        rows = start.shape[0]
        first = int(start[0]) if rows else 0
        if not np.count_nonzero(start != first):  # every row at the same place (the common case): a slice
            return self.values[:, first : first + count].copy()
        # values[i, start[i] + j], taken from the flat buffer (cheaper than take_along_axis)
        index = start + np.arange(0, rows * self.width, self.width)
        if count == 1:
            return self.values.reshape(-1).take(index)[:, None]
        return self.values.reshape(-1).take(index[:, None] + np.arange(count))

    def take(self, count: int, where: np.ndarray | None = None) -> np.ndarray:
        """Consume the next ``count`` values of every row (of the rows ``where``; all rows are returned)."""
        self.ensure(count)
        out = self.peek(count)
        self.position += count if where is None else count * where
        return out

    def select(self, keep: np.ndarray) -> None:
        self.generators = [g for g, k in zip(self.generators, keep) if k]
        self.values, self.position = self.values[keep], self.position[keep]

    def replace(self, index: np.ndarray, fresh: BufferedDraws) -> None:
        """Rows ``index`` become the rows of ``fresh`` (new episodes)."""
        for i, gen in zip(index.tolist(), fresh.generators):
            self.generators[i] = gen
        self.values[index], self.position[index] = fresh.values, fresh.position


class ScenarioDraws:
    """The random streams (:class:`ScenarioStreams`) of a batch of episodes, buffered per kind."""

    def __init__(
        self, streams: list[ScenarioStreams], n: int, m: int, band_limited: bool, rows: int | None = None
    ) -> None:
        rows = max(1, len(streams) if rows is None else rows)  # the batch's size: it sets the widths

        def width(per_step: int) -> int:  # the values per row: at least DRAW_BLOCK_STEPS periods
            return per_step * max(DRAW_BLOCK_STEPS, min(4096, DRAW_BUFFER_VALUES // (rows * per_step)))

        self.noise = BufferedDraws([s.noise for s in streams], True, width(n))
        per_step = m if band_limited else 1 + m
        self.disturbance = BufferedDraws([s.disturbance for s in streams], band_limited, width(per_step))
        self.loss = BufferedDraws([s.loss for s in streams], False, width(1))

    def __len__(self) -> int:
        return len(self.loss.generators)

    def select(self, keep: np.ndarray) -> None:
        for draws in (self.noise, self.disturbance, self.loss):
            draws.select(keep)

    def replace(self, index: np.ndarray, fresh: ScenarioDraws) -> None:
        for mine, theirs in zip(
            (self.noise, self.disturbance, self.loss), (fresh.noise, fresh.disturbance, fresh.loss)
        ):
            mine.replace(index, theirs)


@dataclass
class SingleEpisode:
    """The state of one nominal episode as Python floats (the single env's fast path).

    The same content as a :class:`BatchState` of one row (:meth:`from_batch`, :meth:`to_batch`; the
    random streams are shared, not copied); ``lyapunov`` is ``V(state)``, the next step's ``V`` before.
    """

    state: list[float]
    held_state: list[float]
    held_input: Sequence[float]
    time: float
    last_event_time: float
    steps: int
    lyapunov: float
    measured: list[float] | None = None
    disturbance: list[float] | None = None
    streams: ScenarioDraws | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_batch(cls, batch: BatchState, lyapunov: float) -> SingleEpisode:
        return cls(
            batch.state[0].tolist(),
            batch.held_state[0].tolist(),
            batch.held_input[0].tolist(),
            float(batch.time[0]),
            float(batch.last_event_time[0]),
            int(batch.steps[0]),
            float(lyapunov),
            None if batch.measured is None else batch.measured[0].tolist(),
            None if batch.disturbance is None else batch.disturbance[0].tolist(),
            batch.streams,
        )

    def to_batch(self) -> BatchState:
        """A :class:`BatchState` of one row with the same values (new arrays)."""
        batch = BatchState(
            state=np.array([self.state]),
            held_state=np.array([self.held_state]),
            held_input=np.array([self.held_input]),
            time=np.array([self.time]),
            last_event_time=np.array([self.last_event_time]),
            steps=np.array([self.steps], dtype=np.int64),
            measured=None if self.measured is None else np.array([self.measured]),
            disturbance=None if self.disturbance is None else np.array([self.disturbance]),
            streams=self.streams,
        )
        batch.cache["lyapunov"] = (batch.state, np.array([self.lyapunov]))
        return batch


@dataclass
class StepOutput:
    """Batched result of one check period (arrays of shape ``(B,)`` unless noted)."""

    observation: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, np.ndarray | dict[str, np.ndarray]]


def scalar_info(info: dict[str, Any], index: int = 0) -> dict[str, Any]:
    """Element ``index`` of a batched info dict, as Python scalars (the single env's info)."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key == "inter_event_time":
            if info["updated"].item(index) and np.isfinite(value.item(index)):  # not for a lost update
                out[key] = float(value.item(index))
        elif isinstance(value, np.ndarray) and value.ndim > 1:  # e.g. the true state under a scenario
            out[key] = value[index].copy()
        elif isinstance(value, dict):
            out[key] = {k: float(v.item(index)) for k, v in value.items()}
        else:
            item = value.item(index)  # a Python bool for bool arrays, else a number
            out[key] = item if type(item) is bool else float(item)
    return out


def validate_actions(actions: np.ndarray, batch: int) -> np.ndarray:
    """Actions as an int array of shape ``(batch,)``, or a clear error (booleans are 0 and 1).

    :raises ValueError: if an action is not 0 (hold) or 1 (update), or the shape is wrong.
    """
    arr = np.asarray(actions)
    if arr.shape == () and batch == 1:
        arr = arr.reshape(1)
    if arr.shape != (batch,):
        raise ValueError(f"expected {batch} action(s) of shape ({batch},), got shape {arr.shape}")
    if not (arr.dtype == bool or np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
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
        elif not np.count_nonzero(
            actions.view(np.uint64) > 1 if actions.dtype == np.int64 else actions.astype(np.uint64) > 1
        ):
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
        self.scenario: Scenario = self.config.scenario
        self.nominal = self.scenario.is_nominal
        self._noise = self.scenario.noise_vector(plant.n)
        self._noise_list = self._noise.tolist()
        sc = self.scenario  # its derived constants, for the float step (step_one)
        self._noisy, self._disturbed, self._stochastic = sc.noisy, sc.disturbed, sc.stochastic
        self._switch = 1.0 - np.exp(-sc.disturbance_rate * self.dt)  # as _next_disturbance computes them
        a = np.exp(-2.0 * np.pi * sc.disturbance_rate * self.dt)
        self._band = (float(a), float(np.sqrt(1.0 - a * a) * sc.disturbance_amplitude))
        self._draw_needs = [
            (kind, need)
            for kind, need, used in (
                ("noise", plant.n, self._noisy),
                ("disturbance", 1 + plant.m, self._disturbed),
                ("loss", 1, sc.loss_probability > 0),
            )
            if used
        ]
        self._delay_substeps = self.scenario.delay_substeps(self.dt, self.config.substeps)
        # Model mismatch: the integrated plant; the controller, rules and theory keep ``plant``.
        self.true_plant = plant
        if self.scenario.mismatched:
            self.true_plant = plant.integrating(plant.spec.with_parameters(self.scenario.mismatch))
        self.codec = ObservationCodec(plant, self.horizon, self.dt)
        self.observation_space = self.codec.space
        self._substep_length = self.dt / self.config.substeps  # as integrate_held_unchecked computes it
        self._floats_need_errstate = plant.kernels.numpy_on_floats or self.true_plant.kernels.numpy_on_floats
        self._jit: Any = None
        self._jit_staged = False
        self._jit_logs: Any = None
        cfg = self.config
        self._jit_weights = np.array(
            [cfg.update_cost, cfg.state_cost, cfg.failure_penalty, cfg.error_cost, cfg.sigma, cfg.violation_tolerance],
            dtype=float,
        )
        # The compiled batched step (etc_gym/envs/jit.py), where numba is installed unless ETC_GYM_JIT=0: the
        # threads it runs on (0: the numpy step), read now; compiled (or loaded from numba's cache) at the first
        # step of two or more episodes, so a single env never imports numba.
        self._jit_threads = jit_threads() if self.nominal and jit_requested() else 0

    @property
    def jit_threads(self) -> int:
        """The threads of the compiled step for batches of two or more episodes; 0: the numpy step."""
        return self._jit_threads

    def _build_jit(self) -> None:
        self._jit = jit_nominal_step(self.plant, self._jit_threads)
        self._jit_logs = jit_store_log_features()
        self._jit_staged = bool(getattr(self._jit, "staged", False))

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_jit"] = state["_jit_logs"] = None  # compiled code: built again at the next batched step
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._jit_threads = state.get("_jit_threads", 0)  # (a core pickled before the JIT had the field)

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

    def initial_batch(
        self, x0: np.ndarray, rngs: list[np.random.Generator] | None = None, _rows: int | None = None
    ) -> BatchState:
        """Fresh episodes starting at ``x0`` (``(B, n)``); ``t_0`` is an event: ``u = K(x0)``.

        :param rngs: one generator per episode (needed under a random scenario: the episode's
            streams are seeded from it; with measurement noise ``u = K(x0 + noise)``).
        """
        x0 = np.array(x0, dtype=float)
        batch = x0.shape[0]
        if self.nominal:
            return BatchState(
                state=x0,
                held_state=x0.copy(),
                held_input=self.plant.control(x0),
                time=np.zeros(batch),
                last_event_time=np.zeros(batch),
                steps=np.zeros(batch, dtype=np.int64),
            )
        if self.scenario.stochastic and (rngs is None or len(rngs) != batch):
            raise ValueError(f"scenario {self.scenario.name!r} is random: give one generator per episode ({batch})")
        streams = None
        if rngs is not None:
            streams = ScenarioDraws(
                [ScenarioStreams.from_generator(rng) for rng in rngs],
                self.plant.n,
                self.plant.m,
                self.scenario.disturbance == "band_limited",
                _rows,
            )
        measured = self._measure(x0, streams)
        return BatchState(
            state=x0,
            held_state=measured.copy(),
            held_input=self.plant.control(measured),
            time=np.zeros(batch),
            last_event_time=np.zeros(batch),
            steps=np.zeros(batch, dtype=np.int64),
            measured=measured,
            disturbance=np.zeros((batch, self.plant.m)),
            streams=streams,
        )

    def reset_episodes(
        self, batch: BatchState, index: np.ndarray, x0: np.ndarray, rngs: list[np.random.Generator] | None = None
    ) -> None:
        """Start fresh episodes at ``x0`` (``(len(index), n)``) in rows ``index`` of ``batch``, in place.

        Each restarted row is exactly what :meth:`initial_batch` would give for its ``x0``.
        """
        x0 = np.array(x0, dtype=float).reshape(len(index), self.plant.n)
        cached = self._cached_lyapunov(batch)
        fresh = self.initial_batch(x0, rngs, len(batch.streams) if batch.streams is not None else None)
        for name in fresh.row_fields():
            getattr(batch, name)[index] = getattr(fresh, name)
        if fresh.streams is not None and batch.streams is not None:
            batch.streams.replace(index, fresh.streams)
        batch.cache.pop("jit_arguments", None)  # derived from the rows just replaced
        if cached is not None:
            lyapunov = cached.copy()
            lyapunov[index] = self.plant.lyapunov(x0)
            batch.cache["lyapunov"] = (batch.state, lyapunov)

    def observe(self, batch: BatchState) -> np.ndarray:
        """Observations of the batch, ``(B, 2 n + 4)`` float32 (of the measured state under noise)."""
        seen = batch.state if batch.measured is None else batch.measured
        return self.codec.encode(seen, batch.held_state, batch.time - batch.last_event_time)

    # -- the scenario's random parts ----------------------------------------------------------------
    def _measure(self, x: np.ndarray, streams: ScenarioDraws | None) -> np.ndarray:
        """``x`` as the sensor sees it: plus Gaussian noise drawn from each episode's noise stream
        (``standard_normal(n)`` per episode and check instant)."""
        if not self.scenario.noisy or streams is None:
            return x.copy()
        return x + streams.noise.take(self.plant.n) * self._noise

    def _next_disturbance(self, batch: BatchState) -> np.ndarray:
        """The input disturbance over the coming check period, ``(B, m)`` (drawn per episode)."""
        sc = self.scenario
        assert batch.disturbance is not None
        if not sc.disturbed or batch.streams is None:
            return batch.disturbance
        m, amplitude = self.plant.m, sc.disturbance_amplitude
        first = batch.steps == 0
        draws = batch.streams.disturbance
        if sc.disturbance == "piecewise_constant":
            # Per episode: ``random() < switch`` (not at its first step), then, at the first step
            # or on a switch, ``uniform(-A, A, size=m)`` = ``-A + (A - -A) random()``, as numpy computes it.
            switch = self._switch  # 1.0 - np.exp(-sc.disturbance_rate * self.dt)
            draws.ensure(1 + m)
            tested = ~first
            switched = first | (draws.peek(1)[:, 0] < switch)
            fresh = draws.peek(m, tested.astype(np.int64))
            draws.position += tested + m * switched
            low = -amplitude
            return np.where(switched[:, None], low + (amplitude - low) * fresh, batch.disturbance)
        # band_limited: first-order low-pass filtered white noise, stationary std = amplitude
        a = np.exp(-2.0 * np.pi * sc.disturbance_rate * self.dt)
        xi = draws.take(m)
        return np.where(first[:, None], amplitude * xi, a * batch.disturbance + np.sqrt(1.0 - a * a) * amplitude * xi)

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
        Under a scenario (:mod:`etc_gym.envs.scenario`) the step is :meth:`_step_scenario`.
        """
        plant = self.plant
        cfg = self.config
        n_batch = batch.state.shape[0]
        update = _update_mask(actions, n_batch)
        if not self.nominal:
            return self._step_scenario(batch, update)
        if self._jit_threads and n_batch > 1:
            if self._jit is None:
                self._build_jit()
            return self._step_jit(batch, update)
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
                batch.held_state = batch.state.copy(order="K")
                batch.held_input = control
                batch.last_event_time = batch.time.copy()
            elif n_update:
                # Selected on the rows (n, B): the new arrays are transposes of rows, as the state
                # is, so that the kernels read contiguous columns.
                inter_event = np.where(update, batch.time - batch.last_event_time, np.nan)
                batch.held_input = np.where(update, control.T, batch.held_input.T).T
                batch.held_state = np.where(update, batch.state.T, batch.held_state.T).T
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
                errors_ignored=True,
            )
        terms, reward = self._rewards(update, result, error_norm)
        return self._outputs(
            batch,
            update,
            inter_event,
            result,
            observation,
            v_before,
            v_after,
            error_norm,
            error_v_norm,
            cfg.sigma * threshold_scale,
            violation,
            terms,
            reward,
        )

    def _step_jit(self, batch: BatchState, update: np.ndarray) -> StepOutput:
        """:meth:`step` (nominal) through the compiled loop of :mod:`etc_gym.envs.jit`.

        The loop also computes the reward terms, the threshold and the violation flags (the float
        operations of :meth:`_outputs`, in their order); the observation's log features stay
        numpy's ``log10``.
        """
        cfg, plant = self.config, self.plant
        n_batch, n, m = batch.state.shape[0], plant.n, plant.m
        v_before = self._cached_lyapunov(batch)
        if v_before is None:
            with np.errstate(all="ignore"):
                v_before = plant.kernels.lyapunov.rows((np.asarray(batch.state, dtype=float),))[0]
        # The compiled loops raise no floating-point warnings (the staged step's numpy ufuncs run under
        # errstate), and the log features' arguments are at least LOG_FLOOR (or NaN).
        if self._jit_threads > 1:
            use_threads(self._jit_threads)  # numba's count is per calling thread
        state, held_state, held_input = np.empty((n_batch, n)), np.empty((n_batch, n)), np.empty((n_batch, m))
        time, last_event, steps = np.empty(n_batch), np.empty(n_batch), np.empty(n_batch, dtype=np.int64)
        inter_event, cost = np.empty(n_batch), np.empty(n_batch)
        failed, non_finite = np.empty(n_batch, dtype=bool), np.empty(n_batch, dtype=bool)
        diag, logs, terms = np.empty((5, n_batch)), np.empty((3, n_batch)), np.empty((4, n_batch))
        reward, threshold, violation = np.empty(n_batch), np.empty(n_batch), np.empty(n_batch, dtype=bool)
        observation = np.empty((n_batch, self.codec.dim), dtype=np.float32)
        outputs = (
            batch.state, batch.held_state, batch.held_input, batch.time, batch.last_event_time, batch.steps,
            v_before, update, self._substep_length, cfg.substeps, self.dt, self._jit_weights, state, held_state,
            held_input, time, last_event, steps, inter_event, cost, failed, non_finite, diag, observation, logs,
            terms, reward, threshold, violation,
        )  # fmt: skip
        if self._jit_staged:  # the staged step: the next step's first arguments, computed at its end
            entry = batch.cache.get("jit_arguments")
            arguments = self._jit(*outputs, args=entry[1] if entry is not None and entry[0] is batch.state else None)
        else:
            self._jit(*outputs)
        batch.state, batch.held_state, batch.held_input = state, held_state, held_input
        batch.time, batch.last_event_time, batch.steps = time, last_event, steps
        v_after, error_norm, error_v_norm = diag[0], diag[1], diag[2]
        batch.cache["lyapunov"] = (state, v_after.copy())
        if self._jit_staged and arguments is not None:
            batch.cache["jit_arguments"] = (state, arguments)
        np.log10(logs, out=logs)  # as ObservationCodec.assemble: numpy's log10, then the bounds
        self._jit_logs(logs, LOG_BOUNDS[0], LOG_BOUNDS[1], observation, 2 * n + 1)
        return self._outputs(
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

    # -- a batch of one on Python floats (the single env) ------------------------------------------
    def step_one(self, episode: SingleEpisode, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:meth:`step` of one nominal episode (a batch of one) on Python floats; mutates ``episode``.

        The same generated kernels on floats, in the same order of operations as :meth:`step`, so
        every value is bit for bit the batched one (tests/test_fast_paths.py).  A step the float
        path does not cover (the state leaves the domain or a float operation raises, e.g. a
        division by zero) is done by :meth:`step` on a batch of one instead.

        Under a scenario the episode's random numbers come from the same buffered streams
        (:class:`ScenarioDraws`), in the same order, as the batched step takes them.

        :param action: 0 (hold) or 1 (update), already validated.
        :returns: the single env's ``(observation, reward, terminated, truncated, info)``.
        """
        body = self._step_floats if self.nominal else self._step_floats_scenario
        try:
            if self._floats_need_errstate:
                with np.errstate(all="ignore"):
                    out = body(episode, action)
            else:
                out = body(episode, action)
        except (ArithmeticError, ValueError, TypeError):
            out = None
        if out is None:
            batch = episode.to_batch()
            result = self.step(batch, np.array([action], dtype=np.int64))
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
        self, ep: SingleEpisode, action: int
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]] | None:
        """The body of :meth:`step_one`; None (and ``ep`` untouched) where the float path stops."""
        cfg, kernels = self.config, self.plant.kernels
        x, time = ep.state, ep.time
        held_input: Sequence[float]
        if action:
            inter_event = time - ep.last_event_time
            held_state, held_input, last_event = x, kernels.control.scalar_fn(*x), time
        else:
            held_state, held_input, last_event = ep.held_state, ep.held_input, ep.last_event_time
        substep, h = kernels.substep.scalar_fn, self._substep_length
        cost = 0.0
        for i in range(cfg.substeps):
            *x, inside, increment = substep(*x, *held_input, h)
            if not inside:
                return None  # leaving the domain (or non-finite): the batched step handles it
            cost = increment if i == 0 else cost + increment
        time = time + self.dt
        steps = ep.steps + 1
        v_before = ep.lyapunov
        v_after, error_norm, error_v_norm, threshold_scale, yw_norm = kernels.diagnostics.scalar_fn(*x, *held_state)
        observation = self.codec.assemble_one(x, held_state, time - last_event, error_v_norm, threshold_scale, yw_norm)
        ep.state, ep.held_state, ep.held_input = x, held_state, held_input
        ep.time, ep.last_event_time, ep.steps, ep.lyapunov = time, last_event, steps, v_after
        info, reward = self._float_info(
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
        return observation, reward, False, steps >= self.max_steps, info

    def _float_info(
        self,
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
        cfg = self.config
        terms = {
            "update": -cfg.update_cost * action,
            "state": -cfg.state_cost * cost,
            "failure": -cfg.failure_penalty * 0,
            "error": -cfg.error_cost * (error_norm * error_norm) * self.dt if cfg.error_cost else 0.0,
        }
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
        return info, terms["update"] + terms["state"] + terms["failure"] + terms["error"]

    def _error_term(self, error_norm: np.ndarray, terminated: np.ndarray) -> np.ndarray:
        """``-error_cost |e|^2 dt`` per row (0 where the step failed: its error may be non-finite)."""
        if not self.config.error_cost:
            return np.zeros(np.shape(error_norm))
        with np.errstate(invalid="ignore", over="ignore"):
            term = -self.config.error_cost * np.square(error_norm) * self.dt
        return np.where(terminated, 0.0, term)

    def _integrate_floats(
        self, x: list[float], u: Sequence[float], dt: float, substeps: int
    ) -> tuple[list[float], float] | None:
        """``integrate_held_unchecked`` of the integrated plant for one episode on floats; None if it leaves the domain."""
        substep, h = self.true_plant.kernels.substep.scalar_fn, dt / substeps
        cost = 0.0
        for i in range(substeps):
            *x, inside, increment = substep(*x, *u, h)
            if not inside:
                return None
            cost = increment if i == 0 else cost + increment
        return x, cost

    def _step_floats_scenario(
        self, ep: SingleEpisode, action: int
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]] | None:
        """:meth:`_step_scenario` for one episode on floats; None (and ``ep`` untouched) where it stops."""
        cfg, sc, kernels = self.config, self.scenario, self.plant.kernels
        draws, n, m = ep.streams, self.plant.n, self.plant.m
        assert ep.measured is not None and ep.disturbance is not None
        if self._stochastic and draws is None:
            return None
        # Every draw of this step is read ahead and committed only at the end (a fallback redraws).
        if draws is not None:
            for kind, need in self._draw_needs:
                buffer = getattr(draws, kind)
                if buffer.position[0] > buffer.width - need:
                    buffer.ensure(need)
        disturbance = ep.disturbance
        moves: list[tuple[BufferedDraws, int]] = []
        first = ep.steps == 0
        if self._disturbed and draws is not None:
            buffer = draws.disturbance
            at = int(buffer.position[0])
            row = buffer.values[0]
            if sc.disturbance == "piecewise_constant":
                skip = 0 if first else 1
                if first or row[at] < self._switch:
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
                    a, gain = self._band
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
        j, substeps = self._delay_substeps, cfg.substeps
        if j == 0:
            result = self._integrate_floats(x, u_after, self.dt, substeps)
        else:
            h = self.dt / substeps
            result = self._integrate_floats(x, u_before, h * j, j)
            if result is not None and j < substeps:
                second = self._integrate_floats(result[0], u_after, h * (substeps - j), substeps - j)
                result = None if second is None else (second[0], result[1] + second[1])
        if result is None:
            return None
        x, cost = result
        if self._noisy and draws is not None:
            at = int(draws.noise.position[0])
            noise = draws.noise.values[0, at : at + n].tolist()
            measured = [v + e * s for v, e, s in zip(x, noise, self._noise_list)]
            moves.append((draws.noise, n))
        else:
            measured = list(x)
        time = time + self.dt
        steps = ep.steps + 1
        v_before = ep.lyapunov
        v_after, error_norm, error_v_norm, threshold_scale, yw_norm = kernels.diagnostics.scalar_fn(*x, *held_state)
        if self._noisy:
            _, _, obs_error_v, obs_scale, obs_yw = kernels.diagnostics.scalar_fn(*measured, *held_state)
        else:
            obs_error_v, obs_scale, obs_yw = error_v_norm, threshold_scale, yw_norm
        observation = self.codec.assemble_one(measured, held_state, time - last_event, obs_error_v, obs_scale, obs_yw)
        for buffer, count in moves:  # commit the draws
            buffer.position[0] += count
        ep.state, ep.held_state, ep.held_input, ep.measured, ep.disturbance = (
            x, held_state, new_input, measured, disturbance
        )  # fmt: skip
        ep.time, ep.last_event_time, ep.steps, ep.lyapunov = time, last_event, steps, v_after
        info, reward = self._float_info(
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
        return observation, reward, False, steps >= self.max_steps, info

    def _rewards(
        self, update: np.ndarray, result: HeldStepResult, error_norm: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The reward terms (:data:`REWARD_TERMS`) and their sum, per row (the numpy step paths)."""
        cfg = self.config
        terms = {
            "update": -cfg.update_cost * update,
            "state": -cfg.state_cost * result.state_cost,
            "failure": -cfg.failure_penalty * result.failed,
            "error": self._error_term(error_norm, result.failed),
        }
        return terms, terms["update"] + terms["state"] + terms["failure"] + terms["error"]

    def _outputs(
        self,
        batch: BatchState,
        update: np.ndarray,
        inter_event: np.ndarray,
        result: HeldStepResult,
        observation: np.ndarray,
        v_before: np.ndarray,
        v_after: np.ndarray,
        error_norm: np.ndarray,
        error_v_norm: np.ndarray,
        threshold: np.ndarray,
        violation: np.ndarray,
        terms: dict[str, np.ndarray],
        reward: np.ndarray,
        extra: dict[str, np.ndarray] | None = None,
    ) -> StepOutput:
        """Episode ends and the info arrays of one step, from its rewards (shared by every step path)."""
        terminated = result.failed
        if np.count_nonzero(terminated):
            # A diverging step may leave the observation box (or overflow float32): the failed
            # rows' observations are kept finite and in the space; info["failed"] says why.
            space = self.codec.space
            np.clip(np.nan_to_num(observation, nan=0.0), space.low, space.high, out=observation)
        truncated = ~terminated & (batch.steps >= self.max_steps)
        info = {
            "updated": update,
            "time": batch.time.copy(),
            "inter_event_time": inter_event,
            "error_norm": error_norm,
            "error_v_norm": error_v_norm,
            "threshold": threshold,
            "lyapunov_before": v_before,
            "lyapunov_after": v_after,
            "stability_violation": violation,
            "failed": terminated.copy(),
            "non_finite": result.non_finite,
            "state_cost": result.state_cost,
            "reward_terms": terms,
        }
        if extra:
            info.update(extra)
        return StepOutput(observation=observation, reward=reward, terminated=terminated, truncated=truncated, info=info)

    def _step_scenario(self, batch: BatchState, update: np.ndarray) -> StepOutput:
        """:meth:`step` under a scenario: noise, disturbance, mismatch, delay and lost updates."""
        cfg, kernels = self.config, self.plant.kernels
        n_batch = batch.state.shape[0]
        assert batch.measured is not None
        with np.errstate(all="ignore"):
            v_before = self._cached_lyapunov(batch)
            if v_before is None:
                v_before = kernels.lyapunov.rows((np.asarray(batch.state, dtype=float),))[0]
            disturbance = self._next_disturbance(batch)
            batch.disturbance = disturbance
            lost = np.zeros(n_batch, dtype=bool)
            if self.scenario.loss_probability > 0 and batch.streams is not None:
                # ``random() < p`` per episode that asked for an update
                lost = update & (batch.streams.loss.take(1, update)[:, 0] < self.scenario.loss_probability)
            effective = update & ~lost
            control = np.asarray(kernels.control.rows((batch.measured,)))  # on the measured state, (m, B)
            old_input = batch.held_input
            new_input = np.where(effective, control, old_input.T).T  # selected on rows, as in step
            inter_event = np.where(effective, batch.time - batch.last_event_time, np.nan)
            batch.held_state = np.where(effective, batch.measured.T, batch.held_state.T).T
            batch.last_event_time = np.where(effective, batch.time, batch.last_event_time)
            batch.held_input = new_input
            result = self._integrate_delayed(batch.state, old_input + disturbance, new_input + disturbance)
            batch.state = result.state
            batch.time = batch.time + self.dt
            batch.steps = batch.steps + 1
            batch.measured = self._measure(batch.state, batch.streams)
            v_after, error_norm, error_v_norm, threshold_scale, yw_norm = kernels.diagnostics.rows(
                (batch.state, batch.held_state)
            )
            if self.scenario.noisy:  # the observation is of what the sensor sees
                _, _, obs_error_v, obs_scale, obs_yw = kernels.diagnostics.rows((batch.measured, batch.held_state))
            else:
                obs_error_v, obs_scale, obs_yw = error_v_norm, threshold_scale, yw_norm
            batch.cache["lyapunov"] = (batch.state, np.array(v_after, dtype=float))
            violation = v_after > v_before * (1.0 + cfg.violation_tolerance) + 1e-12
            observation = self.codec.assemble(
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
        terms, reward = self._rewards(update, result, error_norm)
        return self._outputs(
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

    def _integrate_delayed(self, x: np.ndarray, u_before: np.ndarray, u_after: np.ndarray) -> HeldStepResult:
        """One check period on the integrated (possibly mismatched) plant; the input switches from
        ``u_before`` to ``u_after`` after the scenario's delay (rows that did not update have both equal)."""
        plant, substeps = self.true_plant, self.config.substeps
        j = self._delay_substeps
        if j == 0:
            return integrate_held_unchecked(plant, x, u_after, self.dt, substeps)
        h = self.dt / substeps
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
