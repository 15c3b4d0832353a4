"""Learned triggers that decide once per event: PPO on the event-level environment.

The event-level environment (:mod:`etc_gym.envs.event_env`) asks the agent for one decision per
update: how many check periods to hold.  This module connects it to Stable-Baselines3 and back to
the per-check world:

* :class:`EventLevelSB3VecEnv`: an SB3 ``VecEnv`` over
  :class:`~etc_gym.envs.event_env.EventLevelVectorEnv` (``SAME_STEP`` autoreset, as SB3 expects);
* :class:`EventLevelTrigger`: a trained event-level network as a per-check trigger behind the
  shield it was trained with (a :class:`~etc_gym.baselines.planner.HoldTrigger`): at every update
  it picks the hold with the network's most probable action, so every evaluator, table and plot
  takes it like any other trigger.  :func:`etc_gym.agents.load_trigger` returns one for a trigger
  file trained with ``decisions="event"``.

In training the shield judges each hold on the observation's float32 state, as the per-check
:class:`~etc_gym.baselines.shield.Shield` does at run time, so the trained trigger meets at
run time the holds it was trained on.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from etc_gym.agents.hyperparams.base import PPOHyperparams
from etc_gym.agents.learned import LearnedTrigger
from etc_gym.agents.serialization import TriggerFileError
from etc_gym.agents.serialization.schema import MAX_TRAIN_DT
from etc_gym.baselines.planner import HoldTrigger
from etc_gym.checks import integer, real_number, short_repr
from etc_gym.envs.config import MAX_STEPS, EnvConfig
from etc_gym.envs.event_env import EventLevelVectorEnv
from etc_gym.envs.event_grid import check_grid, fraction_holds
from etc_gym.envs.event_inputs import decision_inputs, refine_holds
from etc_gym.envs.rollouts import CertifiedModel, ShieldError, certified_hold_limits
from etc_gym.envs.sb3_adapter import SharedBatchVecEnv
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

__all__ = [
    "EventLevelSB3VecEnv",
    "EventLevelTrigger",
    "make_event_training_env",
    "event_env_settings",
    "event_metadata",
    "event_trigger_from_metadata",
]


class EventLevelSB3VecEnv(SharedBatchVecEnv):
    """An SB3 ``VecEnv`` of ``num_envs`` event-level episodes advanced together.

    As SB3's ``DummyVecEnv`` of :class:`~etc_gym.envs.event_env.EventLevelEnv`: float32
    observations, float32 rewards, ``dones = terminated or truncated``, the last observation of an
    ended episode in ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]``;
    each info also has ``hold`` and ``forced``.  ``seed(s)`` seeds sub-env ``i`` with ``s + i`` at
    the next ``reset()``.

    Action masks for sb3-contrib's ``MaskablePPO``: :meth:`action_masks` and
    ``env_method("action_masks")`` (what ``sb3_contrib.common.maskable.utils.get_action_masks``
    calls on a ``VecEnv``) give each sub-env's row of
    :meth:`EventLevelVectorEnv.action_masks() <etc_gym.envs.event_env.EventLevelVectorEnv.action_masks>`.

    :param venv: the event-level vector env, in ``SAME_STEP`` autoreset mode.
    :raises ValueError: for another env or autoreset mode.
    """

    def __init__(self, venv: EventLevelVectorEnv) -> None:
        if not isinstance(venv, EventLevelVectorEnv):
            raise InvalidInputError(f"venv must be an EventLevelVectorEnv, got {type(venv).__name__}")
        if venv.autoreset_mode is not AutoresetMode.SAME_STEP:
            raise InvalidInputError("the SB3 adapter needs an EventLevelVectorEnv with autoreset_mode=SAME_STEP")
        self.venv = venv
        self.render_mode = None
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    def reset(self) -> VecEnvObs:
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        obs, _ = self.venv.reset(seed=seeds)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def action_masks(self) -> np.ndarray:
        """``(num_envs, K)`` booleans: the actions whose hold the shield would not cut short."""
        return self.venv.action_masks()

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any):
        """Call a method of the batched env once per selected sub-env; ``"action_masks"`` gives
        each selected sub-env its own row (as SB3's ``DummyVecEnv`` of single envs would)."""
        if method_name == "action_masks":
            masks = self.venv.action_masks(*method_args, **method_kwargs)
            return [masks[i] for i in self._get_indices(indices)]
        return super().env_method(method_name, *method_args, indices=indices, **method_kwargs)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        holds, forced = info["hold"].tolist(), info["forced"].tolist()
        infos: list[dict[str, Any]] = [
            {"TimeLimit.truncated": bool(tr and not te), "hold": h, "forced": f}
            for te, tr, h, f in zip(terminated.tolist(), truncated.tolist(), holds, forced)
        ]
        for i in np.flatnonzero(dones).tolist():
            infos[i]["terminal_observation"] = info["final_obs"][i]
        return obs, reward.astype(np.float32), dones, infos


def make_event_training_env(
    plant: Plant,
    n_envs: int,
    seed: int,
    *,
    shield_rho: float | None = 0.0,
    hold_count: int | None = None,
    max_hold: float | None = None,
    hold_mode: str = "steps",
    lookahead: bool = False,
    hold_grid: str = "log",
    refine: int = 0,
    certified_feature: bool = False,
    **env_kwargs: Any,
) -> EventLevelSB3VecEnv:
    """``n_envs`` event-level training episodes of ``plant`` as one SB3 ``VecEnv``, seeded (``seed + i``).

    :param shield_rho: the shield's ``rho`` (None: no shield).
    :param hold_count: hold lengths to choose from.
    :param max_hold: the longest hold [s] (None: half the horizon).
    :param hold_mode: ``"steps"`` or ``"fraction"`` (of the certified hold).
    :param lookahead: as :class:`~etc_gym.envs.event_env.EventLevelVectorEnv`.
    :param hold_grid: as :class:`~etc_gym.envs.event_env.EventLevelVectorEnv`.
    :param refine: as :class:`~etc_gym.envs.event_env.EventLevelVectorEnv`.
    :param certified_feature: as :class:`~etc_gym.envs.event_env.EventLevelVectorEnv`.
    :param env_kwargs: :class:`~etc_gym.envs.config.EnvConfig` settings.
    """
    venv = EventLevelVectorEnv(
        plant,
        num_envs=n_envs,
        hold_count=hold_count,
        max_hold=max_hold,
        hold_mode=hold_mode,
        lookahead=lookahead,
        hold_grid=hold_grid,
        refine=refine,
        certified_feature=certified_feature,
        shield_rho=shield_rho,
        autoreset_mode=AutoresetMode.SAME_STEP,
        **env_kwargs,
    )
    vec = EventLevelSB3VecEnv(venv)
    vec.seed(seed)
    return vec


def event_env_settings(hp: PPOHyperparams) -> dict[str, Any]:
    """The :class:`~etc_gym.envs.event_env.EventLevelVectorEnv` keywords of an event-level run's
    training env (its holds, features, shield, reward and :attr:`PPOHyperparams.train_env`)."""
    return {
        "shield_rho": hp.shield_rho,
        "hold_count": hp.hold_count,
        "max_hold": hp.max_hold,
        "hold_mode": hp.hold_mode,
        "lookahead": hp.lookahead,
        "hold_grid": hp.hold_grid,
        "refine": hp.refine,
        "certified_feature": hp.certified_feature,
        "update_cost": hp.update_cost,
        **hp.train_env,
    }


def event_metadata(hp: PPOHyperparams, venv: Any) -> dict[str, Any]:
    """What a trigger file of an event-level run records about its actions and inputs (read back by
    :func:`event_trigger_from_metadata`): ``venv`` is its training env (SB3 ``VecEnv`` or
    :class:`~etc_gym.envs.event_env.EventLevelVectorEnv`)."""
    get = venv.get_attr if hasattr(venv, "get_attr") else (lambda name: [getattr(venv, name)])
    meta: dict[str, Any] = {
        "decisions": "event",
        "hold_mode": hp.hold_mode,
        "longest_hold_steps": int(get("longest_hold")[0]),
        "lookahead": hp.lookahead,
    }
    if hp.certified_feature:  # recorded only where set: files of earlier runs read back as before
        meta["certified_feature"] = True
    if hp.refine:
        meta["refine"] = int(hp.refine)
    if hp.hold_mode == "fraction":
        meta["fractions"] = [float(f) for f in get("fractions")[0]]
        offsets = get("offsets")[0]
        if offsets is not None:
            meta["offsets"] = [int(o) for o in offsets]
    else:
        meta["hold_steps"] = [int(h) for h in get("holds")[0]]
    return meta


class EventLevelTrigger(HoldTrigger):
    """A trained event-level network as a per-check trigger behind its shield.

    At each update (its own, at the end of a hold, or one the shield forced) the network's most
    probable action picks the hold: a hold of :attr:`hold_seconds` (``hold_mode="steps"``, at the
    evaluation's check period, rounded to whole periods, at least one), or a fraction of the
    certified hold from the observed state (``"fraction"``, searched over at most
    ``longest_hold_seconds``), as the event-level environment turns actions into holds
    (:func:`etc_gym.envs.event_inputs.decision_inputs`).

    :param trigger: the learned network (:class:`~etc_gym.agents.learned.LearnedTrigger` with one
        action per hold).
    :param hold_seconds: ``"steps"``: the hold of each action [s] (``metadata["hold_steps"] * train_dt``).
    :param fractions: ``"fraction"``: the fraction of the certified hold of each action.
    :param longest_hold_seconds: the longest hold [s] (``"fraction"``).
    :param lookahead: the network's lookahead inputs (as the event-level environment's option).
    :param certified_feature: the network's certified-hold input (as the event-level
        environment's option).
    :param offsets: ``"fraction"``: check periods taken off each action's hold (the event-level
        environment's ``offsets``; None: none).
    :param refine: check periods around the chosen hold searched for the longest reach (the
        event-level environment's ``refine``, :func:`~etc_gym.envs.event_inputs.refine_holds`; 0: none).
    :param rho: the shield's ``rho`` (the trained one).
    :param config: the settings of the environment it acts in (its check period and substeps; the
        plant's task defaults where None).
    :raises ShieldError: a network whose action count is not the number of holds, or both or
        neither of ``hold_seconds`` and ``fractions``.
    """

    name = "event_ppo"

    def __init__(
        self,
        trigger: LearnedTrigger,
        hold_seconds: Sequence[float] | np.ndarray | None = None,
        fractions: Sequence[float] | np.ndarray | None = None,
        longest_hold_seconds: float | None = None,
        lookahead: bool = False,
        rho: float = 0.0,
        config: EnvConfig | None = None,
        certified_feature: bool = False,
        offsets: Sequence[int] | np.ndarray | None = None,
        refine: int = 0,
    ) -> None:
        if not isinstance(trigger, LearnedTrigger):
            raise ShieldError(f"EventLevelTrigger wraps a LearnedTrigger, got {type(trigger)!r}")
        if (hold_seconds is None) == (fractions is None):
            raise ShieldError("give hold_seconds (hold_mode 'steps') or fractions (hold_mode 'fraction'), not both")
        super().__init__(trigger.plant, rho=rho, config=config)
        self.trigger = trigger
        self.hold_mode = "steps" if fractions is None else "fraction"
        choices = np.asarray(hold_seconds if fractions is None else fractions, dtype=float)
        if choices.ndim != 1 or choices.size != trigger.action_count:
            raise ShieldError(f"the network has {trigger.action_count} actions but {choices.size} holds were given")
        self.fractions = None if fractions is None else choices
        self.offsets = None
        if offsets is not None:
            if fractions is None:
                raise ShieldError("offsets go with fractions (hold_mode 'fraction')")
            try:
                _, self.offsets = check_grid(choices, np.asarray(offsets))
            except InvalidInputError as exc:
                raise ShieldError(str(exc)) from None
        self.hold_seconds = None if hold_seconds is None else choices
        self.holds = np.maximum(1, np.round(choices / self.dt)).astype(np.int64) if fractions is None else None
        longest = longest_hold_seconds if longest_hold_seconds is not None else 0.5 * trigger.plant.task.horizon
        self.longest_hold = max(1, int(round(float(longest) / self.dt)))
        self.lookahead = bool(lookahead)
        self.certified_feature = bool(certified_feature)
        self.refine = integer(refine, "refine (check periods)", minimum=0, maximum=MAX_STEPS, error=ShieldError)
        self.model = CertifiedModel(trigger.plant, self.config)

    @property
    def metadata(self) -> dict[str, Any]:
        return self.trigger.metadata

    def choose_holds(self, observation: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(observation)
        if self.hold_mode == "fraction" and self.lookahead:
            return self._choose_along_paths(obs, deterministic)
        seen, holds = decision_inputs(self, obs)
        picks = self._picks(seen, deterministic)
        chosen = holds[np.arange(picks.size), picks]
        if self.refine:
            chosen = refine_holds(self, obs, chosen)
        return chosen, np.zeros(picks.size, dtype=bool)

    def _picks(self, seen: np.ndarray, deterministic: bool) -> np.ndarray:
        """The network's action at each agent observation (the arg-max, or a draw)."""
        if deterministic:  # the forward pass alone: the arg-max of the logits is the probabilities'
            return np.argmax(self.trigger.action_logits(seen), axis=1)
        probs = self.trigger.action_probabilities(seen)
        cumulative = np.cumsum(probs, axis=1)
        return np.minimum((self.trigger.rng.random((probs.shape[0], 1)) > cumulative).sum(axis=1), probs.shape[1] - 1)

    def _choose_along_paths(self, obs: np.ndarray, deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~etc_gym.envs.event_env.decision_inputs` (fractions, lookahead), the network and
        :func:`~etc_gym.envs.event_env.refine_holds`, computed once: the held trajectory after the
        update to the end of the certified hold ``m`` (one rollout: every hold of the grid and of
        the refinement's window is at most ``m``), the certified hold ``m`` once, and the certified
        hold after the next update once per distinct state (the refinement's window mostly
        overlaps the grid's holds near ``m``).  The same rollouts of the same states as those
        functions (bit for bit: tested), so the same holds, with fewer rollouts."""
        model, window = self.model, self.longest_hold
        assert self.fractions is not None  # hold_mode "fraction"
        states = np.asarray(obs[:, : self.plant.n], dtype=np.float64)
        rows = states.shape[0]
        limits = certified_hold_limits(model, states, window)
        holds = fraction_holds(self.fractions, self.offsets, limits)
        x = np.ascontiguousarray(states.reshape(-1, self.plant.n))
        u = model.control(x)
        after, _ = model.step(x, u)
        paths = model.states_at(after, u, np.ones(rows, dtype=np.int64), [np.arange(1, m + 1) for m in limits.tolist()])
        grid = [np.unique(h) for h in holds]  # the states at these checks are paths[b][j - 1]
        next_limits = certified_hold_limits(model, np.concatenate([p[g - 1] for p, g in zip(paths, grid)]), window)
        known: list[dict[int, int]] = []
        following = np.empty_like(holds)
        at = 0
        for b, g in enumerate(grid):
            values = next_limits[at : at + g.size]
            following[b] = values[np.searchsorted(g, holds[b])]
            known.append(dict(zip(g.tolist(), values.tolist())))
            at += g.size
        parts = [np.asarray(obs, dtype=np.float32)]  # as decision_inputs: log10 of the holds (float32)
        if self.certified_feature:
            parts.append(np.log10(limits.astype(np.float64)).astype(np.float32)[:, None])
        parts.append(np.log10(following.astype(np.float64)).astype(np.float32))
        seen = np.concatenate(parts, axis=1)
        picks = self._picks(seen, deterministic)
        chosen = holds[np.arange(picks.size), picks]
        if not self.refine or not chosen.size:
            return chosen, np.zeros(picks.size, dtype=bool)
        delta = int(self.refine)
        lows = np.maximum(1, np.minimum(chosen, limits) - delta)
        highs = np.maximum(lows, np.minimum(limits, chosen + delta))
        spans = [np.arange(lo, hi + 1) for lo, hi in zip(lows.tolist(), highs.tolist())]
        missing = [
            np.array([j for j in js.tolist() if j not in known[b]], dtype=np.int64) for b, js in enumerate(spans)
        ]
        if any(m.size for m in missing):
            fresh = certified_hold_limits(model, np.concatenate([p[m - 1] for p, m in zip(paths, missing)]), window)
            at = 0
            for b, m in enumerate(missing):
                known[b].update(zip(m.tolist(), fresh[at : at + m.size].tolist()))
                at += m.size
        out = np.empty_like(chosen)
        for b, js in enumerate(spans):  # the longest reach j + n(j), the latest on ties
            reach = js + np.fromiter((known[b][j] for j in js.tolist()), dtype=np.int64, count=js.size)
            out[b] = js[js.size - 1 - int(np.argmax(reach[::-1]))]
        return out, np.zeros(picks.size, dtype=bool)

    def save(self, path: Path | str) -> Path:
        """Save the network (its metadata record the holds and the shield's ``rho``)."""
        return self.trigger.save(path)

    def describe(self) -> dict[str, Any]:
        return {
            "rule": self.name,
            "rho": self.rho,
            "hold_mode": self.hold_mode,
            "choices": int(self.trigger.action_count),
            "inner": self.trigger.describe(),
        }


def event_trigger_from_metadata(trigger: LearnedTrigger, config: EnvConfig | None = None) -> EventLevelTrigger:
    """The :class:`EventLevelTrigger` a trigger file trained with ``decisions="event"`` describes.

    Every field is checked before anything is built: ``hold_mode`` is ``"steps"`` or
    ``"fraction"``, ``train_dt`` a number of seconds in ``(0, MAX_TRAIN_DT]``, ``hold_steps``
    increasing integers from 1 to :data:`~etc_gym.envs.config.MAX_STEPS` (or ``fractions``
    increasing numbers in ``(0, 1]``), one per action, ``longest_hold_steps`` an integer from 1 to
    ``MAX_STEPS``, ``lookahead`` a boolean (and only with ``hold_mode="fraction"``, as the
    event-level environment has it).

    :raises TriggerFileError: naming the first field of the wrong type or range (one line).
    """
    meta = trigger.metadata
    mode = meta.get("hold_mode", "steps")
    if mode not in ("steps", "fraction"):
        raise TriggerFileError(f"metadata.hold_mode must be 'steps' or 'fraction', got {_short(mode)}")
    train_dt = real_number(
        meta.get("train_dt"),
        "metadata.train_dt",
        minimum=0.0,
        low_open=True,
        maximum=MAX_TRAIN_DT,
        kind="a number of seconds",
        error=TriggerFileError,
    )
    key = "fractions" if mode == "fraction" else "hold_steps"
    choices = meta.get(key)
    if not isinstance(choices, list) or not choices or len(choices) != trigger.action_count:
        raise TriggerFileError(
            f"metadata.{key} must list one hold per action ({trigger.action_count}), got {_short(choices)}"
        )
    values: list[Any]
    if mode == "fraction":
        values = [
            real_number(f, f"metadata.fractions[{i}]", minimum=0.0, low_open=True, maximum=1.0, error=TriggerFileError)
            for i, f in enumerate(choices)
        ]
    else:
        values = [
            integer(h, f"metadata.hold_steps[{i}]", minimum=1, maximum=MAX_STEPS, error=TriggerFileError)
            for i, h in enumerate(choices)
        ]
    offsets = meta.get("offsets")
    if offsets is not None:
        if mode != "fraction" or not isinstance(offsets, list) or len(offsets) != len(values):
            raise TriggerFileError(
                f"metadata.offsets must list one offset per fraction ({len(values)}) with hold_mode 'fraction', "
                f"got {_short(offsets)}"
            )
        offsets = [
            integer(o, f"metadata.offsets[{i}]", minimum=0, maximum=MAX_STEPS, error=TriggerFileError)
            for i, o in enumerate(offsets)
        ]
        try:
            check_grid(np.asarray(values, dtype=float), np.asarray(offsets, dtype=np.int64))
        except InvalidInputError as exc:
            raise TriggerFileError(f"metadata.fractions and offsets: {exc}") from None
    elif any(b <= a for a, b in zip(values, values[1:])):
        raise TriggerFileError(f"metadata.{key} must be increasing, got {_short(choices)}")
    longest = meta.get("longest_hold_steps")
    if longest is not None:
        longest = integer(longest, "metadata.longest_hold_steps", minimum=1, maximum=MAX_STEPS, error=TriggerFileError)
    lookahead = meta.get("lookahead", False)
    if not isinstance(lookahead, bool):
        raise TriggerFileError(f"metadata.lookahead must be true or false, got {_short(lookahead)}")
    if lookahead and mode != "fraction":
        raise TriggerFileError("metadata.lookahead is true, but lookahead needs hold_mode 'fraction' (it is 'steps')")
    certified_feature = meta.get("certified_feature", False)
    if not isinstance(certified_feature, bool):
        raise TriggerFileError(f"metadata.certified_feature must be true or false, got {_short(certified_feature)}")
    refine = integer(meta.get("refine", 0), "metadata.refine", minimum=0, maximum=MAX_STEPS, error=TriggerFileError)
    rho = meta.get("shield_rho")
    rho = 0.0 if rho is None else float(rho)  # checked to lie in [0, 1) when the file was read
    longest_seconds = None if longest is None else float(longest) * train_dt
    if mode == "fraction":
        return EventLevelTrigger(
            trigger,
            fractions=values,
            longest_hold_seconds=longest_seconds,
            lookahead=lookahead,
            rho=rho,
            config=config,
            certified_feature=certified_feature,
            offsets=offsets,
            refine=refine,
        )
    seconds = np.asarray(values, dtype=float) * train_dt
    return EventLevelTrigger(
        trigger,
        hold_seconds=seconds,
        longest_hold_seconds=longest_seconds,
        rho=rho,
        config=config,
        certified_feature=certified_feature,
        refine=refine,
    )


def _short(value: Any) -> str:
    """``repr(value)``, cut to one short line (a file's field may be megabytes)."""
    return short_repr(value, 80)
