"""The batched update-or-hold step shared by the single env, the vector env and the evaluator.

:class:`EventTriggeredCore` holds a plant and a resolved :class:`~etc_gym.envs.config.EnvConfig`;
:meth:`EventTriggeredCore.step` advances a :class:`~etc_gym.envs.batch.BatchState` (the mutable
state of ``B`` episodes) by one check period in place and returns a
:class:`~etc_gym.envs.batch.StepOutput`.  The step itself is :func:`etc_gym.envs.step.check_period`,
written once; the core runs its compiled loop (:func:`etc_gym.envs.loops.step_rows`, compiled with
the plant's kernels by :mod:`etc_gym.envs.compiled`) over the rows of the batch, for a batch of
one (the single env, :meth:`EventTriggeredCore.step_single`) as for a thousand.
"""

from __future__ import annotations

import functools
import operator
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from etc_gym.envs import batch as batch_state
from etc_gym.envs.compiled import CompiledPlant, compiled_plant, entry_point
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.draws import ScenarioDraws, ScenarioStreams
from etc_gym.envs.integrator import IntegratorAccuracyWarning, suggested_substeps
from etc_gym.envs.observation import ObservationCodec
from etc_gym.envs.scenario import Scenario
from etc_gym.envs.step import INFO_FIELDS, REWARD_TERMS, StepSettings
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.moved import module_getattr
from etc_gym.plants.numeric import Plant
from etc_gym.variables import jit_threads

__all__ = ["EventTriggeredCore", "RECORD_ROWS", "INFO_COLUMN", "FLAG_FIELDS"]

_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(threads: int) -> ThreadPoolExecutor:
    """A pool of ``threads`` worker threads, one per count and process."""
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="etc_gym_step")
    return _POOLS[threads]


RECORD_ROWS = (*INFO_FIELDS, *(f"reward_{name}" for name in REWARD_TERMS))
"""The rows of a step's record: the fields of :class:`~etc_gym.envs.step.PeriodInfo`, then the reward's terms."""
INFO_COLUMN = {name: j for j, name in enumerate(RECORD_ROWS)}
"""The row of each field in a step's record."""
FLAG_FIELDS = ("updated", "stability_violation", "failed", "non_finite", "lost")
"""The fields of the record that are flags (0.0 / 1.0; booleans in the info)."""
_FLAG_COLUMNS = [INFO_COLUMN[name] for name in FLAG_FIELDS]
_FLAG = {name: j for j, name in enumerate(FLAG_FIELDS)}
_INFO_KEYS = ("error_norm", "error_v_norm", "threshold", "lyapunov_before", "lyapunov_after")
_REWARD = [(name, INFO_COLUMN["reward_" + name]) for name in REWARD_TERMS]
_C = INFO_COLUMN
_TWO_D_OUTPUTS = frozenset({"state", "held_state", "held_input", "disturbance", "record"})
"""The step's outputs of shape ``(rows, width)`` (the others are ``(rows,)``)."""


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
        self.settings: StepSettings = self.config.step_settings(plant)
        """The step's settings (:meth:`EnvConfig.step_settings <etc_gym.envs.config.EnvConfig.step_settings>`)."""
        # Model mismatch: the integrated plant; the controller, rules and theory keep ``plant``.
        self.true_plant = plant
        if self.scenario.mismatched:
            self.true_plant = plant.integrating(plant.spec.with_parameters(self.scenario.mismatch))
        self.codec = ObservationCodec(plant, self.horizon, self.dt)
        self.observation_space = self.codec.space
        self._draw_needs = {
            "noise": plant.n,
            "disturbance": plant.m + 1,  # a period reads m + 1 (the switch draw and m values)
            "loss": 1,
        }
        self._jit_threads = jit_threads()
        self._loops: CompiledPlant | None = None
        self._single: dict[str, Any] | None = None  # the single env's reused buffers (step_single)
        self._batched: dict[str, Any] | None = None  # the same for step(in_place=True)
        self._no_draws: tuple[np.ndarray, ...] | None = None  # the nominal step's empty draws (_draws)

    @property
    def jit_threads(self) -> int:
        """The threads the batched step runs on (``ETC_GYM_JIT_THREADS``; 1: a serial loop)."""
        return self._jit_threads

    @property
    def loops(self) -> CompiledPlant:
        """The plant's compiled loops (:func:`etc_gym.envs.compiled.compiled_plant`), built at first use."""
        if self._loops is None:
            self._loops = compiled_plant(self.plant, None if self.true_plant is self.plant else self.true_plant)
        return self._loops

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # compiled code and buffers: made again at the next step
        state["_loops"] = state["_single"] = state["_batched"] = None
        return state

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
        unknown = set(options) - set(batch_state.RESET_OPTIONS)
        if unknown:
            raise InvalidInputError(
                f"unknown reset option(s) {sorted(unknown)}; allowed: {list(batch_state.RESET_OPTIONS)}"
            )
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
        self, x0: np.ndarray, rngs: list[np.random.Generator] | None = None, rows: int | None = None
    ) -> batch_state.BatchState:
        """Fresh episodes starting at ``x0`` (``(B, n)``); ``t_0`` is an event: ``u = K(x0)``.

        :param rngs: one generator per episode (needed under a random scenario: the episode's
            streams are seeded from it; with measurement noise ``u = K(x0 + noise)``).
        :param rows: the size of the batch the episodes join (it sets the draws' buffer widths).
        """
        x0 = np.array(x0, dtype=float, order="C")
        batch = x0.shape[0]
        loops, s = self.loops, self.settings
        lyapunov = np.empty(batch)
        loops.lyapunov_rows(x0, s, lyapunov)
        if self.nominal:
            held_input = np.empty((batch, self.plant.m))
            loops.control_rows(x0, s, held_input)
            out = batch_state.BatchState(
                state=x0,
                held_state=x0.copy(),
                held_input=held_input,
                time=np.zeros(batch),
                last_event_time=np.zeros(batch),
                steps=np.zeros(batch, dtype=np.int64),
            )
            out.cache["lyapunov"] = (out.state, lyapunov)
            return out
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
                rows,
            )
        measured = x0.copy()
        if self.settings.noisy and streams is not None:
            streams.noise.ensure(self.plant.n)
            loops.measure_rows(x0, streams.noise.values, streams.noise.position, s, measured)
        held_input = np.empty((batch, self.plant.m))
        loops.control_rows(measured, s, held_input)
        out = batch_state.BatchState(
            state=x0,
            held_state=measured.copy(),
            held_input=held_input,
            time=np.zeros(batch),
            last_event_time=np.zeros(batch),
            steps=np.zeros(batch, dtype=np.int64),
            measured=measured,
            disturbance=np.zeros((batch, self.plant.m)),
            streams=streams,
        )
        out.cache["lyapunov"] = (out.state, lyapunov)
        return out

    def reset_episodes(
        self,
        batch: batch_state.BatchState,
        index: np.ndarray,
        x0: np.ndarray,
        rngs: list[np.random.Generator] | None = None,
    ) -> None:
        """Start fresh episodes at ``x0`` (``(len(index), n)``) in rows ``index`` of ``batch``, in place.

        Each restarted row is exactly what :meth:`initial_batch` would give for its ``x0``.
        """
        x0 = np.array(x0, dtype=float).reshape(len(index), self.plant.n)
        lyapunov = self.lyapunov(batch)
        fresh = self.initial_batch(x0, rngs, len(batch.streams) if batch.streams is not None else None)
        for name in fresh.row_fields():
            getattr(batch, name)[index] = getattr(fresh, name)
        if fresh.streams is not None and batch.streams is not None:
            batch.streams.replace(index, fresh.streams)
        lyapunov = lyapunov.copy()
        lyapunov[index] = fresh.cache["lyapunov"][1]
        batch.cache["lyapunov"] = (batch.state, lyapunov)

    def lyapunov(self, batch: batch_state.BatchState) -> np.ndarray:
        """``V`` of every episode's state (kept from the last step while ``batch.state`` is the same array)."""
        entry = batch.cache.get("lyapunov")
        if entry is not None and entry[0] is batch.state:
            return entry[1]
        values = np.empty(batch.state.shape[0])
        self.loops.lyapunov_rows(np.ascontiguousarray(batch.state, dtype=float), self.settings, values)
        batch.cache["lyapunov"] = (batch.state, values)
        return values

    def observe(self, batch: batch_state.BatchState) -> np.ndarray:
        """Observations of the batch, ``(B, 2 n + 4)`` float32 (of the measured state under noise)."""
        seen = batch.state if batch.measured is None else batch.measured
        obs = np.empty((seen.shape[0], self.codec.dim), dtype=np.float32)
        self.loops.observe_rows(
            np.ascontiguousarray(seen, dtype=float),
            np.ascontiguousarray(batch.held_state, dtype=float),
            batch.time,
            batch.last_event_time,
            self.settings,
            obs,
        )
        return obs

    def threshold(self, state: np.ndarray) -> np.ndarray:
        """The paper's threshold ``sigma (|w| + |y|^(p+1))`` (eq. ``sigma_sf``) at ``state``."""
        state = np.asarray(state, dtype=float)
        columns = [state[..., i] for i in range(self.plant.n)]
        with np.errstate(all="ignore"):
            return self.config.sigma * self.plant.kernels.diagnostics(*columns, *columns)[3]

    # -- the step ------------------------------------------------------------------------------
    def _draws(self, batch: batch_state.BatchState) -> tuple[np.ndarray, ...]:
        """The draws of every kind and their positions, each row holding a check period's worth."""
        streams = batch.streams
        if streams is None:  # no draws (the loop reads none and adds 0 to the positions): shared arrays
            rows = batch.state.shape[0]
            if self._no_draws is None or self._no_draws[0].shape[0] != rows:
                empty, at = np.empty((rows, 0)), np.zeros(rows, dtype=np.int64)
                self._no_draws = (empty, at, empty, at, empty, at)
            return self._no_draws
        out: list[np.ndarray] = []
        for kind in ("noise", "disturbance", "loss"):
            buffer = getattr(streams, kind)
            buffer.ensure(self._draw_needs[kind])
            out += [buffer.values, buffer.position]
        return tuple(out)

    def _arguments(
        self, batch: batch_state.BatchState, update: np.ndarray, out: dict[str, np.ndarray]
    ) -> tuple[Any, ...]:
        """The arguments of the compiled loop :func:`~etc_gym.envs.loops.step_rows`: the batch's
        arrays (C-ordered), the actions, the draws, the settings and the output arrays ``out``."""
        state = np.ascontiguousarray(batch.state)
        measured = state if batch.measured is None else batch.measured
        disturbance = batch.disturbance if batch.disturbance is not None else out["disturbance"]
        return (
            state, np.ascontiguousarray(batch.held_state), np.ascontiguousarray(batch.held_input), measured,
            disturbance, batch.time, batch.last_event_time, batch.steps, self.lyapunov(batch), update,
            *self._draws(batch), self.settings, out["state"], out["held_state"], out["held_input"], out["measured"],
            out["disturbance"], out["time"], out["last_event_time"], out["steps"], out["lyapunov"], out["record"],
            out["observation"],
        )  # fmt: skip

    def _run(self, arguments: tuple[Any, ...], step: Any = None) -> None:
        """The compiled loop over the rows (in blocks on ``ETC_GYM_JIT_THREADS`` threads for a large
        batch); ``step``: its compiled entry for exactly these arguments' types (default: the
        dispatcher, which types them)."""
        if step is None:
            step = self.loops.step_rows
        rows = arguments[0].shape[0]
        if self._jit_threads < 2 or rows < 128:
            step(*arguments)
            return
        threads = min(self._jit_threads, rows // 64)
        # Rows in blocks, one per thread (the compiled loop releases the GIL): the same operations per row.
        bounds = np.linspace(0, rows, threads + 1).astype(int).tolist()
        settings = next(j for j, value in enumerate(arguments) if value is self.settings)  # by identity: arrays

        def run(block: tuple[int, int]) -> None:
            a, b = block
            step(*(value if j == settings else value[a:b] for j, value in enumerate(arguments)))

        list(_pool(threads).map(run, list(zip(bounds[:-1], bounds[1:]))))

    def _outputs(self, rows: int, nominal_measured: bool) -> dict[str, np.ndarray]:
        # The float64 outputs as consecutive C-ordered pieces of one block (one allocation, not nine).
        widths = self._output_widths
        block = np.empty(rows * self._output_columns)
        out: dict[str, np.ndarray] = {}
        at = 0
        for name, width in widths.items():
            piece = block[at : at + rows * width]
            out[name] = piece.reshape(rows, width) if name in _TWO_D_OUTPUTS else piece
            at += rows * width
        out["disturbance"].fill(0.0)
        out["steps"] = np.empty(rows, dtype=np.int64)
        out["observation"] = np.empty((rows, self.codec.dim), dtype=np.float32)
        out["measured"] = out["state"] if nominal_measured else np.empty((rows, self.plant.n))
        return out

    @functools.cached_property
    def _output_columns(self) -> int:
        return sum(self._output_widths.values())

    @functools.cached_property
    def _output_widths(self) -> dict[str, int]:
        """Columns per row of each float64 output of the step (:meth:`_outputs`)."""
        n, m = self.plant.n, self.plant.m
        return {
            "state": n, "held_state": n, "held_input": m, "disturbance": m, "time": 1, "last_event_time": 1,
            "lyapunov": 1, "record": len(RECORD_ROWS),
        }  # fmt: skip

    def _commit(self, batch: batch_state.BatchState, out: dict[str, np.ndarray]) -> None:
        batch.state, batch.held_state, batch.held_input = out["state"], out["held_state"], out["held_input"]
        batch.time, batch.last_event_time, batch.steps = out["time"], out["last_event_time"], out["steps"]
        if batch.measured is not None:
            batch.measured, batch.disturbance = out["measured"], out["disturbance"]
        batch.cache["lyapunov"] = (batch.state, out["lyapunov"])

    def _keep_in_space(self, observation: np.ndarray, failed: np.ndarray) -> None:
        """A diverging step may leave the observation box (or overflow float32): the failed rows'
        observations are kept finite and in the space; ``info["failed"]`` says why."""
        space = self.codec.space
        rows = np.flatnonzero(failed)
        observation[rows] = np.clip(np.nan_to_num(observation[rows], nan=0.0), space.low, space.high)

    def step(
        self, batch: batch_state.BatchState, actions: np.ndarray, in_place: bool = False
    ) -> batch_state.StepOutput:
        """Advance every episode by one check period; mutates ``batch`` in place.

        Action 1 recomputes ``u = K(x(t_k))`` before integrating; action 0 keeps the held value
        (:func:`etc_gym.envs.step.check_period`).

        :param in_place: write the new state into ``batch``'s own arrays (as the single env does),
            for a caller that keeps no reference to them across steps (the batched env's private
            batch); by default ``batch`` gets new arrays, and arrays read from it before the step
            keep their values.  The numbers are the same either way.
        :raises ValueError: actions that are not 0 or 1, or of the wrong shape.
        """
        rows = batch.state.shape[0]
        update = batch_state.update_mask(actions, rows)
        if in_place:
            record_rows, observation = self._step_in_place(batch, update)
        else:
            out = self._outputs(rows, batch.measured is None)
            self._run(self._arguments(batch, update, out))
            self._commit(batch, out)
            record_rows, observation = out["record"], out["observation"]
        record = record_rows.T  # (R, B): the fields' values (strided views)
        # the flags at once, (F, B) (take: faster than indexing with the list)
        flags = (record_rows.take(_FLAG_COLUMNS, axis=1) != 0).T
        failed = flags[_FLAG["failed"]]
        if failed.any():
            self._keep_in_space(observation, failed)
        info: dict[str, Any] = {"updated": update, "time": record[_C["time"]]}
        info["inter_event_time"] = record[_C["inter_event_time"]]
        for key in _INFO_KEYS:
            info[key] = record[_C[key]]
        info["stability_violation"] = flags[_FLAG["stability_violation"]]
        info["failed"] = failed
        info["non_finite"] = flags[_FLAG["non_finite"]]
        info["state_cost"] = record[_C["state_cost"]]
        info["reward_terms"] = {name: record[j] for name, j in _REWARD}
        if not self.nominal:
            info["lost"] = flags[_FLAG["lost"]]
            info["state"] = batch.state.copy()
            info["disturbance"] = batch.disturbance.copy()  # type: ignore[union-attr]
        truncated = ~failed & (batch.steps >= self.max_steps)
        return batch_state.StepOutput(
            observation=observation,
            reward=record[_C["reward"]],
            terminated=failed.copy(),
            truncated=truncated,
            info=info,
        )

    def _in_place_run(self, batch: batch_state.BatchState) -> dict[str, Any]:
        """The loop stepping ``batch`` in place: copies of its arrays become the loop's inputs and
        outputs at once (each row read before it is written), so its arguments are built once.

        Returns those arrays, ``"arguments"`` (a list; the ``"slots"`` of the update mask, the
        record and the observation in it), the loop's compiled ``"step"`` for exactly these
        arguments' types, and ``"key"``: the arrays that must still be the batch's for the run to
        be reused (:meth:`_same_run`)."""
        rows = batch.state.shape[0]
        out: dict[str, Any] = self._outputs(rows, batch.measured is None)
        out["update"] = np.zeros(rows, dtype=bool)
        for name in ("state", "held_state", "held_input", "time", "last_event_time", "steps"):
            out[name][...] = getattr(batch, name)
        if batch.measured is not None:
            out["measured"][...] = batch.measured
            out["disturbance"][...] = batch.disturbance
        out["lyapunov"][...] = self.lyapunov(batch)
        self._commit(batch, out)
        arguments = self._arguments(batch, out["update"], out)
        out["step"] = entry_point(self.loops.step_rows, arguments)
        out["arguments"] = list(arguments)
        out["slots"] = tuple(
            next(j for j, value in enumerate(arguments) if value is out[name])
            for name in ("update", "record", "observation")
        )
        out["key"] = self._run_key(batch)
        return out

    def _run_key(self, batch: batch_state.BatchState) -> tuple[Any, ...]:
        """The batch and the arrays an in-place run reads and writes (compared by identity)."""
        fields = (batch.state, batch.held_state, batch.held_input, batch.time, batch.last_event_time, batch.steps)
        return (batch, *fields, batch.measured, batch.disturbance, *self._draws(batch))

    def _same_run(self, run: dict[str, Any] | None, batch: batch_state.BatchState) -> bool:
        """Whether ``run`` (:meth:`_in_place_run`) still steps ``batch``: its arrays are the same
        objects (a reset of rows writes into them; a new batch or a dropped row makes new ones)."""
        return run is not None and all(map(operator.is_, self._run_key(batch), run["key"]))

    def _step_in_place(self, batch: batch_state.BatchState, update: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step`'s loop on ``batch``'s own arrays; returns the new record and observation."""
        run = self._batched
        if not self._same_run(run, batch):
            run = self._batched = self._in_place_run(batch)
        assert run is not None
        lyapunov = self.lyapunov(batch)
        if lyapunov is not run["lyapunov"]:  # a reset of rows gave the cache new values
            run["lyapunov"][...] = lyapunov
            batch.cache["lyapunov"] = (batch.state, run["lyapunov"])
        rows = batch.state.shape[0]
        record = np.empty((rows, len(RECORD_ROWS)))  # new each step: the caller keeps views of them
        observation = np.empty((rows, self.codec.dim), dtype=np.float32)
        arguments = run["arguments"]
        at_update, at_record, at_observation = run["slots"]
        arguments[at_update], arguments[at_record], arguments[at_observation] = update, record, observation
        self._run(tuple(arguments), run["step"])
        return record, observation

    def step_single(
        self, batch: batch_state.BatchState, action: int
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:meth:`step` of a batch of one with Python values: the single env's
        ``(observation, reward, terminated, truncated, info)`` (the same compiled loop; the output
        arrays are kept between calls).

        :param action: 0 (hold) or 1 (update), already validated.
        """
        single = self._single
        if single is None or single["key"][0] is not batch or single["state"] is not batch.state:
            single = self._single = self._in_place_run(batch)
        single["update"][0] = action
        if batch.streams is not None:
            self._draws(batch)  # refill the draws' buffers in place where a period's worth is not left
        single["step"](*single["arguments"])
        buffers = single
        values = buffers["record"][0].tolist()
        observation = buffers["observation"][0].copy()
        failed = values[_C["failed"]] != 0.0
        if failed:
            self._keep_in_space(observation[None, :], np.ones(1, dtype=bool))
        info: dict[str, Any] = {"updated": action == 1, "time": values[_C["time"]]}
        if action == 1 and values[_C["lost"]] == 0.0:
            info["inter_event_time"] = values[_C["inter_event_time"]]
        for key in _INFO_KEYS:
            info[key] = values[_C[key]]
        info["stability_violation"] = values[_C["stability_violation"]] != 0.0
        info["failed"] = failed
        info["non_finite"] = values[_C["non_finite"]] != 0.0
        info["state_cost"] = values[_C["state_cost"]]
        info["reward_terms"] = {name: values[j] for name, j in _REWARD}
        if not self.nominal:
            info["lost"] = values[_C["lost"]] != 0.0
            info["state"] = batch.state[0].copy()
            info["disturbance"] = batch.disturbance[0].copy()  # type: ignore[index]
        truncated = not failed and int(batch.steps[0]) >= self.max_steps
        return observation, values[_C["reward"]], failed, truncated, info


__getattr__ = module_getattr(__name__)
