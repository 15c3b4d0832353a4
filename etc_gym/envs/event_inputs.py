"""What an event-level agent sees at a decision and the holds its actions stand for there
(:func:`decision_inputs`), and the local search that refines a chosen hold (:func:`refine_holds`).

Shared by the event-level environment (:mod:`etc_gym.envs.event_env`, at training) and the
per-check :class:`~etc_gym.agents.EventLevelTrigger` (at run time), so that both compute the same
inputs from the nominal model's rollouts (:mod:`etc_gym.envs.rollouts`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from etc_gym.envs.event_grid import fraction_holds
from etc_gym.envs.rollouts import certified_hold_limits, following_holds

__all__ = ["decision_inputs", "refine_holds"]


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

    ``env`` is an :class:`~etc_gym.envs.event_env.EventLevelVectorEnv` or anything with its ``hold_mode``, ``holds``,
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
