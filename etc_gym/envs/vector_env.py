"""The natively batched update-or-hold environment (a ``gymnasium.vector.VectorEnv``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, TypeGuard

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from etc_gym.checks import positive_integer
from etc_gym.envs.batch import BatchState, validate_actions
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.display import declared_render_modes
from etc_gym.envs.history import EpisodeHistory
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import resolve_plant

if TYPE_CHECKING:
    from etc_gym.envs.rendering import Renderer

__all__ = ["EventTriggeredVectorEnv"]

_STEP_INFO_SKIP_WHEN_ABSENT = "inter_event_time"


class EventTriggeredVectorEnv(VectorEnv):
    """``num_envs`` update-or-hold episodes advanced together by one call of the shared step.

    Every sub-environment is exactly :class:`~etc_gym.envs.etc_env.EventTriggeredEnv`: the same
    :meth:`EventTriggeredCore.step <etc_gym.envs.core.EventTriggeredCore.step>` advances the whole
    batch, so for the same seeds and actions this env and ``gymnasium.vector.SyncVectorEnv`` of
    single envs give the same observations, rewards, terminations, truncations and infos, step for
    step, across autoresets.

    ## Spaces

    ``single_action_space`` is ``Discrete(2)`` (0 hold, 1 update), ``action_space``
    ``MultiDiscrete([2] * num_envs)``; ``single_observation_space`` is the single env's float32
    ``Box`` (layout in :mod:`etc_gym.envs.observation`), ``observation_space`` its batch.

    ## Seeding

    Sub-env ``i`` has its own random stream, used only to draw its initial states.
    ``reset(seed=s)`` seeds it with ``s + i``; ``reset(seed=[s_0, ..., s_{N-1}])`` with ``s_i``
    (``None`` keeps the stream); exactly as ``SyncVectorEnv`` seeds its sub-envs.

    ## Autoreset and info

    ``autoreset_mode`` follows Gymnasium 1.x (``metadata["autoreset_mode"]``):

    * ``NEXT_STEP`` (default): the step after an episode ends returns the new episode's first
      observation, reward 0, ``terminated = truncated = False`` and the reset info for that
      sub-env; its action is ignored.
    * ``SAME_STEP``: an ending episode is reset in the same step; its last observation and info
      are in ``info["final_obs"]`` (object array) and ``info["final_info"]``, masked by
      ``info["_final_obs"]`` and ``info["_final_info"]``; the returned observation and top-level
      info are those of the new episode.
    * ``DISABLED``: no autoreset; restart ended episodes with ``reset(options={"reset_mask": m})``.

    ``info`` is a dict of arrays of length ``num_envs`` with a boolean mask ``info["_key"]`` for
    every key, as ``SyncVectorEnv`` builds it from the single env's info: the step keys of
    :class:`~etc_gym.envs.etc_env.EventTriggeredEnv` (``reward_terms`` a nested dict with its own
    masks; ``inter_event_time`` masked to the sub-envs where an update ended an interval) and, for
    the sub-envs that were just reset, the reset keys ``time``, ``lyapunov``, ``initial_state``.
    Entries whose mask is False are 0; a key no sub-env has is left out.

    ## Rendering

    Sub-env 0 only: with ``render_mode="rgb_array"``, ``render()`` returns a list holding one
    frame, that of sub-env 0 (the single env's frame, see
    :class:`~etc_gym.envs.etc_env.EventTriggeredEnv`); ``"human"`` shows it in a window at every
    step.  Gymnasium's vector ``RecordVideo`` expects one frame per sub-env, so it works here with
    ``num_envs=1``; to record a video use a single env with ``gymnasium.wrappers.RecordVideo``.
    Only sub-env 0's history is recorded, and only when a render mode is set.

    ## Arguments

    ``gymnasium.make_vec("etc_gym:etc_gym/CenterManifoldExample1-v0", num_envs=1024)`` returns this env
    (the ids' ``vector_entry_point``); so does ``EventTriggeredVectorEnv(plant, num_envs=1024,
    max_episode_steps=None, autoreset_mode=AutoresetMode.NEXT_STEP, **env_config)`` with a plant
    name or :class:`~etc_gym.plants.numeric.Plant` and every setting of
    :class:`~etc_gym.envs.config.EnvConfig`.  ``max_episode_steps`` adds a step limit
    (truncation, as Gymnasium's ``TimeLimit``) on top of the horizon.

    :param plant: plant name or :class:`~etc_gym.plants.numeric.Plant`.
    :param num_envs: number of sub-environments.
    :param max_episode_steps: optional limit on the steps of an episode (``None``: the horizon only).
    :param autoreset_mode: an :class:`gymnasium.vector.AutoresetMode` or its value.
    :param render_mode: None, ``"rgb_array"`` or ``"human"`` (sub-env 0, see ## Rendering).
    :param manifold_order: the plant's default order of ``h^a`` (the spec's if None).
    :param render_window: seconds of history in a frame.
    :param kwargs: further :class:`~etc_gym.envs.config.EnvConfig` settings.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 30, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        plant: str | Plant = "example1",
        num_envs: int = 1,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        manifold_order: int | None = None,
        render_window: float = 2.0,
        **kwargs: Any,
    ) -> None:
        self._history: EpisodeHistory | None = None
        self._renderer: Renderer | None = None
        if render_mode is not None:  # matplotlib is imported only by a rendering env
            from etc_gym.envs.rendering import check_render_mode

            check_render_mode(render_mode, self.metadata["render_modes"])
        positive_integer(num_envs, "num_envs")
        if max_episode_steps is not None:
            positive_integer(max_episode_steps, "max_episode_steps", alternatives="None")
        try:
            mode = autoreset_mode if isinstance(autoreset_mode, AutoresetMode) else AutoresetMode(autoreset_mode)
        except ValueError:
            allowed = [m.value for m in AutoresetMode]
            raise InvalidInputError(f"autoreset_mode must be one of {allowed}, got {autoreset_mode!r}") from None
        self.plant = resolve_plant(plant, manifold_order)
        self.core = EventTriggeredCore(self.plant, EnvConfig.from_kwargs(kwargs))
        self.config = self.core.config
        self.codec = self.core.codec
        self.num_envs = int(num_envs)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.autoreset_mode = mode
        self.metadata = {
            **type(self).metadata,
            "autoreset_mode": mode,
            "render_modes": declared_render_modes(render_mode),
        }
        self.render_mode = render_mode
        if render_mode is not None:  # sub-env 0's history
            self._history = EpisodeHistory(self.plant.n, self.dt, window=render_window)
        self.single_action_space = spaces.Discrete(2)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = self.core.observation_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._rng_seeds: list[int | None] = [None] * self.num_envs
        self._batch: BatchState | None = None
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._ones = np.ones(self.num_envs, dtype=bool)

    # -- properties ----------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Check period in seconds."""
        return self.core.dt

    @property
    def horizon(self) -> float:
        """Episode length in seconds."""
        return self.core.horizon

    @property  # type: ignore[override, misc]  # one stream per sub-env, as SyncVectorEnv
    def np_random(self) -> tuple[np.random.Generator, ...]:  # type: ignore[override]
        """The sub-envs' random streams (as ``SyncVectorEnv.np_random``)."""
        return tuple(self._rng(i) for i in range(self.num_envs))

    @property  # type: ignore[override]  # one seed per sub-env, as SyncVectorEnv
    def np_random_seed(self) -> tuple[int | None, ...]:  # type: ignore[override]
        """The seeds of the sub-envs' random streams (as ``SyncVectorEnv.np_random_seed``)."""
        for i in range(self.num_envs):
            self._rng(i)
        return tuple(self._rng_seeds)

    @property
    def state(self) -> np.ndarray:
        """Current plant states ``(num_envs, n)`` (float64 copy)."""
        if self._batch is None:
            raise RuntimeError("call reset() first")
        return np.array(self._batch.state)

    def _rng(self, i: int) -> np.random.Generator:
        rng = self._rngs[i]
        if rng is None:
            rng, self._rng_seeds[i] = seeding.np_random()
            self._rngs[i] = rng
        return rng

    # -- reset -----------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start new episodes (all of them, or those in ``options["reset_mask"]``).

        :param seed: ``None``, an int ``s`` (sub-env ``i`` gets ``s + i``) or one seed per sub-env.
        :param options: the single env's reset options (same for every sub-env), plus
            ``"reset_mask"``: a boolean array of shape ``(num_envs,)`` selecting the sub-envs to reset.
        :raises ValueError: for a seed list of the wrong length or a bad ``reset_mask``.
        """
        n_envs = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * n_envs
        elif _is_seed_int(seed):
            seeds = [int(seed) + i for i in range(n_envs)]
        elif isinstance(seed, (list, tuple)):
            seeds = list(seed)
            if len(seeds) != n_envs:
                raise InvalidInputError(
                    f"seed must be None, an int or a list of {n_envs} seeds, got {len(seeds)} seeds"
                )
            bad = [s for s in seeds if s is not None and not _is_seed_int(s)]
            if bad:
                raise InvalidTypeError(f"each seed in the list must be None or a non-negative int, got {bad[0]!r}")
        else:
            raise InvalidTypeError(
                f"seed must be None, a non-negative int or a list of {n_envs} such ints or None, got {seed!r}"
            )
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = self._ones
        else:
            if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (n_envs,):
                raise InvalidInputError(
                    f"options['reset_mask'] must be a bool numpy array of shape ({n_envs},), got {mask!r}"
                )
            if not mask.any():
                raise InvalidInputError("options['reset_mask'] must select at least one sub-env")
            if self._batch is None and not mask.all():
                raise InvalidInputError("the first reset must reset every sub-env (no reset_mask, or an all-True one)")
        index = np.flatnonzero(mask)
        for i in index:
            seed_i = seeds[i]
            if seed_i is not None:
                self._rngs[i], self._rng_seeds[i] = seeding.np_random(int(seed_i))
        x0 = self._draw_initial_states(index, options)
        rngs = [self._rng(int(i)) for i in index]
        if self._batch is None or index.size == n_envs:
            self._batch = self.core.initial_batch(x0, rngs)
        else:
            self.core.reset_episodes(self._batch, index, x0, rngs)
        self._needs_reset = self._needs_reset & ~mask
        obs = self.core.observe(self._batch)
        info = self._reset_info(index, x0)
        if self._history is not None and mask[0]:
            self._record_reset()
        return obs, info

    def _draw_initial_states(self, index: np.ndarray, options: dict[str, Any] | None = None) -> np.ndarray:
        """One initial state per sub-env in ``index``, from each one's own stream (as the single env)."""
        sample = self.core.sample_initial_state
        return np.array([sample(self._rng(int(i)), options) for i in index], dtype=float).reshape(
            len(index), self.plant.n
        )

    def _reset_info(self, index: np.ndarray, x0: np.ndarray) -> dict[str, Any]:
        """The single env's reset info of the sub-envs ``index``, batched with masks."""
        n_envs = self.num_envs
        mask = np.zeros(n_envs, dtype=bool)
        mask[index] = True
        lyapunov = np.zeros(n_envs)
        lyapunov[index] = self.plant.lyapunov(x0)
        initial_state = np.zeros((n_envs, self.plant.n))
        initial_state[index] = x0
        return {
            "time": np.zeros(n_envs),
            "_time": mask,
            "lyapunov": lyapunov,
            "_lyapunov": mask.copy(),
            "initial_state": initial_state,
            "_initial_state": mask.copy(),
        }

    # -- step --------------------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Advance every sub-env by one check period (see the class docstring for autoreset).

        :param actions: ``(num_envs,)`` array of 0 (hold) and 1 (update).
        :raises ValueError: for actions of the wrong shape or values other than 0 and 1.
        :raises RuntimeError: before ``reset``, or (``DISABLED`` mode) when stepping an ended episode.
        """
        result = self._step(actions)
        if self._history is not None:
            self._record_step(result[4])
        return result

    def _step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        batch = self._batch
        if batch is None:
            raise RuntimeError("call reset() before step()")
        n_envs = self.num_envs
        mode = self.autoreset_mode
        pending = self._needs_reset
        any_pending = bool(pending.any())
        if any_pending and mode is AutoresetMode.DISABLED:
            raise RuntimeError(
                f"sub-env(s) {np.flatnonzero(pending).tolist()} ended; with autoreset_mode DISABLED restart them "
                "with reset(options={'reset_mask': mask}) before stepping"
            )
        if any_pending:
            # NEXT_STEP: these sub-envs are reset instead of stepped; their action is not used.
            actions = np.where(pending, 0, validate_actions(actions, n_envs))
        out = self.core.step(batch, actions, in_place=True)  # the batch is private: no array of it is kept
        obs, reward, terminated, truncated = out.observation, out.reward, out.terminated, out.truncated
        if self.max_episode_steps is not None:
            truncated = truncated | (batch.steps >= self.max_episode_steps)
        done = terminated | truncated
        if not any_pending and (mode is not AutoresetMode.SAME_STEP or not done.any()):
            info = _batched_step_info(out.info, None)
            self._needs_reset = done
            return obs, reward, terminated, truncated, info

        if mode is AutoresetMode.NEXT_STEP:
            reset_rows = pending
            info = _batched_step_info(out.info, ~reset_rows)
            reward = np.where(reset_rows, 0.0, reward)
            terminated = terminated & ~reset_rows
            truncated = truncated & ~reset_rows
            self._needs_reset = terminated | truncated
        elif mode is AutoresetMode.SAME_STEP:
            reset_rows = done
            info = _batched_step_info(out.info, ~reset_rows)
            final_obs = np.full(n_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = obs[i].copy()
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            info["final_info"] = _batched_step_info(out.info, done)
            info["_final_info"] = done.copy()
            self._needs_reset = np.zeros(n_envs, dtype=bool)
        else:  # DISABLED with no pending reset
            info = _batched_step_info(out.info, None)
            self._needs_reset = done
            return obs, reward, terminated, truncated, info

        index = np.flatnonzero(reset_rows)
        x0 = self._draw_initial_states(index)
        self.core.reset_episodes(batch, index, x0, [self._rng(int(i)) for i in index])
        obs = obs.copy()
        obs[index] = self.core.observe(_rows(batch, index))
        _merge(info, self._reset_info(index, x0))
        return obs, reward, terminated, truncated, info

    # -- rendering (sub-env 0) ---------------------------------------------------------------------
    def _record_reset(self) -> None:
        assert self._history is not None and self._batch is not None
        x0 = self._batch.state[0]
        self._history.clear()  # t_0 is an event
        self._history.append(0.0, x0, 0.0, float(self.core.threshold(x0[None, :])[0]), True)
        if self.render_mode == "human":
            self.render()

    def _record_step(self, info: dict[str, Any]) -> None:
        assert self._history is not None and self._batch is not None
        if self._batch.steps[0] == 0:  # sub-env 0 was just reset (autoreset)
            self._record_reset()
            return
        self._history.append(
            float(info["time"][0]),
            self._batch.state[0],
            float(info["error_v_norm"][0]),
            float(info["threshold"][0]),
            bool(info["updated"][0]),
        )
        if self.render_mode == "human":
            self.render()

    def render(self) -> list[np.ndarray] | None:  # type: ignore[override]
        """``[frame of sub-env 0]`` (``rgb_array``), or draw it in a window (``human``); see ## Rendering."""
        from etc_gym.envs.rendering import Renderer, warn_no_render_mode

        if self.render_mode is None or self._history is None:
            warn_no_render_mode(self.spec.id if self.spec is not None else None, "make_vec")
            return None
        if len(self._history) == 0:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = Renderer.for_plant(
                self.plant, self.dt, self.spec.id if self.spec is not None else None, self.metadata["render_fps"]
            )
        if self.render_mode == "rgb_array":
            return [self._renderer.render_rgb(self._history)]
        self._renderer.render_human(self._history)
        return None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # a matplotlib figure: made again on the next render()
        return state

    def close_extras(self, **kwargs: Any) -> None:
        """Close the render window, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _rows(batch: BatchState, index: np.ndarray) -> BatchState:
    """The episodes ``index`` of ``batch`` as a batch of their own (copies of its row fields)."""
    return BatchState(**{name: getattr(batch, name)[index] for name in batch.row_fields()})


def _batched_step_info(info: dict[str, Any], present: np.ndarray | None) -> dict[str, Any]:
    """The core's info in Gymnasium's batched convention, for the sub-envs where ``present``.

    ``present=None`` means every sub-env.  As ``SyncVectorEnv`` builds it from the single env:
    every key has a mask ``_key``; ``inter_event_time`` exists only where an update ended an
    interval; masked-out entries are 0; a key no sub-env has is left out.
    """
    updated = info["updated"]
    if present is not None and not present.any():
        return {}
    terms = info["reward_terms"]
    # One block for every mask (rows are independent arrays to the user).
    masks = np.ones((len(info) + len(terms), updated.shape[0]), dtype=bool)
    if present is not None:
        masks &= present
    rows = iter(masks)

    def masked(value: np.ndarray, mask: np.ndarray) -> np.ndarray:
        where = mask.reshape(mask.shape + (1,) * (np.ndim(value) - 1))
        return np.where(where, value, np.zeros((), dtype=value.dtype))

    out: dict[str, Any] = {}
    for key, value in info.items():
        if key == "reward_terms":
            out[key] = {}
            for term, term_value in terms.items():
                mask = next(rows)
                out[key][term] = term_value if present is None else masked(term_value, mask)
                out[key]["_" + term] = mask
            out["_" + key] = next(rows)
            continue
        mask = next(rows)
        if key == _STEP_INFO_SKIP_WHEN_ABSENT:  # an update lost under a scenario ends no interval
            if present is None:  # (the mask is all True)
                np.logical_and(updated, np.isfinite(value), out=mask)
            else:
                mask &= updated & np.isfinite(value)
            if not mask.any():
                continue
            value = np.where(mask, value, 0.0)
        elif present is not None:
            value = masked(value, mask)
        out[key], out["_" + key] = value, mask
    return out


def _merge(info: dict[str, Any], extra: dict[str, Any]) -> None:
    """Add the masked entries of ``extra`` to ``info`` in place (keys in both are combined by mask)."""
    for key, value in extra.items():
        if key.startswith("_"):
            continue
        mask = extra["_" + key]
        if key in info:
            own_mask = info["_" + key]
            where = mask.reshape(mask.shape + (1,) * (np.ndim(value) - 1))
            info[key] = np.where(where, value, info[key])
            info["_" + key] = own_mask | mask
        else:
            info[key] = value
            info["_" + key] = mask


def _is_seed_int(seed: object) -> TypeGuard[int | np.integer]:
    """True for a non-negative Python or numpy integer (not a bool): what ``np_random`` accepts."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        return False
    if seed < 0:
        raise InvalidInputError(f"a seed must be a non-negative int, got {seed}")
    return True
