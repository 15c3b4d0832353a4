"""A trained PPO network as a trigger policy: :class:`LearnedTrigger`, with the SB3 ``predict`` of
the analytic rules.

Its ``predict`` takes raw observations (as the env and the analytic rules of
:mod:`etc_gym.baselines` see them) and applies the normalization saved at training time inside.
:meth:`LearnedTrigger.save` writes the one-file trigger format; :func:`etc_gym.agents.load_trigger`
(:mod:`etc_gym.agents.trigger`) reads it back.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from etc_gym.agents.serialization import save_trigger_archive
from etc_gym.checks import positive_number
from etc_gym.envs.observation import finite_observations
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant

__all__ = ["DECISIONS", "HAZARD_THRESHOLD", "LearnedTrigger"]

DECISIONS = ("hazard", "argmax", "sample")
"""How the stochastic policy is turned into a trigger (see :class:`LearnedTrigger`)."""
HAZARD_THRESHOLD = math.log(2.0)
"""Integrated hazard at which the ``"hazard"`` trigger fires: the median hold time."""


class LearnedTrigger:
    """A trained PPO trigger with the SB3 policy signature of the analytic rules.

    ``predict(observation, state, episode_start)`` takes *raw* observations of the plant's env
    (shape ``(d,)`` or ``(B, d)``), normalizes them with the statistics saved at training time,
    and returns the actions (1 = update the control now) and the trigger's state.  Build one with
    :func:`load_trigger` or :meth:`from_model`.

    How the stochastic policy becomes a trigger (``decision``):

    * ``"hazard"`` (default): PPO learns a *hazard* policy: a small probability ``p`` of updating
      at each training check period ``dt_train``, rising with the time since the last update.
      Its arg-max (``p > 1/2``) may never fire, so the deterministic trigger fires instead when
      the integrated hazard since the last update, ``H = sum -ln(1 - p) * (elapsed / dt_train)``,
      reaches ``ln 2``: the median of the policy's own hold-time distribution.  ``H`` is the
      trigger's recurrent state (``(B, 2)`` array: ``H`` and the time-since-update at the last
      check), passed back in like an SB3 recurrent policy's (:func:`etc_gym.evaluation.evaluate`
      does).  Counting elapsed time, not calls, makes it independent of the check period.
      Without a state (``state=None`` and no ``episode_start``), one call integrates one
      training period, which is the arg-max rule.
    * ``"argmax"``: SB3's deterministic action.
    * ``"sample"`` (or ``deterministic=False``): draws with the trigger's own seeded generator.

    :param model: the SB3 PPO model.
    :param plant: the plant the trigger acts on.
    :param obs_mean: observation mean of the normalization (None: no normalization).
    :param obs_var: observation variance of the normalization.
    :param epsilon: VecNormalize's epsilon.
    :param clip: clip of the normalized observation.
    :param metadata: training settings (kept in ``trigger.json``; ``train_dt`` is the training
        check period).
    :param decision: ``"hazard"``, ``"argmax"`` or ``"sample"`` (see above).
    :param seed: seed of the ``"sample"`` draws.
    """

    name = "ppo"

    def __init__(
        self,
        model: Any,
        plant: Plant,
        obs_mean: np.ndarray | None = None,
        obs_var: np.ndarray | None = None,
        epsilon: float = 1e-8,
        clip: float = 10.0,
        metadata: dict[str, Any] | None = None,
        decision: str = "hazard",
        seed: int = 0,
    ) -> None:
        if decision not in DECISIONS:
            raise InvalidInputError(f"decision must be one of {DECISIONS}, got {decision!r}")
        if not isinstance(plant, Plant):
            raise InvalidTypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
        self.model = model
        self.plant = plant
        self.observation_dim = int(model.observation_space.shape[0])
        self.obs_mean = None if obs_mean is None else np.asarray(obs_mean, dtype=np.float64).copy()
        self.obs_var = None if obs_var is None else np.asarray(obs_var, dtype=np.float64).copy()
        self.epsilon = float(epsilon)
        self.clip = float(clip)
        self.metadata = dict(metadata or {})
        self.decision = decision
        self.rng = np.random.default_rng(seed)
        train_dt = self.metadata.get("train_dt")
        train_dt = plant.task.dt if train_dt is None else train_dt
        self.train_dt = positive_number(train_dt, "metadata train_dt (the training check period)")

    @property
    def plant_name(self) -> str:
        """Name of the plant the trigger acts on."""
        return self.plant.name

    @classmethod
    def from_model(
        cls, model: Any, plant: Plant, vec_normalize: Any = None, metadata: dict | None = None, **kwargs: Any
    ) -> LearnedTrigger:
        """Wrap a PPO model and (optionally) the ``VecNormalize`` it was trained with (its statistics are copied)."""
        if vec_normalize is not None and getattr(vec_normalize, "norm_obs", False):
            rms = vec_normalize.obs_rms
            return cls(
                model, plant, rms.mean, rms.var, vec_normalize.epsilon, vec_normalize.clip_obs, metadata, **kwargs
            )
        return cls(model, plant, metadata=metadata, **kwargs)

    def normalize(self, observation: np.ndarray) -> np.ndarray:
        """The observation as the network saw it in training (float32).

        :raises ValueError: an observation that is not finite (NaN, infinite, ``None``).
        """
        finite_observations(np.atleast_2d(np.asarray(observation)), f"ppo trigger for plant {self.plant_name!r}")
        obs = np.asarray(observation, dtype=np.float64)
        if self.obs_mean is not None and self.obs_var is not None:
            obs = np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon), -self.clip, self.clip)
        return obs.astype(np.float32)

    @property
    def action_count(self) -> int:
        """The network's number of actions (2 for a per-check trigger: hold, update)."""
        return int(self.model.action_space.n)

    def action_probabilities(self, observation: np.ndarray) -> np.ndarray:
        """The policy's action probabilities at each raw observation of a batch ``(B, d)``, ``(B, K)``."""
        with torch.no_grad():
            dist = self.model.policy.get_distribution(torch.as_tensor(self.normalize(observation)))
            return dist.distribution.probs.numpy().astype(np.float64)

    def action_logits(self, observation: np.ndarray) -> np.ndarray:
        """The policy's action logits at each raw observation of a batch ``(B, d)``, ``(B, K)``: the
        actor's forward pass alone (no distribution object), whose arg-max is the deterministic action."""
        policy = self.model.policy
        with torch.no_grad():
            features = policy.extract_features(
                torch.as_tensor(self.normalize(observation)), policy.pi_features_extractor
            )
            return policy.action_net(policy.mlp_extractor.forward_actor(features)).numpy().astype(np.float64)

    def update_probability(self, observation: np.ndarray) -> np.ndarray:
        """The policy's probability of updating at each raw observation of a batch ``(B, d)``, ``(B,)``."""
        return self.action_probabilities(observation)[:, 1]

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Actions for one raw observation ``(d,)`` (returns shape ``()``) or a batch ``(B, d)`` (returns ``(B,)``).

        :param observation: raw observation(s) of the plant's env.
        :param state: the state returned by the previous call (``"hazard"`` decisions), or None.
        :param episode_start: ``(B,)`` flags of episodes that start at this observation.
        :param deterministic: False draws actions from the policy (``"sample"``).
        :returns: actions and the new state (an empty batch ``(0, d)``: no actions).
        :raises ValueError: if the observation does not have shape ``(d,)`` or ``(B, d)``, or is not
            finite (NaN, infinite, ``None``; :func:`etc_gym.envs.observation.finite_observations`).
        """
        obs = np.asarray(observation)
        d = self.observation_dim
        if obs.ndim not in (1, 2) or obs.shape[-1] != d:
            raise InvalidInputError(
                f"ppo trigger for plant {self.plant_name!r}: observation must have shape ({d},) or (B, {d}), "
                f"got {obs.shape}"
            )
        batch = obs.reshape(-1, d)
        if batch.shape[0] == 0:  # nothing to decide (torch refuses an empty batch)
            hazard = deterministic and self.decision == "hazard"
            return np.zeros(0, dtype=np.int64), (np.zeros((0, 2)) if hazard else state)
        p = self.update_probability(batch)
        new_state = state
        if not deterministic or self.decision == "sample":
            actions = self.rng.random(p.shape) < p
        elif self.decision == "argmax":
            actions = p > 0.5
        else:
            actions, new_state = self._hazard(batch, p, state, episode_start)
        actions = actions.astype(np.int64)
        return (actions.reshape(()) if obs.ndim == 1 else actions), new_state

    def _hazard(
        self, batch: np.ndarray, p: np.ndarray, state: Any, episode_start: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        tau = batch[:, self.observation_dim - 4].astype(np.float64)  # time since the last update
        if state is None or np.shape(state) != (len(batch), 2):
            hazard = np.zeros(len(batch))
            last_tau = tau - self.train_dt  # no history: this call stands for one training period
        else:
            hazard, last_tau = np.array(state[:, 0], dtype=np.float64), np.array(state[:, 1], dtype=np.float64)
        if episode_start is not None:
            start = np.asarray(episode_start, dtype=bool).reshape(-1)
            hazard[start] = 0.0
            last_tau[start] = tau[start]
        elapsed = np.maximum(tau - last_tau, 0.0)
        rate = -np.log1p(-np.minimum(p, 1.0 - 1e-12)) / self.train_dt
        hazard = hazard + rate * elapsed
        fire = hazard >= HAZARD_THRESHOLD * (1.0 - 1e-9)  # not missed by rounding of the sum
        hazard[fire] = 0.0
        # After an update the next observation counts time from this instant.
        last_tau = np.where(fire, 0.0, tau)
        return fire, np.stack([hazard, last_tau], axis=1)

    def describe(self) -> dict[str, Any]:
        """Name and training settings (for tables and JSON)."""
        keys = ("update_cost", "seed", "timesteps", "train_dt")
        return {
            "rule": self.name,
            "decision": self.decision,
            **{k: self.metadata[k] for k in keys if k in self.metadata},
        }

    def save(self, path: Path | str) -> Path:
        """Write the trigger to one pickle-free file, atomically; returns the path.

        :raises TriggerFileError: if the network or the metadata cannot be stored without pickle
            (only SB3's ``MlpPolicy`` with a standard activation, and JSON metadata, can).
        """
        reserved = ("format", "version", "plant", "observation_dim", "metadata")
        settings = {"plant": self.plant_name, **{k: v for k, v in self.metadata.items() if k not in reserved}}
        normalization = None
        if self.obs_mean is not None and self.obs_var is not None:
            normalization = {"mean": self.obs_mean, "var": self.obs_var, "epsilon": self.epsilon, "clip": self.clip}
        return save_trigger_archive(path, self.model, settings, normalization)

    def __repr__(self) -> str:
        return f"LearnedTrigger({self.plant_name!r}, {self.describe()})"
