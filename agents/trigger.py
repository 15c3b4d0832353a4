"""A trained PPO trigger as a policy like any analytic rule, and its one-file save format.

A trigger file is a zip archive written atomically (temporary file in the same folder, then
``os.replace``) holding:

* ``trigger.json``: format name and version, plant, observation size, training settings;
* ``model.zip``: the Stable-Baselines3 PPO model (``PPO.save``);
* ``normalization.npz``: the observation statistics of ``VecNormalize`` (mean, variance,
  epsilon, clip), absent when the model was trained without observation normalization.

:func:`load_trigger` reads it back into a :class:`LearnedTrigger`, whose ``predict`` takes raw
observations (as the env and the analytic rules of :mod:`etc_gym.baselines` see them) and applies the
normalization inside.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from stable_baselines3 import PPO

from etc_gym.atomic import atomic_write_bytes
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import get_plant

if TYPE_CHECKING:
    from etc_gym.agents.shielded import ShieldedTrigger

__all__ = [
    "TRIGGER_FORMAT",
    "TRIGGER_FORMAT_VERSION",
    "DECISIONS",
    "HAZARD_THRESHOLD",
    "TriggerFileError",
    "LearnedTrigger",
    "load_trigger",
    "write_archive",
    "read_archive",
]

TRIGGER_FORMAT = "etc-gym-ppo-trigger"
TRIGGER_FORMAT_VERSION = 1
DECISIONS = ("hazard", "argmax", "sample")
"""How the stochastic policy is turned into a trigger (see :class:`LearnedTrigger`)."""
HAZARD_THRESHOLD = math.log(2.0)
"""Integrated hazard at which the ``"hazard"`` trigger fires: the median hold time."""


class TriggerFileError(ValueError):
    """A trigger or checkpoint file is missing, corrupt, or made for another plant."""


def write_archive(path: Path | str, members: Mapping[str, bytes]) -> Path:
    """Atomically write a zip archive of named byte strings."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return atomic_write_bytes(path, buffer.getvalue())


def read_archive(path: Path | str, required: tuple[str, ...]) -> dict[str, bytes]:
    """Every member of the zip archive at ``path``.

    :raises TriggerFileError: if the file is missing, not a zip archive, or lacks a required member.
    """
    path = Path(path)
    if not path.exists():
        raise TriggerFileError(f"no such file: {path}")
    if not path.is_file():
        raise TriggerFileError(f"{path} is not a file")
    try:
        with zipfile.ZipFile(path) as archive:
            members = {name: archive.read(name) for name in archive.namelist()}
    except (zipfile.BadZipFile, OSError, EOFError, zipfile.LargeZipFile) as exc:
        raise TriggerFileError(f"{path} is not a readable trigger file (corrupt or not a zip archive): {exc}") from exc
    missing = [name for name in required if name not in members]
    if missing:
        raise TriggerFileError(f"{path} is not an etc-gym trigger file: it lacks {missing}")
    return members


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
            raise ValueError(f"decision must be one of {DECISIONS}, got {decision!r}")
        if not isinstance(plant, Plant):
            raise TypeError(f"plant must be an etc_gym Plant, got {type(plant).__name__}")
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
        self.train_dt = float(plant.task.dt if train_dt is None else train_dt)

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
        """The observation as the network saw it in training (float32)."""
        obs = np.asarray(observation, dtype=np.float64)
        if self.obs_mean is not None and self.obs_var is not None:
            obs = np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon), -self.clip, self.clip)
        return obs.astype(np.float32)

    def update_probability(self, observation: np.ndarray) -> np.ndarray:
        """The policy's probability of updating at each raw observation of a batch ``(B, d)``, ``(B,)``."""
        with torch.no_grad():
            dist = self.model.policy.get_distribution(torch.as_tensor(self.normalize(observation)))
            return dist.distribution.probs[:, 1].numpy().astype(np.float64)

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
        :returns: actions and the new state.
        :raises ValueError: if the observation does not have shape ``(d,)`` or ``(B, d)``.
        """
        obs = np.asarray(observation)
        d = self.observation_dim
        if obs.ndim not in (1, 2) or obs.shape[-1] != d:
            raise ValueError(
                f"ppo trigger for plant {self.plant_name!r}: observation must have shape ({d},) or (B, {d}), "
                f"got {obs.shape}"
            )
        batch = obs.reshape(-1, d)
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
        """Write the trigger to one file, atomically; returns the path."""
        model_bytes = io.BytesIO()
        self.model.save(model_bytes)
        meta = {
            "format": TRIGGER_FORMAT,
            "version": TRIGGER_FORMAT_VERSION,
            "plant": self.plant_name,
            "observation_dim": self.observation_dim,
            **{k: v for k, v in self.metadata.items() if k not in ("format", "version", "plant", "observation_dim")},
        }
        members = {"trigger.json": json.dumps(meta, indent=2).encode(), "model.zip": model_bytes.getvalue()}
        if self.obs_mean is not None and self.obs_var is not None:
            buffer = io.BytesIO()
            np.savez(buffer, mean=self.obs_mean, var=self.obs_var, epsilon=self.epsilon, clip=self.clip)
            members["normalization.npz"] = buffer.getvalue()
        return write_archive(path, members)

    def __repr__(self) -> str:
        return f"LearnedTrigger({self.plant_name!r}, {self.describe()})"


def _load_ppo(data: bytes, source: Path) -> Any:
    try:
        return PPO.load(io.BytesIO(data), device="cpu")
    except Exception as exc:  # SB3 raises many kinds of errors for a damaged archive
        raise TriggerFileError(
            f"{source}: the PPO model inside cannot be loaded ({type(exc).__name__}: {exc})"
        ) from exc


def check_compatible(observation_dim: int, trained_for: str, plant: Plant, source: Path) -> None:
    """Raise :class:`TriggerFileError` if a model made for ``trained_for`` cannot act on ``plant``."""
    expected = 2 * plant.n + 4
    if observation_dim != expected or (trained_for and trained_for != plant.name):
        raise TriggerFileError(
            f"{source} was trained for plant {trained_for or '?'!r} (observations of {observation_dim} entries); "
            f"it cannot act on plant {plant.name!r} (observations of {expected} entries)"
        )


def load_trigger(
    path: Path | str, plant: Plant | None = None, decision: str = "hazard", seed: int = 0, shield: bool = True
) -> LearnedTrigger | ShieldedTrigger:
    """Load a trigger saved by :meth:`LearnedTrigger.save` (or a plain SB3 PPO ``.zip``, without normalization).

    :param path: the trigger file.
    :param plant: the plant the trigger must act on: a trigger trained for another plant (or
        another observation size) is refused.  None: the plant named in the file, looked up in
        :data:`etc_gym.plants.REGISTRY`.
    :param decision: ``"hazard"``, ``"argmax"`` or ``"sample"`` (see :class:`LearnedTrigger`).
    :param seed: seed of the ``"sample"`` draws.
    :param shield: a trigger trained behind the shield (``shield_rho`` in its file) comes back
        behind the same shield (:class:`~etc_gym.agents.shielded.ShieldedTrigger`); False gives
        the bare learned trigger.
    :raises TriggerFileError: if the file is missing, corrupt, or incompatible with ``plant``.
    """
    path = Path(path)
    members = read_archive(path, required=())
    if "trigger.json" not in members:
        if "data" in members and "policy.pth" in members:  # a plain SB3 model archive
            if plant is None:
                raise TriggerFileError(f"{path} is a plain SB3 model: say which plant it acts on")
            model = _load_ppo(path.read_bytes(), path)
            check_compatible(int(model.observation_space.shape[0]), "", plant, path)
            return LearnedTrigger(model, plant, metadata={"source": "sb3"}, decision=decision, seed=seed)
        raise TriggerFileError(f"{path} is not an etc-gym trigger file (no trigger.json inside)")
    try:
        meta = json.loads(members["trigger.json"])
        if meta.get("format") != TRIGGER_FORMAT:
            raise ValueError(f"format is {meta.get('format')!r}, expected {TRIGGER_FORMAT!r}")
        trained_for = str(meta["plant"])
        observation_dim = int(meta["observation_dim"])
    except (ValueError, KeyError, TypeError) as exc:
        raise TriggerFileError(f"{path}: trigger.json is corrupt ({exc})") from exc
    if meta.get("version", 0) > TRIGGER_FORMAT_VERSION:
        raise TriggerFileError(f"{path} was written by a newer etc-gym (format version {meta['version']})")
    if plant is None:
        try:
            plant = get_plant(trained_for)
        except ValueError as exc:
            raise TriggerFileError(f"{path} acts on plant {trained_for!r}, which is not known here: {exc}") from exc
    check_compatible(observation_dim, trained_for, plant, path)
    if "model.zip" not in members:
        raise TriggerFileError(f"{path} is corrupt: it lacks model.zip")
    model = _load_ppo(members["model.zip"], path)
    if int(model.observation_space.shape[0]) != observation_dim:
        raise TriggerFileError(f"{path} is corrupt: the model's observation size disagrees with trigger.json")
    norm: dict[str, Any] = {}
    if "normalization.npz" in members:
        try:
            with np.load(io.BytesIO(members["normalization.npz"])) as stats:
                norm = {
                    "obs_mean": stats["mean"],
                    "obs_var": stats["var"],
                    "epsilon": float(stats["epsilon"]),
                    "clip": float(stats["clip"]),
                }
        except Exception as exc:
            raise TriggerFileError(f"{path}: normalization.npz is corrupt ({exc})") from exc
        if norm["obs_mean"].shape != (observation_dim,):
            raise TriggerFileError(f"{path} is corrupt: normalization statistics have the wrong size")
    trigger = LearnedTrigger(model, plant, metadata=meta, decision=decision, seed=seed, **norm)
    if shield and meta.get("shield_rho") is not None:
        from etc_gym.agents.shielded import ShieldedTrigger  # the shield module imports this one

        return ShieldedTrigger(trigger, rho=float(meta["shield_rho"]))
    return trigger
