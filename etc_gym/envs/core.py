"""The one batched update-or-hold step shared by the single env, the vector env and the evaluator.

:class:`EventTriggeredCore` holds a plant and a resolved :class:`~etc_gym.envs.config.EnvConfig`;
:meth:`EventTriggeredCore.step` advances a :class:`BatchState` (the mutable state of ``B``
episodes) by one check period in place and returns a :class:`StepOutput`.

The step has one module per path, each holding methods of :class:`EventTriggeredCore`: the numpy
step is here, the compiled nominal step in :mod:`etc_gym.envs.step_jit`, the step under a scenario
in :mod:`etc_gym.envs.step_scenario` (its random numbers in :mod:`etc_gym.envs.draws`), one
episode on Python floats in :mod:`etc_gym.envs.step_floats`; the batch state in
:mod:`etc_gym.envs.batch` and the reward, written once for all of them, in :mod:`etc_gym.envs.reward`.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from etc_gym.envs import step_floats, step_jit, step_scenario
from etc_gym.envs.batch import (
    RESET_OPTIONS,
    BatchState,
    SingleEpisode,
    StepOutput,
    _update_mask,
    scalar_info,
    validate_actions,
)
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.draws import DRAW_BLOCK_STEPS as DRAW_BLOCK_STEPS
from etc_gym.envs.draws import BufferedDraws as BufferedDraws
from etc_gym.envs.draws import ScenarioDraws, ScenarioStreams
from etc_gym.envs.integrator import (
    HeldStepResult,
    IntegratorAccuracyWarning,
    integrate_held_unchecked,
    suggested_substeps,
)
from etc_gym.envs.jit import jit_requested, jit_threads
from etc_gym.envs.observation import ObservationCodec
from etc_gym.envs.reward import REWARD_TERMS, error_term_rows, reward_terms
from etc_gym.envs.scenario import Scenario
from etc_gym.errors import InvalidInputError, InvalidTypeError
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


class EventTriggeredCore:
    """Plant, configuration and the batched step function.

    :param plant: the plant.
    :param config: settings (:class:`~etc_gym.envs.config.EnvConfig`; the plant's task
        defaults fill those left None).
    """

    def __init__(self, plant: Plant, config: EnvConfig | None = None) -> None:
        if not isinstance(plant, Plant):
            raise InvalidTypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
        config = EnvConfig() if config is None else config
        if not isinstance(config, EnvConfig):
            raise InvalidTypeError(f"config must be an EnvConfig, got {type(config).__name__}")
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

    # The step's paths, each in its module: the compiled nominal step, the scenario step, the float step.
    _build_jit = step_jit._build_jit
    _step_jit = step_jit._step_jit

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
            raise InvalidInputError(
                f"initial_state for plant {self.plant.name!r} must have shape ({n},), got {x0.shape}"
            )
        if not np.all(np.isfinite(x0)):
            raise InvalidInputError(f"initial_state must be finite, got {x0.tolist()}")
        if not self.plant.in_domain(x0[None, :])[0]:
            raise InvalidInputError(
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
            raise InvalidInputError(f"unknown reset option(s) {sorted(unknown)}; allowed: {list(RESET_OPTIONS)}")
        if "initial_state" in options:
            if "initial_set" in options or "index" in options:
                raise InvalidInputError(
                    "give either 'initial_state' or 'initial_set' (with optional 'index'), not both"
                )
            return self.check_initial_state(options["initial_state"])
        if "initial_set" in options:
            name = options["initial_set"]
            sets = self.plant.task.initial_sets
            if not isinstance(name, str) or (name not in sets and name != "reference"):
                allowed = sorted({*sets, "reference"})
                raise InvalidInputError(
                    f"unknown initial_set {name!r} for plant {self.plant.name!r}; allowed: {allowed}"
                )
            rows = self.plant.initial_set(name)
            index = options.get("index")
            if index is None:
                index = int(rng.integers(len(rows)))
            if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
                raise InvalidInputError(
                    f"index must be an integer row number of set {name!r} (0 to {len(rows) - 1}), got {index!r}"
                )
            if not 0 <= index < len(rows):
                raise InvalidInputError(
                    f"index must be an integer in [0, {len(rows) - 1}] for set {name!r}, got {index!r}"
                )
            return self.check_initial_state(rows[index])
        if "index" in options:
            raise InvalidInputError("'index' needs 'initial_set'")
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
            raise InvalidInputError(
                f"scenario {self.scenario.name!r} is random: give one generator per episode ({batch})"
            )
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

    _measure = step_scenario._measure
    _next_disturbance = step_scenario._next_disturbance
    _step_scenario = step_scenario._step_scenario
    _integrate_delayed = step_scenario._integrate_delayed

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

    step_one = step_floats.step_one
    _step_floats = step_floats._step_floats
    _float_info = step_floats._float_info
    _integrate_floats = step_floats._integrate_floats
    _step_floats_scenario = step_floats._step_floats_scenario

    def _rewards(
        self, update: np.ndarray, result: HeldStepResult, error_norm: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The reward terms (:data:`REWARD_TERMS`) and their sum, per row (the numpy step paths)."""
        cfg = self.config
        error = error_term_rows(result.failed, error_norm, cfg.error_cost, self.dt)
        *values, reward = reward_terms(
            update, result.state_cost, result.failed, error, cfg.update_cost, cfg.state_cost, cfg.failure_penalty
        )
        return dict(zip(REWARD_TERMS, values)), reward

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
