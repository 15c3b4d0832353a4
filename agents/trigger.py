"""A trained PPO trigger as a policy like any analytic rule, and its one-file save format.

A trigger file is a zip archive written atomically that loading cannot turn into code
(:mod:`etc_gym.agents.serialization`): ``trigger.json`` (format, version, plant, observation
space, network settings, training metadata), ``policy.npz`` (the network weights) and
``normalization.npz`` (the observation statistics of ``VecNormalize``, absent when the model
was trained without observation normalization).  No member is pickled; PPO is rebuilt from
the settings.

:func:`load_trigger` reads it back into a :class:`LearnedTrigger`, whose ``predict`` takes raw
observations (as the env and the analytic rules of :mod:`etc_gym.baselines` see them) and applies the
normalization inside.  Files holding pickled data (a plain SB3 ``.zip``, a trigger file of
etc-gym 0.1 with its ``model.zip``) are refused unless ``allow_pickle=True``, which is only for
files you trust; :func:`convert_trigger` turns an old trigger file into the new format once.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from etc_gym.agents.serialization import (
    DEFAULT_MAX_MEMBER_BYTES,
    DEFAULT_MAX_TOTAL_BYTES,
    FORMAT_VERSION,
    TRIGGER_FORMAT,
    OldTriggerFile,
    TriggerFileError,
    describe_old_trigger,
    load_trigger_archive,
    normalization_from_vec_normalize,
    save_trigger_archive,
)
from etc_gym.checks import positive_number
from etc_gym.envs.observation import finite_observations
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import get_plant

if TYPE_CHECKING:
    from etc_gym.agents.events import EventLevelTrigger
    from etc_gym.agents.shielded import ShieldedTrigger

__all__ = [
    "TRIGGER_FORMAT",
    "TRIGGER_FORMAT_VERSION",
    "DECISIONS",
    "HAZARD_THRESHOLD",
    "TriggerFileError",
    "LearnedTrigger",
    "load_trigger",
    "convert_trigger",
    "check_conversion",
    "check_compatible",
]

TRIGGER_FORMAT_VERSION = FORMAT_VERSION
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


def check_compatible(
    observation_dim: int,
    trained_for: str,
    plant: Plant,
    source: Path,
    actions: int = 2,
    expected_actions: int = 2,
    extra_inputs: int = 0,
) -> None:
    """Raise :class:`TriggerFileError` if a model made for ``trained_for`` cannot act on ``plant``
    (or has another number of actions than ``expected_actions``: 2 for a per-check trigger, the
    number of holds for an event-level one; ``extra_inputs`` entries after the plant's observation:
    an event-level trigger's lookahead features)."""
    if actions != expected_actions:
        what = "2 (hold, update)" if expected_actions == 2 else f"{expected_actions} (one per hold of its metadata)"
        raise TriggerFileError(f"{source}: the model has {actions} actions; this trigger has {what}")
    expected = 2 * plant.n + 4 + extra_inputs
    if observation_dim != expected or (trained_for and trained_for != plant.name):
        raise TriggerFileError(
            f"{source} was trained for plant {trained_for or '?'!r} (observations of {observation_dim} entries); "
            f"it cannot act on plant {plant.name!r} (observations of {expected} entries)"
        )


def load_trigger(
    path: Path | str,
    plant: Plant | None = None,
    *,
    allow_pickle: bool = False,
    decision: str = "hazard",
    seed: int = 0,
    shield: bool = True,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> LearnedTrigger | ShieldedTrigger | EventLevelTrigger:
    """Load a trigger saved by :meth:`LearnedTrigger.save`; loading executes no code from the file.

    :param path: the trigger file.
    :param plant: the plant the trigger must act on: a trigger trained for another plant (or
        another observation size) is refused.  None: the plant named in the file, looked up in
        :data:`etc_gym.plants.REGISTRY` (a plain SB3 model names none: then ``plant`` is required).
    :param allow_pickle: also open files holding pickled data: a plain SB3 PPO ``.zip`` or a
        trigger file of the old format (``model.zip`` inside).  **Only for files you trust**:
        unpickling runs whatever code the file contains.
    :param decision: ``"hazard"``, ``"argmax"`` or ``"sample"`` (see :class:`LearnedTrigger`).
    :param seed: seed of the ``"sample"`` draws.
    :param shield: a trigger trained behind the shield (``shield_rho`` in its file) comes back
        behind the same shield (:class:`~etc_gym.agents.shielded.ShieldedTrigger`); False gives
        the bare learned trigger.  An event-level trigger (``decisions="event"`` in its file)
        always comes back as the per-check :class:`~etc_gym.agents.events.EventLevelTrigger`
        behind its shield.
    :param max_member_bytes: largest uncompressed member accepted (checked before decompression).
    :param max_total_bytes: largest uncompressed total accepted.
    :raises TriggerFileError: if the file is missing, corrupt, malformed, holds pickled data
        (:class:`~etc_gym.agents.serialization.PickleRefusedError`, without ``allow_pickle``),
        is too large, or is incompatible with ``plant``.
    """
    path = Path(path)
    archive = load_trigger_archive(
        path, allow_pickle=allow_pickle, max_member_bytes=max_member_bytes, max_total_bytes=max_total_bytes
    )
    if plant is None:
        if archive.plant is None:
            raise TriggerFileError(f"{path} is a plain SB3 model: say which plant it acts on")
        try:
            plant = get_plant(archive.plant)
        except ValueError as exc:
            raise TriggerFileError(f"{path} acts on plant {archive.plant!r}, which is not known here: {exc}") from exc
    event_level = archive.metadata.get("decisions") == "event"
    holds = None
    if event_level:
        holds = archive.metadata.get("fractions" if archive.metadata.get("hold_mode") == "fraction" else "hold_steps")
        if not isinstance(holds, list) or not holds:
            raise TriggerFileError(f"{path}: an event-level trigger must list its holds (hold_steps or fractions)")
    check_compatible(
        archive.observation_dim,
        archive.plant or "",
        plant,
        path,
        int(archive.model.action_space.n),
        expected_actions=len(holds) if holds else 2,
        extra_inputs=len(holds) if holds and archive.metadata.get("lookahead") else 0,
    )
    norm: dict[str, Any] = {}
    if archive.normalization is not None:
        stats = archive.normalization
        norm = {"obs_mean": stats["mean"], "obs_var": stats["var"], "epsilon": stats["epsilon"], "clip": stats["clip"]}
    metadata = {"source": "sb3", **archive.metadata} if archive.source == "sb3-pickle" else archive.metadata
    trigger = LearnedTrigger(archive.model, plant, metadata=metadata, decision=decision, seed=seed, **norm)
    if event_level:  # one decision per update: a per-check trigger behind its shield
        from etc_gym.agents.events import event_trigger_from_metadata  # that module imports this one

        return event_trigger_from_metadata(trigger)
    if shield and metadata.get("shield_rho") is not None:
        from etc_gym.agents.shielded import ShieldedTrigger  # the shield module imports this one

        return ShieldedTrigger(trigger, rho=float(metadata["shield_rho"]))
    return trigger


def convert_trigger(
    old_path: Path | str,
    new_path: Path | str,
    *,
    plant: Plant | None = None,
    vecnormalize: Path | str | None = None,
) -> Path:
    """Convert once a trusted pickled trigger to the pickle-free format; returns the new file's path.

    Two kinds of old file are converted: an etc-gym trigger file of the old format (``model.zip``
    inside; it names its plant), and a plain SB3 PPO ``.zip`` such as the ``best_model.zip`` an
    RL Zoo run writes, for which ``plant`` is required and ``vecnormalize`` gives the zoo's
    ``vecnormalize.pkl`` (the observation statistics the policy was trained with; without it
    the policy sees raw observations).

    **This unpickles the old files** (SB3's ``PPO.load`` inside, ``pickle`` for the statistics):
    run it only on files you trust, e.g. ones you trained yourself.  Every argument is checked
    first (:func:`check_conversion`, which unpickles nothing), so a wrong plant, a missing
    ``plant`` or a ``vecnormalize`` for a file that needs none is refused before any unpickling.
    The new file is checked by
    loading it back (without pickle) and comparing the network's outputs on a batch of
    observations; it then opens anywhere without ``allow_pickle``.

    :raises TriggerFileError: the old file is neither kind, is unreadable, does not fit ``plant``,
        or ``vecnormalize`` is not a VecNormalize file of the same observation size.
    """
    old_path, new_path = Path(old_path), Path(new_path)
    check_conversion(old_path, new_path, plant=plant, vecnormalize=vecnormalize)  # before anything is unpickled
    old = load_trigger_archive(old_path, allow_pickle=True)
    if old.source == "legacy-pickle":
        if plant is not None and plant.name != old.plant:
            raise TriggerFileError(f"{old_path} is a trigger for plant {old.plant!r}, not {plant.name!r}")
        settings = {"plant": old.plant, **old.metadata, "converted_from": "etc-gym trigger file with model.zip"}
        normalization = old.normalization
    elif old.source == "sb3-pickle" and plant is not None:
        check_compatible(old.observation_dim, "", plant, old_path, int(old.model.action_space.n))
        normalization = None if vecnormalize is None else _vecnormalize_statistics(Path(vecnormalize), old)
        settings = {"plant": plant.name, "source": "sb3", "converted_from": f"plain SB3 model {old_path.name}"}
    else:  # the file changed since it was checked
        raise TriggerFileError(f"{old_path} changed while it was converted; nothing written")
    save_trigger_archive(new_path, old.model, settings, normalization)
    new = load_trigger_archive(new_path)
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(64, old.observation_dim)).astype(np.float32))
    with torch.no_grad():
        same = torch.equal(
            old.policy.get_distribution(obs).distribution.logits, new.policy.get_distribution(obs).distribution.logits
        )
    if not same:
        new_path.unlink(missing_ok=True)
        raise TriggerFileError(f"converting {old_path} changed the network's outputs; no file written")
    return new_path


def check_conversion(
    old_path: Path | str,
    new_path: Path | str,
    *,
    plant: Plant | None = None,
    vecnormalize: Path | str | None = None,
) -> OldTriggerFile:
    """Check the arguments of :func:`convert_trigger` without unpickling anything; returns what the
    old file is (its kind, plant and sizes as its readable settings state, and what converting it
    unpickles).

    :raises TriggerFileError: the new file is the old one, the old file is already pickle-free or
        neither kind, another plant than ``plant`` (or sized for another plant), a plain SB3 model
        without ``plant``, a ``vecnormalize`` for a file that carries its own normalization, or a
        ``vecnormalize`` that is not a file.
    """
    old_path, new_path = Path(old_path), Path(new_path)
    if new_path.resolve() == old_path.resolve():
        raise TriggerFileError(f"convert-trigger writes a new file: {new_path} is the old one (choose another name)")
    info = describe_old_trigger(old_path)
    if info.kind == "safe":
        raise TriggerFileError(f"{old_path} is already a pickle-free etc-gym trigger file; nothing to convert")
    if info.kind == "legacy":
        if plant is not None and plant.name != info.plant:
            raise TriggerFileError(f"{old_path} is a trigger for plant {info.plant!r}, not {plant.name!r}")
        if vecnormalize is not None:
            raise TriggerFileError(f"{old_path} carries its own normalization: give no vecnormalize file")
        return info
    if plant is None:
        raise TriggerFileError(f"{old_path} is a plain SB3 model: say which plant it acts on (plant=, --plant)")
    if info.observation_dim is not None:
        check_compatible(info.observation_dim, "", plant, old_path, 2 if info.action_n is None else info.action_n)
    if vecnormalize is not None and not Path(vecnormalize).is_file():
        raise TriggerFileError(f"no such VecNormalize file: {vecnormalize}")
    return info


def _vecnormalize_statistics(path: Path, archive: Any) -> dict | None:
    """The observation statistics of a trusted SB3 ``VecNormalize`` pickle (None if it does not normalize observations)."""
    import pickle

    from stable_baselines3.common.vec_env import VecNormalize

    if not path.is_file():
        raise TriggerFileError(f"no such VecNormalize file: {path}")
    try:
        with path.open("rb") as f:
            vec_normalize = pickle.load(f)  # trusted by the caller: that is what this function is for
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise TriggerFileError(f"{path} is not a readable VecNormalize file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(vec_normalize, VecNormalize):
        raise TriggerFileError(f"{path} holds a {type(vec_normalize).__name__}, not an SB3 VecNormalize")
    stats = normalization_from_vec_normalize(vec_normalize)
    if stats is not None and np.shape(stats["mean"]) != (archive.observation_dim,):
        raise TriggerFileError(
            f"{path} normalizes observations of shape {np.shape(stats['mean'])}, the model takes ({archive.observation_dim},)"
        )
    return stats
