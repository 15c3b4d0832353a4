"""The event-level view of a plant: one decision per update (a semi-MDP), behind the shield.

In the per-check environments (:mod:`etc_gym.envs`) an agent decides at every check instant, thousands
of times per episode, and the credit for "update now so that the next hold lasts 5 s" is spread
over thousands of steps.  Here it acts once per update: after each update the action chooses how
many check periods to hold (``Discrete(K)`` over :attr:`EventLevelVectorEnv.holds`, log-spaced
multiples of the check period).  The environment then holds that long, behind the shield of
:mod:`etc_gym.baselines.certified` (``shield_rho=0.0``; ``None``: no shield): where holding would
let ``V`` grow over the next check period the shield updates early, which ends the hold and hands
the next choice back.  The reward is the per-check environment's reward summed over the hold.

The shield's test is the step's own (:func:`etc_gym.envs.step.hold_test`, judged on the state
as the observation shows it, as :class:`~etc_gym.baselines.shield.Shield` judges it at run time);
the holds run in one compiled loop over the step (:func:`etc_gym.envs.loops.event_rows`).

* :class:`EventLevelVectorEnv`: ``num_envs`` such episodes (a native ``gymnasium.vector.VectorEnv``);
* :class:`EventLevelEnv`: one (a ``gymnasium.Env``); ids ``etc_gym/<Plant>-Events-v0``.

Rows of a vector env run until each reaches its next decision, so one vector step costs the
longest hold of the batch.

Observation: the per-check observation at the update instant (the state, the error and the time
since the previous update, the log features; :mod:`etc_gym.envs.observation`), so a trained
event-level trigger acts on per-check observations at run time
(:class:`etc_gym.agents.EventLevelTrigger`, a :class:`~etc_gym.baselines.planner.HoldTrigger`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from etc_gym.checks import integer, positive_integer, positive_number
from etc_gym.envs.batch import BatchState
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.display import ALL_RENDER_MODES, declared_render_modes
from etc_gym.envs.event_frames import RENDER_FPS, EventFrames
from etc_gym.envs.event_grid import HOLD_GRIDS, HOLD_MODES, action_grid
from etc_gym.envs.event_inputs import decision_inputs, refine_holds
from etc_gym.envs.history import EpisodeHistory
from etc_gym.envs.rollouts import CertifiedModel, check_rho
from etc_gym.envs.step import REWARD_TERMS
from etc_gym.errors import InvalidInputError
from etc_gym.moved import module_getattr
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import resolve_plant

__all__ = ["EventLevelEnv", "EventLevelVectorEnv"]

__getattr__ = module_getattr(__name__)  # the grid's, inputs' and frames' names that moved (etc_gym.moved.MOVED)

_EPISODE_FIELDS = ("state", "held_state", "held_input", "time", "last_event_time", "steps")
"""The fields of a nominal batch the event loop advances."""


class EventLevelVectorEnv(VectorEnv):
    """``num_envs`` event-level episodes of one plant (see the module docstring).

    ## Spaces

    ``single_action_space`` ``Discrete(K)``: action ``a`` holds ``holds[a]`` check periods
    (``hold_mode="steps"``), or the fraction ``fractions[a]`` of the *certified hold*, the longest
    hold after this update that keeps the certificate on the nominal model (``"fraction"``:
    the greedy certified rule's hold, computed from the observed state; ``fractions[-1] = 1``
    is greedy, smaller fractions update earlier); ``single_observation_space``: the per-check
    env's observation space.

    ## Rewards and info

    The per-check reward summed over the hold (the update at its start, the state cost, a failure,
    the error cost); ``info["reward_terms"]`` each term summed, ``info["hold"]`` the check
    periods held, ``info["forced"]`` whether the shield ended the hold early, ``info["time"]``.

    ## Episode end

    As the per-check env: terminated when the state leaves the domain, truncated at the horizon
    (a hold is cut there).  Autoreset ``NEXT_STEP`` (Gymnasium's default): the step after an end
    returns the new episode's first observation with reward 0; its action is ignored.
    ``SAME_STEP``: an ending episode restarts in the same step, its last observation in
    ``info["final_obs"]`` (masked by ``info["_final_obs"]``).

    ## Seeding

    Sub-env ``i`` draws its initial states from its own stream, seeded with ``seed + i`` (as
    ``SyncVectorEnv`` of :class:`EventLevelEnv`).

    ## Action masks

    :meth:`action_masks` returns ``(num_envs, K)`` booleans: True for the actions whose hold the
    shield would leave whole from the current state, False for those it would cut short (the
    mask sb3-contrib's ``MaskablePPO`` reads).  It is the shield's own test: the event loop
    (:func:`etc_gym.envs.loops.event_rows`, the step of :mod:`etc_gym.envs.step` with
    :func:`~etc_gym.envs.step.hold_test` on the observed state) run on a copy of each episode for
    the longest hold its actions stand for; where the shield would cut that hold after ``c``
    check periods, the holds longer than ``c`` are masked.  The model is the nominal one, which is
    the one this environment simulates, so a masked action's hold is exactly one the next step
    would cut (``info["forced"]``), and an allowed one's is held in full (or until the episode
    ends: holds past the horizon are allowed).  Without a shield (``shield_rho=None``) every
    action is allowed; where every hold would be cut (possible with ``hold_mode="fraction"``) the
    shortest stays allowed, so a mask never forbids every action.  The masks of a decision are
    computed once, on the first call (one hold of simulation).

    ## Rendering

    ``render_mode="rgb_array"`` or ``"human"`` (sub-env 0, as
    :class:`~etc_gym.envs.vector_env.EventTriggeredVectorEnv`): **one frame per decision**.  After a
    step the frame shows the last ``render_window`` seconds up to the current decision instant,
    sampled at every check instant: the per-check environment's frame
    (:class:`~etc_gym.envs.rendering.Renderer`: the states, ``|e_v|`` against the paper's
    threshold, the update instants as ticks, the plant's drawing), in which the hold just taken
    runs from the last tick to the right edge.  ``render()`` returns a list of one
    ``(H, W, 3)`` uint8 frame (Gymnasium's vector convention; :class:`EventLevelEnv` returns the
    frame); ``"human"`` draws it at every ``reset`` and ``step``.  ``render_window=None`` (the
    default) fits the window to the episode: the first of 2, 5, 10, 20, 50, ... s that holds its
    longest hold so far (:func:`frame_window`), so the hold just taken is always whole in the
    frame and the time scale changes only when a longer hold comes.  Only the holds
    (their start and length) are recorded; their check instants are recomputed when a frame is
    drawn, with the model's rollout of the step (:meth:`~etc_gym.envs.rollouts.CertifiedModel.states_at`,
    the states of the nominal step, bit for bit), so a render mode costs nothing until
    ``render()`` is called.  ``metadata["render_fps"]`` is :data:`RENDER_FPS`.

    ## Arguments

    ``EventLevelVectorEnv(plant, num_envs=16, holds=None, hold_count=None, max_hold=None,
    hold_mode="steps", fractions=None, shield_rho=0.0, autoreset_mode=NEXT_STEP, render_mode=None,
    render_window=None, **env_config)``:
    ``holds`` the hold lengths in check periods (else ``hold_count``, default 24, log-spaced from
    one check period to ``max_hold`` seconds, default half the horizon); ``fractions``
    (``hold_mode="fraction"``) the fractions of the certified hold (else ``hold_count``, default 16,
    log-spaced from 0.02 to 1), the certified hold searched over at most ``max_hold`` seconds
    (a ``max_hold`` past the horizon means the whole episode: a hold ends with it); at most
    :data:`MAX_HOLD_CHOICES` holds or fractions; ``render_mode`` None, ``"rgb_array"`` or
    ``"human"`` and ``render_window`` seconds (at most
    :data:`~etc_gym.envs.history.MAX_HISTORY_STEPS` check periods; see ## Rendering); every
    :class:`~etc_gym.envs.config.EnvConfig` setting (nominal scenarios only).

    :raises ValueError: bad holds (or more than :data:`MAX_HOLD_CHOICES`), ``shield_rho`` outside
        ``[0, 1)``, a ``render_window`` past its limit, or a scenario.
    :raises TypeError: an unknown keyword (:class:`~etc_gym.errors.UnknownKeywordError`, also a
        ``ValueError``), as Gymnasium's ``make`` and SB3's ``make_vec_env`` expect.
    :raises AssertionError: an unknown render mode (the message of Gymnasium's environment checker).
    """

    metadata = {
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": list(ALL_RENDER_MODES),
        "render_fps": RENDER_FPS,
    }

    def __init__(
        self,
        plant: str | Plant = "example1",
        num_envs: int = 16,
        *,
        holds: Any = None,
        hold_count: int | None = None,
        max_hold: float | None = None,
        hold_mode: str = "steps",
        fractions: Any = None,
        offsets: Any = None,
        hold_grid: str = "log",
        refine: int = 0,
        lookahead: bool = False,
        certified_feature: bool = False,
        shield_rho: float | None = 0.0,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        render_window: float | None = None,
        **kwargs: Any,
    ) -> None:
        if render_mode is not None:  # matplotlib is imported only by a rendering env
            from etc_gym.envs.rendering import check_render_mode

            check_render_mode(render_mode, ALL_RENDER_MODES)
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise InvalidInputError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {autoreset_mode!r}")
        self.autoreset_mode = mode
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "autoreset_mode": mode, "render_modes": declared_render_modes(render_mode)}
        positive_integer(num_envs, "num_envs")
        self.plant = resolve_plant(plant)
        self.core = EventTriggeredCore(self.plant, EnvConfig.from_kwargs(dict(kwargs)))
        if not self.core.nominal:
            raise InvalidInputError("the event-level environment simulates the nominal model only (no scenario)")
        self.config = self.core.config
        self.max_steps = self.core.max_steps
        if hold_mode not in HOLD_MODES:
            raise InvalidInputError(f"hold_mode must be one of {HOLD_MODES}, got {hold_mode!r}")
        self.hold_mode = hold_mode
        seconds = 0.5 * self.core.horizon if max_hold is None else max_hold
        seconds = positive_number(seconds, "max_hold [s]")
        self.longest_hold = min(self.max_steps, max(1, int(round(seconds / self.core.dt))))
        """The longest hold in check periods (``max_hold``)."""
        self.lookahead = bool(lookahead)
        if self.lookahead and hold_mode != "fraction":
            raise InvalidInputError("lookahead needs hold_mode='fraction'")
        if not isinstance(certified_feature, (bool, np.bool_)):
            raise InvalidInputError(f"certified_feature must be True or False, got {certified_feature!r}")
        self.certified_feature = bool(certified_feature)
        if hold_grid not in HOLD_GRIDS:
            raise InvalidInputError(f"hold_grid must be one of {HOLD_GRIDS}, got {hold_grid!r}")
        self.hold_grid = hold_grid
        self.holds, self.fractions, self.offsets = action_grid(
            hold_mode, self.longest_hold, self.max_steps, holds, hold_count, fractions, offsets, hold_grid
        )
        count = self.holds.size
        self.refine = integer(refine, "refine (check periods)", minimum=0, maximum=self.longest_hold)
        """Check periods around the chosen hold searched for the longest reach (0: none; :func:`refine_holds`)."""
        self.shield_rho = None if shield_rho is None else check_rho(shield_rho)
        self.num_envs = int(num_envs)
        self.single_action_space = spaces.Discrete(count)
        self.single_observation_space = self.core.observation_space
        # the per-check observation, then log10 of the certified hold (certified_feature) and of the
        # next certified hold per action (lookahead)
        extra = int(self.certified_feature) + (count if self.lookahead else 0)
        if extra:
            base = self.core.observation_space
            self.single_observation_space = spaces.Box(
                low=np.concatenate([base.low, np.zeros(extra, dtype=np.float32)]),
                high=np.concatenate([base.high, np.full(extra, np.log10(self.longest_hold), dtype=np.float32)]),
                dtype=np.float32,
            )
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._settings = self.config.step_settings(self.plant, rho=self.shield_rho or 0.0)
        """The step's settings, with the shield's ``rho``."""
        self.model = CertifiedModel(self.plant, self.config)
        """The nominal model the holds (``"fraction"``) are computed with."""
        self._rngs = [np.random.default_rng() for _ in range(self.num_envs)]
        self._batch: BatchState | None = None
        self._obs = np.zeros((self.num_envs, self.core.codec.dim), dtype=np.float32)
        self._seen = np.zeros((self.num_envs, self.single_observation_space.shape[0]), dtype=np.float32)
        self._holds = np.ones((self.num_envs, count), dtype=np.int64)
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._masks: np.ndarray | None = None
        """The action masks of the current decision (computed on the first :meth:`action_masks`)."""
        self._frames = EventFrames(self.plant, self.config, self.model, self.core.dt, render_window)
        """Sub-env 0's holds of this episode, with a render mode, and the frames drawn from them."""
        self.render_window = self._frames.window
        """Seconds of history in a frame (None: fitted to the holds, ## Rendering)."""
        self.render_title: str | None = None
        """The title of a frame (None: the id of ``gymnasium.make_vec``, if any)."""

    # -- reset ------------------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, (int, np.integer)) else list(seed)
            if len(seeds) != self.num_envs:
                raise InvalidInputError(f"reset(seed=...) takes one seed or {self.num_envs}, got {len(seeds)}")
            for i, s in enumerate(seeds):
                if s is not None:
                    self._rngs[i], _ = seeding.np_random(int(s))
        x0 = np.array([self.core.sample_initial_state(rng, options) for rng in self._rngs])
        self._batch = self.core.initial_batch(x0)
        self._obs = self.core.observe(self._batch)
        self._decide(np.arange(self.num_envs))
        self._ended[:] = False
        self._frames.clear()
        if self.render_mode == "human":
            self.render()
        info = {"time": np.zeros(self.num_envs), "_time": np.ones(self.num_envs, dtype=bool)}
        return self._seen.copy(), info

    @property
    def decision_observations(self) -> np.ndarray:
        """The per-check observation at each row's current decision (its update instant): what a
        per-check trigger (an expert planner) sees there, ``(num_envs, d)``."""
        return self._obs.copy()

    @property
    def decision_holds(self) -> np.ndarray:
        """The hold in check periods each action stands for at each row's current decision, ``(num_envs, K)``."""
        return self._holds.copy()

    def _decide(self, rows: np.ndarray) -> None:
        """The agent's observations and the holds of its actions at the update instants of ``rows``."""
        self._masks = None
        if rows.size:
            self._seen[rows], self._holds[rows] = decision_inputs(self, self._obs[rows])

    # -- step -------------------------------------------------------------------------------------
    def step(self, actions: Any):
        if self._batch is None:
            raise RuntimeError("call reset() before step()")
        actions = self._actions(actions)
        batch = self._batch
        rows = np.flatnonzero(~self._ended)
        restart = np.flatnonzero(self._ended)
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        hold = np.zeros(self.num_envs, dtype=np.int64)
        forced = np.zeros(self.num_envs, dtype=bool)
        terms = np.zeros((self.num_envs, len(REWARD_TERMS)))
        drawn = self.render_mode is not None and not self._ended[0]
        start = (float(batch.time[0]), batch.state[0].copy()) if drawn else None
        if rows.size:
            holds = self._holds[rows, actions[rows]]
            if self.refine:
                holds = refine_holds(self, self._obs[rows], holds)
            sums, taken, forced_rows, ended = self._hold(rows, holds)
            rewards[rows], terms[rows] = sums[:, 0], sums[:, 1:]
            hold[rows], forced[rows] = taken, forced_rows
            terminated[rows], truncated[rows] = ended == 1, ended == 2
        if start is not None:
            self._frames.record(*start, int(hold[0]))
        if restart.size:  # NEXT_STEP autoreset: the new episode's first observation
            self._restart(restart)
        self._obs = self.core.observe(batch)
        done = terminated | truncated
        if np.count_nonzero(terminated):  # as the per-check env: a failed row's observation kept in the space
            space = self.core.observation_space
            np.clip(np.nan_to_num(self._obs, nan=0.0), space.low, space.high, out=self._obs)
        live = np.ones(self.num_envs, dtype=bool)
        live[restart] = False
        self._decide(np.arange(self.num_envs))
        extra: dict[str, Any] = {}
        if self.autoreset_mode is AutoresetMode.SAME_STEP:
            ended = np.flatnonzero(done)
            final_obs = np.empty(self.num_envs, dtype=object)
            for i in ended.tolist():
                final_obs[i] = self._seen[i].copy()
            extra = {"final_obs": final_obs, "_final_obs": done.copy()}
            if ended.size:
                self._restart(ended)
                self._obs = self.core.observe(batch)
                self._decide(ended)
            self._ended = np.zeros(self.num_envs, dtype=bool)
        else:
            self._ended = done
        if self.render_mode == "human":
            self.render()
        info = {
            "hold": hold,
            "_hold": live,
            "forced": forced,
            "_forced": live,
            "time": batch.time.copy(),
            "_time": np.ones(self.num_envs, dtype=bool),
            "reward_terms": {name: terms[:, j] for j, name in enumerate(REWARD_TERMS)},
            "_reward_terms": live,
            **extra,
        }
        return self._seen.copy(), rewards, terminated, truncated, info

    def _restart(self, rows: np.ndarray) -> None:
        """New episodes in ``rows`` (each from its own stream)."""
        assert self._batch is not None
        if rows.size and rows[0] == 0:
            self._frames.clear()
        x0 = np.array([self.core.sample_initial_state(self._rngs[i], None) for i in rows.tolist()])
        self.core.reset_episodes(self._batch, rows, x0)

    def _actions(self, actions: Any) -> np.ndarray:
        arr = np.asarray(actions)
        if arr.shape == () and self.num_envs == 1:
            arr = arr.reshape(1)
        k = int(self.single_action_space.n)  # type: ignore[attr-defined]
        if (
            arr.shape != (self.num_envs,)
            or arr.dtype.kind not in "iub"
            or np.any(arr.astype(np.int64) < 0)
            or np.any(arr.astype(np.int64) >= k)
        ):
            raise InvalidInputError(
                f"actions must be {self.num_envs} integers in [0, {k}) (indices of the holds), got {actions!r}"
            )
        return arr.astype(np.int64)

    def _hold(self, rows: np.ndarray, holds: np.ndarray) -> tuple[np.ndarray, ...]:
        """Update rows ``rows`` of the batch now and hold each for ``holds`` check periods (see the
        class docstring); the batch's rows are advanced in place.  Returns the summed reward and
        terms ``(k, 1 + len(REWARD_TERMS))``, the periods taken, whether the shield ended the hold, and how the episode
        ended (0 on, 1 terminated, 2 truncated)."""
        batch = self._batch
        assert batch is not None
        arrays, *out = self._event_loop(rows, holds, self.shield_rho is not None)
        for name, value in zip(_EPISODE_FIELDS, arrays):
            getattr(batch, name)[rows] = value
        batch.cache.clear()
        return tuple(out)

    def _event_loop(self, rows: np.ndarray, holds: np.ndarray, shielded: bool) -> tuple[Any, ...]:
        """The event loop (:func:`etc_gym.envs.loops.event_rows`) on copies of the batch's rows
        ``rows`` (indices), each held ``holds`` check periods: the advanced copies of
        :data:`_EPISODE_FIELDS`, then the sums, periods taken, forced and ended (as :meth:`_hold`)."""
        assert self._batch is not None
        k = rows.size
        arrays = [np.ascontiguousarray(getattr(self._batch, name)[rows]) for name in _EPISODE_FIELDS]  # copies
        taken, forced, ended = np.empty(k, dtype=np.int64), np.empty(k, dtype=bool), np.empty(k, dtype=np.int64)
        sums = np.empty((k, 1 + len(REWARD_TERMS)))
        self.core.loops.event_rows(
            *arrays, np.ascontiguousarray(holds, dtype=np.int64), shielded, self._settings, taken, forced, ended, sums
        )
        return arrays, sums, taken, forced, ended

    # -- action masks -----------------------------------------------------------------------------
    def action_masks(self) -> np.ndarray:
        """``(num_envs, K)`` booleans: True where the action's hold would not be cut short by the
        shield from the current state (see ## Action masks); a new array on every call.

        :raises RuntimeError: before ``reset()``.
        """
        if self._batch is None:
            raise RuntimeError("call reset() before action_masks()")
        if self._masks is None:
            self._masks = self._shield_masks()
        return self._masks.copy()

    def _shield_masks(self) -> np.ndarray:
        """The masks of the current decision: the event loop on a copy of every live row, for the
        longest hold of its actions, behind the shield; the holds past its cut are masked."""
        batch = self._batch
        assert batch is not None
        masks = np.ones(self._holds.shape, dtype=bool)
        rows = np.flatnonzero(~self._ended)  # an ended row's next action is ignored: all allowed
        if self.shield_rho is None or rows.size == 0:
            return masks
        _, _, taken, forced, _ = self._event_loop(rows, self._holds[rows].max(axis=1), True)
        cut = np.where(forced, taken, np.iinfo(np.int64).max)
        allowed = self._holds[rows] <= cut[:, None]
        allowed[:, 0] |= ~allowed.any(axis=1)  # never forbid every action: the shortest hold stays
        masks[rows] = allowed
        return masks

    # -- rendering (sub-env 0) --------------------------------------------------------------------
    def render(self) -> list[np.ndarray] | None:  # type: ignore[override]
        """Sub-env 0's frame as a list of one (``rgb_array``), or draw it in a window (``human``);
        see ## Rendering."""
        from etc_gym.envs.rendering import warn_no_render_mode

        env_id = self.render_title or (self.spec.id if self.spec is not None else None)
        if self.render_mode is None:
            warn_no_render_mode(env_id, "make_vec")
            return None
        if self._batch is None:
            raise RuntimeError("call reset() before render()")
        return self._frames.draw(self.render_mode, self.render_history(), env_id, self.metadata["render_fps"])

    def render_history(self) -> EpisodeHistory:
        """Sub-env 0's last ``render_window`` seconds at every check instant, as a frame draws them:
        each recorded hold's states (the update's check instant flagged, as an update tick), from
        the model's rollout of the step with the update's input held, then the current state
        (:meth:`~etc_gym.envs.event_frames.EventFrames.history`).

        :raises RuntimeError: without a render mode or before ``reset()``.
        """
        if self.render_mode is None or self._batch is None:
            raise RuntimeError("render_history() needs a render mode and reset()")
        batch = self._batch
        return self._frames.history(batch.time[:1], batch.state[0], batch.held_state[0])

    def close(self, **kwargs: Any) -> None:
        """Close the render window, if any."""
        self._frames.close()
        super().close(**kwargs)


class EventLevelEnv(gym.Env):
    """One event-level episode (a ``gymnasium.Env``): :class:`EventLevelVectorEnv` with one row.

    ``gymnasium.make("etc_gym/CenterManifoldExample1-Events-v0")``; arguments, spaces, rewards,
    episode end, action masks and rendering as :class:`EventLevelVectorEnv`.  ``step(a)`` updates
    now and holds ``holds[a]`` check periods (fewer where the shield updates early or the episode
    ends); the returned observation is the per-check observation at the next update.

    ## Info

    ``reset``: ``time`` (0.0), ``initial_state`` (the state ``x(0)``, float64) and ``lyapunov``
    (``V(x(0))``).  ``step``: ``hold`` (check periods held, an int), ``forced`` (True where the
    shield ended the hold early), ``time`` (seconds, at the next decision) and ``reward_terms``
    (each term of the per-check reward, ``update``, ``state``, ``failure``, ``error``, summed over
    the hold).

    ## Action masks and rendering

    :meth:`action_masks` is row 0 of :meth:`EventLevelVectorEnv.action_masks` (``(K,)``
    booleans, for sb3-contrib's ``MaskablePPO``).  ``render_mode="rgb_array"``: ``render()``
    returns one ``(H, W, 3)`` uint8 frame per decision, showing the hold just taken at every check
    instant (``gymnasium.wrappers.RecordVideo`` records one frame at ``reset`` and one per step,
    at ``metadata["render_fps"]`` = :data:`RENDER_FPS`); ``"human"`` shows it in a window.

    ## Version History

    * v0: initial release; ``render_mode``, ``render_fps`` and ``action_masks()`` added later
      (the dynamics are unchanged).
    """

    metadata = {"render_modes": list(ALL_RENDER_MODES), "render_fps": RENDER_FPS}

    def __init__(
        self,
        plant: str | Plant = "example1",
        *,
        render_mode: str | None = None,
        render_window: float | None = None,
        **kwargs: Any,
    ) -> None:
        self.vector = EventLevelVectorEnv(
            plant, num_envs=1, render_mode=render_mode, render_window=render_window, **kwargs
        )
        self.plant = self.vector.plant
        self.holds = self.vector.holds
        self.action_space = self.vector.single_action_space
        self.observation_space = self.vector.single_observation_space
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_modes": declared_render_modes(render_mode)}
        self._ended: str | None = None
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.vector._rngs[0] = self.np_random
        self.vector.render_title = self.spec.id if self.spec is not None else None
        obs, _ = self.vector.reset(options=options)
        self._ended, self._started = None, True
        batch = self.vector._batch
        assert batch is not None
        x0 = batch.state[0].copy()
        return obs[0], {"time": 0.0, "initial_state": x0, "lyapunov": float(self.plant.lyapunov(x0[None, :])[0])}

    def step(self, action: Any):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._ended is not None:
            raise RuntimeError(f"the episode has ended (step returned {self._ended}=True): call reset() before step()")
        if isinstance(action, (bool, np.bool_)) or not self.action_space.contains(action):
            k = len(self.holds)
            raise InvalidInputError(f"action must be an integer in [0, {k}) (an index into holds), got {action!r}")
        obs, rewards, terminated, truncated, info = self.vector.step(np.array([int(action)]))
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if term or trunc:
            self._ended = "terminated" if term else "truncated"
        one = {
            "hold": int(info["hold"][0]),
            "forced": bool(info["forced"][0]),
            "time": float(info["time"][0]),
            "reward_terms": {name: float(v[0]) for name, v in info["reward_terms"].items()},
        }
        return obs[0], float(rewards[0]), term, trunc, one

    @property
    def state(self) -> np.ndarray:
        """Current plant state ``x`` (float64 copy)."""
        if self.vector._batch is None:
            raise RuntimeError("call reset() first")
        return self.vector._batch.state[0].copy()

    def action_masks(self) -> np.ndarray:
        """``(K,)`` booleans: True where the action's hold would not be cut short by the shield
        from the current state (:meth:`EventLevelVectorEnv.action_masks`).

        :raises RuntimeError: before ``reset()``.
        """
        if not self._started:
            raise RuntimeError("call reset() before action_masks()")
        return self.vector.action_masks()[0]

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """The frame of the current decision (``rgb_array``), or draw it in a window (``human``)."""
        if self.render_mode is None:
            from etc_gym.envs.rendering import warn_no_render_mode

            warn_no_render_mode(self.spec.id if self.spec is not None else None, "make")
            return None
        if not self._started:
            raise RuntimeError("call reset() before render()")
        frames = self.vector.render()
        return None if frames is None else frames[0]

    def close(self) -> None:
        """Close the render window, if any."""
        self.vector.close()
        super().close()
