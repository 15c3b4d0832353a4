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

from etc_gym.checks import integer, positive_integer, positive_number, real_number
from etc_gym.envs.batch import BatchState
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.rollouts import CertifiedModel, certified_hold_limits, check_rho, following_holds
from etc_gym.envs.step import REWARD_TERMS
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import resolve_plant

__all__ = [
    "DEFAULT_FRACTION_CHOICES",
    "DEFAULT_HOLD_CHOICES",
    "HOLD_MODES",
    "EventLevelEnv",
    "EventLevelVectorEnv",
    "HOLD_GRIDS",
    "check_grid",
    "edge_choices",
    "fraction_choices",
    "fraction_holds",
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


def hold_choices(max_hold_steps: int, count: int = DEFAULT_HOLD_CHOICES, min_hold_steps: int = 1) -> np.ndarray:
    """``count`` hold lengths in check periods, log-spaced from ``min_hold_steps`` to
    ``max_hold_steps`` (rounded; repeated values dropped, so there may be fewer).

    :raises ValueError: ``count < 1`` or ``1 <= min_hold_steps <= max_hold_steps`` not holding.
    """
    for name, value in (("count", count), ("min_hold_steps", min_hold_steps), ("max_hold_steps", max_hold_steps)):
        positive_integer(value, name)
    if min_hold_steps > max_hold_steps:
        raise InvalidInputError(f"min_hold_steps ({min_hold_steps}) must not exceed max_hold_steps ({max_hold_steps})")
    return np.unique(np.round(np.geomspace(min_hold_steps, max_hold_steps, count)).astype(np.int64))


def fraction_choices(count: int = DEFAULT_FRACTION_CHOICES, smallest: float = 0.02) -> np.ndarray:
    """``count`` fractions of the certified hold, log-spaced from ``smallest`` to 1.

    :raises ValueError: ``count < 1`` or ``smallest`` outside ``(0, 1]``.
    """
    positive_integer(count, "count")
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

    :raises ValueError: ``count < 2`` or ``smallest`` outside ``(0, 1/2)``.
    """
    count = positive_integer(count, "count")
    if count < 2:
        raise InvalidInputError(f"an edge grid needs at least 2 holds, got count={count}")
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


def _check_holds(holds: Any, max_steps: int) -> np.ndarray:
    arr = np.asarray(holds)
    if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
        raise InvalidInputError(f"holds must be a non-empty 1-d sequence of integers (check periods), got {holds!r}")
    arr = arr.astype(np.int64)
    if np.any(arr < 1) or np.any(np.diff(arr) <= 0):
        raise InvalidInputError(f"holds must be increasing positive numbers of check periods, got {arr.tolist()}")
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

    ## Arguments

    ``EventLevelVectorEnv(plant, num_envs=16, holds=None, hold_count=None, max_hold=None,
    hold_mode="steps", fractions=None, shield_rho=0.0, autoreset_mode=NEXT_STEP, **env_config)``:
    ``holds`` the hold lengths in check periods (else ``hold_count``, default 24, log-spaced from
    one check period to ``max_hold`` seconds, default half the horizon); ``fractions``
    (``hold_mode="fraction"``) the fractions of the certified hold (else ``hold_count``, default 16,
    log-spaced from 0.02 to 1), the certified hold searched over at most ``max_hold`` seconds;
    every :class:`~etc_gym.envs.config.EnvConfig` setting (nominal scenarios only).

    :raises ValueError: bad holds, ``shield_rho`` outside ``[0, 1)``, or a scenario.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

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
        **kwargs: Any,
    ) -> None:
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise InvalidInputError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {autoreset_mode!r}")
        self.autoreset_mode = mode
        self.metadata = {**self.metadata, "autoreset_mode": mode}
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
        if rows.size:
            holds = self._holds[rows, actions[rows]]
            if self.refine:
                holds = refine_holds(self, self._obs[rows], holds)
            sums, taken, forced_rows, ended = self._hold(rows, holds)
            rewards[rows], terms[rows] = sums[:, 0], sums[:, 1:]
            hold[rows], forced[rows] = taken, forced_rows
            terminated[rows], truncated[rows] = ended == 1, ended == 2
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


_EPISODE_FIELDS = ("state", "held_state", "held_input", "time", "last_event_time", "steps")
"""The fields of a nominal batch the event loop advances."""


def check_grid(fractions: Any, offsets: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
    """The grid's fractions and offsets (None: all 0), checked: fractions in ``(0, 1]``, offsets
    non-negative integers, one per fraction, the holds ``round(f m) - offset`` increasing with
    the action for a long certified hold (fractions non-decreasing, offsets decreasing where equal)."""
    arr = np.asarray(fractions, dtype=float)
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0) or np.any(arr > 1):
        raise InvalidInputError(f"fractions must be a non-empty 1-d sequence of numbers in (0, 1], got {fractions!r}")
    if offsets is None:
        if np.any(np.diff(arr) <= 0):
            raise InvalidInputError(f"fractions must be increasing, got {arr.tolist()}")
        return arr, None
    off = np.asarray(offsets)
    if off.shape != arr.shape or off.dtype.kind not in "iu" or np.any(off < 0):
        raise InvalidInputError(
            f"offsets must be non-negative integers (check periods), one per fraction ({arr.size}), got {offsets!r}"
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

    ``gymnasium.make("etc_gym/CenterManifoldExample1-Events-v0")``; arguments, spaces, rewards and
    episode end as :class:`EventLevelVectorEnv`.  ``step(a)`` updates now and holds ``holds[a]``
    check periods (fewer where the shield updates early or the episode ends); the returned
    observation is the per-check observation at the next update.

    ## Version History

    * v0: initial release.
    """

    metadata = {"render_modes": []}

    def __init__(self, plant: str | Plant = "example1", **kwargs: Any) -> None:
        self.vector = EventLevelVectorEnv(plant, num_envs=1, **kwargs)
        self.plant = self.vector.plant
        self.holds = self.vector.holds
        self.action_space = self.vector.single_action_space
        self.observation_space = self.vector.single_observation_space
        self._ended: str | None = None
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.vector._rngs[0] = self.np_random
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
