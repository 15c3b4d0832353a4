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

import itertools
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from etc_gym.checks import integer, positive_integer, positive_number, real_number, short_repr
from etc_gym.envs.batch import BatchState
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.display import ALL_RENDER_MODES, declared_render_modes
from etc_gym.envs.history import MAX_HISTORY_STEPS, EpisodeHistory
from etc_gym.envs.rollouts import CertifiedModel, certified_hold_limits, check_rho, following_holds
from etc_gym.envs.step import REWARD_TERMS
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import resolve_plant

if TYPE_CHECKING:
    from etc_gym.envs.rendering import Renderer

__all__ = [
    "RENDER_FPS",
    "DEFAULT_FRACTION_CHOICES",
    "DEFAULT_HOLD_CHOICES",
    "HOLD_MODES",
    "MAX_HOLD_CHOICES",
    "EventLevelEnv",
    "EventLevelVectorEnv",
    "HOLD_GRIDS",
    "check_grid",
    "edge_choices",
    "fraction_choices",
    "fraction_holds",
    "frame_window",
    "hold_choices",
    "refine_holds",
    "decision_inputs",
]

DEFAULT_HOLD_CHOICES = 24
"""Hold lengths an agent chooses from by default (``hold_mode="steps"``)."""
DEFAULT_FRACTION_CHOICES = 16
"""Fractions of the certified hold an agent chooses from by default (``hold_mode="fraction"``)."""
HOLD_MODES = ("steps", "fraction")
"""What an action names: a hold in check periods, or a fraction of the certified hold."""
HOLD_GRIDS = ("log", "edge")
"""The named grids of ``hold_mode="fraction"``: log-spaced fractions (:func:`fraction_choices`), or
a grid dense at the certified hold's end (:func:`edge_choices`)."""
MAX_HOLD_CHOICES = 1024
"""The most actions (holds or fractions) an event-level env takes: every decision simulates each
fraction's certified hold (``hold_mode="fraction"``) and the action masks span them all."""
RENDER_FPS = 4
"""Frames per second of an event-level video or window: one frame per decision, so an episode of
20 decisions plays for 5 s."""


def hold_choices(max_hold_steps: int, count: int = DEFAULT_HOLD_CHOICES, min_hold_steps: int = 1) -> np.ndarray:
    """``count`` hold lengths in check periods, log-spaced from ``min_hold_steps`` to
    ``max_hold_steps`` (rounded; repeated values dropped, so there may be fewer).

    :raises ValueError: ``count`` outside ``[1, MAX_HOLD_CHOICES]`` or ``1 <= min_hold_steps <= max_hold_steps``
        not holding.
    """
    integer(count, "count (hold_count)", minimum=1, maximum=MAX_HOLD_CHOICES)
    for name, value in (("count", count), ("min_hold_steps", min_hold_steps), ("max_hold_steps", max_hold_steps)):
        positive_integer(value, name)
    if min_hold_steps > max_hold_steps:
        raise InvalidInputError(f"min_hold_steps ({min_hold_steps}) must not exceed max_hold_steps ({max_hold_steps})")
    return np.unique(np.round(np.geomspace(min_hold_steps, max_hold_steps, count)).astype(np.int64))


def fraction_choices(count: int = DEFAULT_FRACTION_CHOICES, smallest: float = 0.02) -> np.ndarray:
    """``count`` fractions of the certified hold, log-spaced from ``smallest`` to 1.

    :raises ValueError: ``count`` outside ``[1, MAX_HOLD_CHOICES]`` or ``smallest`` outside ``(0, 1]``.
    """
    integer(count, "count (hold_count)", minimum=1, maximum=MAX_HOLD_CHOICES)
    real_number(smallest, "smallest", minimum=0.0, maximum=1.0, low_open=True)
    return np.geomspace(smallest, 1.0, count) if count > 1 else np.ones(1)


def edge_choices(count: int, smallest: float = 0.003) -> tuple[np.ndarray, np.ndarray]:
    """A grid of ``count`` holds dense where a planner updates: at and just before the end of the
    certified hold ``m``.  ``(fractions, offsets)``; action ``a`` holds ``max(1, round(fractions[a]
    m) - offsets[a])`` check periods.  A quarter of the actions (at least one) end exactly
    ``0, 1, 2, ...`` check periods before ``m`` (``fractions`` 1); the others are fractions of
    ``m``: a third of them log-spaced from ``smallest`` to 1/2, the rest ``1 - g`` with ``g``
    log-spaced from 1/2 down to ``smallest``.

    Why: a planner's holds are mostly the certified hold or a few check periods short of it
    (Example 1: half of them exactly ``m``), and the next certified hold after an update changes
    steeply with its instant there (one check period earlier than the planner costs it about 40 %
    more updates on Example 1), so a grid of log-spaced fractions rounds away what the planner
    gains (measured: ``docs/imitation.md``).

    :raises ValueError: ``count`` outside ``[2, MAX_HOLD_CHOICES]`` or ``smallest`` outside ``(0, 1/2)``.
    """
    count = integer(count, "count (hold_count)", minimum=2, maximum=MAX_HOLD_CHOICES)
    real_number(smallest, "smallest", minimum=0.0, maximum=0.5, low_open=True, high_open=True)
    exact = max(1, count // 4)
    body = count - exact
    low = body // 3
    fractions = np.concatenate(
        [
            np.geomspace(smallest, 0.5, low, endpoint=False),
            1.0 - np.geomspace(0.5, smallest, body - low),
            np.ones(exact),
        ]
    )
    offsets = np.concatenate([np.zeros(body, dtype=np.int64), np.arange(exact - 1, -1, -1, dtype=np.int64)])
    return fractions, offsets


def _check_choice_count(values: Any, name: str) -> None:
    """Refuse more than :data:`MAX_HOLD_CHOICES` holds or fractions before they are converted."""
    size = len(values) if hasattr(values, "__len__") else None
    if size is not None and size > MAX_HOLD_CHOICES:
        raise InvalidInputError(f"{name} has {size:,} entries; an event-level env takes at most {MAX_HOLD_CHOICES}")


def _check_holds(holds: Any, max_steps: int) -> np.ndarray:
    _check_choice_count(holds, "holds")
    arr = np.asarray(holds)
    if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
        raise InvalidInputError(
            f"holds must be a non-empty 1-d sequence of integers (check periods), got {short_repr(holds)}"
        )
    arr = arr.astype(np.int64)
    if np.any(arr < 1) or np.any(np.diff(arr) <= 0):
        raise InvalidInputError(
            f"holds must be increasing positive numbers of check periods, got {short_repr(arr.tolist())}"
        )
    if arr[-1] > max_steps:
        raise InvalidInputError(f"holds reach {int(arr[-1])} check periods, past the episode's {max_steps}")
    return arr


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
        self.fractions: np.ndarray | None = None
        self.lookahead = bool(lookahead)
        if self.lookahead and hold_mode != "fraction":
            raise InvalidInputError("lookahead needs hold_mode='fraction'")
        if not isinstance(certified_feature, (bool, np.bool_)):
            raise InvalidInputError(f"certified_feature must be True or False, got {certified_feature!r}")
        self.certified_feature = bool(certified_feature)
        if hold_grid not in HOLD_GRIDS:
            raise InvalidInputError(f"hold_grid must be one of {HOLD_GRIDS}, got {hold_grid!r}")
        self.hold_grid = hold_grid
        self.offsets: np.ndarray | None = None
        if hold_mode == "fraction":
            if holds is not None:
                raise InvalidInputError("hold_mode='fraction' takes fractions=, not holds=")
            count = DEFAULT_FRACTION_CHOICES if hold_count is None else hold_count
            if hold_grid == "edge":
                chosen, chosen_offsets = edge_choices(count)
            else:
                chosen, chosen_offsets = fraction_choices(count), None
            if fractions is not None:
                chosen, chosen_offsets = fractions, offsets
            elif offsets is not None:
                raise InvalidInputError("offsets= go with fractions= (one offset per fraction)")
            self.fractions, self.offsets = check_grid(chosen, chosen_offsets)
            self.holds = np.arange(1, self.fractions.size + 1)  # (unused: the hold depends on the state)
            count = self.fractions.size
        else:
            if fractions is not None or offsets is not None or hold_grid != "log":
                raise InvalidInputError("fractions=, offsets= and hold_grid= need hold_mode='fraction'")
            if holds is None:
                holds = hold_choices(self.longest_hold, DEFAULT_HOLD_CHOICES if hold_count is None else hold_count)
            self.holds = _check_holds(holds, self.max_steps)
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
        self.render_window = None if render_window is None else positive_number(render_window, "render_window [s]")
        if self.render_window is not None and self.render_window / self.core.dt > MAX_HISTORY_STEPS:
            raise InvalidInputError(
                f"render_window must be at most {MAX_HISTORY_STEPS * self.core.dt:g} s ({MAX_HISTORY_STEPS:,} check "
                f"periods of {self.core.dt:g} s), got {render_window!r}"
            )
        """Seconds of history in a frame (None: fitted to the holds, ## Rendering)."""
        self._drawn: list[tuple[float, np.ndarray, int]] = []
        """Sub-env 0's holds of this episode, with a render mode: (time, state at the update, periods held)."""
        self._renderer: Renderer | None = None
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
        self._drawn.clear()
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
            self._drawn.append((*start, int(hold[0])))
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
            self._drawn.clear()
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
        k = rows.size
        arrays = [np.ascontiguousarray(getattr(batch, name)[rows]) for name in _EPISODE_FIELDS]
        taken, forced, ended = np.empty(k, dtype=np.int64), np.empty(k, dtype=bool), np.empty(k, dtype=np.int64)
        sums = np.empty((k, 1 + len(REWARD_TERMS)))
        self.core.loops.event_rows(
            *arrays, np.ascontiguousarray(holds, dtype=np.int64), self.shield_rho is not None, self._settings,
            taken, forced, ended, sums,
        )  # fmt: skip
        for name, value in zip(_EPISODE_FIELDS, arrays):
            getattr(batch, name)[rows] = value
        batch.cache.clear()
        return sums, taken, forced, ended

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
        k = rows.size
        arrays = [np.array(getattr(batch, name)[rows], order="C") for name in _EPISODE_FIELDS]  # copies
        longest = np.ascontiguousarray(self._holds[rows].max(axis=1), dtype=np.int64)
        taken, forced, ended = np.empty(k, dtype=np.int64), np.empty(k, dtype=bool), np.empty(k, dtype=np.int64)
        sums = np.empty((k, 1 + len(REWARD_TERMS)))
        self.core.loops.event_rows(*arrays, longest, True, self._settings, taken, forced, ended, sums)
        cut = np.where(forced, taken, np.iinfo(np.int64).max)
        allowed = self._holds[rows] <= cut[:, None]
        allowed[:, 0] |= ~allowed.any(axis=1)  # never forbid every action: the shortest hold stays
        masks[rows] = allowed
        return masks

    # -- rendering (sub-env 0) --------------------------------------------------------------------
    def render(self) -> list[np.ndarray] | None:  # type: ignore[override]
        """Sub-env 0's frame as a list of one (``rgb_array``), or draw it in a window (``human``);
        see ## Rendering."""
        from etc_gym.envs.rendering import Renderer, warn_no_render_mode

        env_id = self.render_title or (self.spec.id if self.spec is not None else None)
        if self.render_mode is None:
            warn_no_render_mode(env_id, "make_vec")
            return None
        if self._batch is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = Renderer.for_plant(self.plant, self.core.dt, env_id, self.metadata["render_fps"])
        history = self.render_history()
        if self.render_mode == "rgb_array":
            return [self._renderer.render_rgb(history)]
        self._renderer.render_human(history)
        return None

    def render_history(self) -> EpisodeHistory:
        """Sub-env 0's last ``render_window`` seconds at every check instant, as a frame draws them:
        each recorded hold's states (the update's check instant flagged, as an update tick), from
        the model's rollout of the step with the update's input held, then the current state.

        :raises RuntimeError: without a render mode or before ``reset()``.
        """
        if self.render_mode is None or self._batch is None:
            raise RuntimeError("render_history() needs a render mode and reset()")
        batch, dt = self._batch, self.core.dt
        window = self.render_window
        if window is None:  # the whole of the episode's longest hold so far, with a tenth to spare
            window = frame_window(1.1 * dt * max((held for _, _, held in self._drawn), default=1))
            window = min(window, MAX_HISTORY_STEPS * dt)  # a frame's most (far past any practical hold)
        history = EpisodeHistory(self.plant.n, dt, window=window)
        start = float(batch.time[0]) - history.window - dt
        for time, x, held in self._drawn:
            if time + held * dt < start:
                continue  # the hold ended before the window
            states = self.model.states_at(x[None, :], self.model.control(x[None, :]), np.zeros(1), [np.arange(held)])[0]
            updated = np.zeros(held, dtype=bool)
            updated[0] = True
            history.extend(time + dt * np.arange(held), states, *self._norms(states, x), updated)
        now = batch.state[0][None, :]
        history.extend(batch.time[:1], now, *self._norms(now, batch.held_state[0]), np.zeros(1, dtype=bool))
        return history

    def _norms(self, states: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``|e_v|`` and the paper's threshold at ``states`` (``(k, n)``) with the input of ``held`` held."""
        columns = [states[:, i] for i in range(self.plant.n)]
        held_columns = [np.full(states.shape[0], held[i]) for i in range(self.plant.n)]
        with np.errstate(all="ignore"):
            diagnostics = self.plant.kernels.diagnostics(*columns, *held_columns)
        return np.asarray(diagnostics[2], dtype=float), self.config.sigma * np.asarray(diagnostics[3], dtype=float)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # a matplotlib figure: made again on the next render()
        return state

    def close(self, **kwargs: Any) -> None:
        """Close the render window, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(**kwargs)


_EPISODE_FIELDS = ("state", "held_state", "held_input", "time", "last_event_time", "steps")
"""The fields of a nominal batch the event loop advances."""


def frame_window(seconds: float) -> float:
    """The first of 2, 5, 10, 20, 50, ... seconds that is at least ``seconds``: the default
    ``render_window`` of a frame, so that a scale changes only when a longer hold comes."""
    window = 2.0
    factors = itertools.cycle((2.5, 2.0, 2.0))  # 2 -> 5 -> 10 -> 20 -> 50 ...
    while window < seconds:
        window *= next(factors)
    return window


def _fraction_values(fractions: Any) -> np.ndarray:
    """The fractions as an array, checked to be a non-empty 1-d sequence of numbers in ``(0, 1]``."""
    _check_choice_count(fractions, "fractions")
    try:
        arr = np.asarray(fractions, dtype=float)
    except (TypeError, ValueError, OverflowError):
        arr = np.zeros(0)  # refused just below
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0) or np.any(arr > 1):
        raise InvalidInputError(
            f"fractions must be a non-empty 1-d sequence of numbers in (0, 1], got {short_repr(fractions)}"
        )
    return arr


def _check_fractions(fractions: Any) -> np.ndarray:
    arr = _fraction_values(fractions)
    if np.any(np.diff(arr) <= 0):
        raise InvalidInputError(f"fractions must be increasing, got {short_repr(arr.tolist())}")
    return arr


def check_grid(fractions: Any, offsets: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
    """The grid's fractions and offsets (None: all 0), checked: fractions in ``(0, 1]``, offsets
    non-negative integers, one per fraction, the holds ``round(f m) - offset`` increasing with
    the action for a long certified hold (fractions non-decreasing, offsets decreasing where equal)."""
    if offsets is None:
        return _check_fractions(fractions), None
    arr = _fraction_values(fractions)
    off = np.asarray(offsets)
    if off.shape != arr.shape or off.dtype.kind not in "iu" or np.any(off < 0):
        raise InvalidInputError(
            f"offsets must be non-negative integers (check periods), one per fraction ({arr.size}), got {short_repr(offsets)}"
        )
    off = off.astype(np.int64)
    steps, drops = np.diff(arr), np.diff(off)
    if np.any(steps < 0) or np.any((steps == 0) & (drops >= 0)):
        raise InvalidInputError(
            "the grid's holds must increase with the action: fractions non-decreasing, offsets decreasing where the fractions are equal"
        )
    return arr, off


def fraction_holds(fractions: np.ndarray, offsets: np.ndarray | None, limits: np.ndarray) -> np.ndarray:
    """The holds ``max(1, round(f m) - offset)`` of every fraction at every certified hold ``m``, ``(B, K)``."""
    holds = np.round(np.asarray(fractions)[None, :] * np.asarray(limits)[:, None]).astype(np.int64)
    if offsets is not None:
        holds -= np.asarray(offsets, dtype=np.int64)[None, :]
    return np.maximum(1, holds)


def decision_inputs(env: Any, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What an agent sees at the update instants observed in ``observations`` and the hold each of
    its actions stands for there: ``(agent observations, holds (B, K))``.

    * ``hold_mode="steps"``: the observation itself; ``holds[a] = env.holds[a]``.
    * ``"fraction"``: ``holds[a] = max(1, round(env.fractions[a] m))``, ``m`` the certified hold
      from the observed (float32) state (:func:`~etc_gym.envs.rollouts.certified_hold_limits`,
      over at most ``env.longest_hold`` periods); with ``env.lookahead`` the observation is
      followed, for each action, by ``log10`` of the certified hold after the next update (made
      at the end of this action's hold; :func:`~etc_gym.envs.rollouts.lookahead_holds`):
      what each choice leads to, one update ahead.

    ``env`` is an :class:`EventLevelVectorEnv` or anything with its ``hold_mode``, ``holds``,
    ``fractions``, ``lookahead``, ``longest_hold``, ``plant`` and a ``CertifiedModel`` ``model``
    (the per-check :class:`~etc_gym.agents.EventLevelTrigger`), so that training and run time
    compute the same inputs."""
    obs = np.asarray(observations)
    rows = obs.shape[0]
    certified = bool(getattr(env, "certified_feature", False))
    states = np.asarray(obs[:, : env.plant.n], dtype=np.float64)
    if env.hold_mode == "steps":
        holds = np.broadcast_to(np.asarray(env.holds, dtype=np.int64), (rows, len(env.holds)))
        if not certified:
            return obs, holds
        limits = certified_hold_limits(env.model, states, env.longest_hold)
        return _with_features(obs, limits, None), holds
    limits = certified_hold_limits(env.model, states, env.longest_hold)
    holds = fraction_holds(env.fractions, getattr(env, "offsets", None), limits)
    if not env.lookahead:
        return (_with_features(obs, limits, None) if certified else obs), holds
    following = following_holds(env.model, states, holds, env.longest_hold)
    return _with_features(obs, limits if certified else None, following), holds


def refine_holds(env: Any, observations: np.ndarray, holds: np.ndarray) -> np.ndarray:
    """The chosen holds refined by a local search on the model: per row, among the holds ``j``
    within ``env.refine`` check periods of ``holds[b]`` that keep the certificate (``j <= m``, the
    certified hold from the observed state), the one whose *reach* ``j + n(j)`` is longest, ``n(j)``
    the certified hold after the next update, made at ``j`` (the latest on ties).  The reach is when
    the second update after this one falls due: the quantity the planner's gains come from, and
    one that changes within a check period near the end of the certified hold (``docs/imitation.md``).

    Cost: the hold's rollout and ``2 refine + 1`` certified holds per row (compiled loops of
    :class:`~etc_gym.envs.rollouts.CertifiedModel`).  ``env`` as :func:`decision_inputs`, with ``refine``.
    """
    obs = np.asarray(observations)
    holds = np.asarray(holds, dtype=np.int64).reshape(-1)
    delta = int(env.refine)
    if not delta or not holds.size:
        return holds
    states = np.asarray(obs[:, : env.plant.n], dtype=np.float64)
    limits = certified_hold_limits(env.model, states, env.longest_hold)
    lows = np.maximum(1, np.minimum(holds, limits) - delta)
    highs = np.maximum(lows, np.minimum(limits, holds + delta))
    picks = [np.arange(lo, hi + 1) for lo, hi in zip(lows.tolist(), highs.tolist())]
    following = following_holds(env.model, states, picks, env.longest_hold)
    out = np.empty_like(holds)
    for r, (js, n) in enumerate(zip(picks, following)):
        reach = js + n
        out[r] = js[js.size - 1 - int(np.argmax(reach[::-1]))]
    return out


def _with_features(obs: np.ndarray, limits: np.ndarray | None, following: np.ndarray | None) -> np.ndarray:
    """The observation followed by ``log10`` of the certified hold (``limits``) and of the next
    certified hold per action (``following``), where given (float32)."""
    parts = [np.asarray(obs, dtype=np.float32)]
    if limits is not None:
        parts.append(np.log10(np.asarray(limits, dtype=np.float64)).astype(np.float32)[:, None])
    if following is not None:
        parts.append(np.log10(following.astype(np.float64)).astype(np.float32))
    return np.concatenate(parts, axis=1)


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
