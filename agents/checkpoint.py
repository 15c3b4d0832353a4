"""Atomic training checkpoints: the model (with its optimizer), the normalization statistics and the run state.

A checkpoint is one zip archive written through a temporary file and ``os.replace``
(:func:`etc_gym.agents.trigger.write_archive`), so an interrupted write never leaves a broken file:

* ``model.zip``: ``PPO.save`` output (policy, value function, Adam state, ``num_timesteps``);
* ``normalization.npz``: ``VecNormalize`` observation and return statistics;
* ``state.json``: the :class:`RunState` (learning curve, best score, next evaluation step,
  training seconds so far) and the hyperparameters.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from etc_gym.agents.trigger import TriggerFileError, read_archive, write_archive

__all__ = ["RunState", "Checkpoint", "save_checkpoint", "load_checkpoint", "restore_normalization", "CHECKPOINT_FORMAT"]

CHECKPOINT_FORMAT = "etc-gym-ppo-checkpoint"


@dataclass
class RunState:
    """What a training run must remember across an interruption.

    :param plant: plant name.
    :param seed: training seed.
    :param hyperparams: :meth:`PPOHyperparams.to_dict` of the run.
    :param curve: learning-curve points, one dict per evaluation.
    :param best_key: ``[failures, -score]`` of the best evaluation so far (lower is better).
    :param best_timesteps: timesteps of that evaluation.
    :param next_eval: timesteps at which the next evaluation is due.
    :param next_checkpoint: timesteps at which the next checkpoint is due.
    :param train_seconds: wall-clock seconds spent in training so far (all sessions).
    :param sessions: number of training sessions (1 + number of resumes).
    """

    plant: str
    seed: int
    hyperparams: dict[str, Any]
    curve: list[dict[str, Any]] = field(default_factory=list)
    best_key: list[float] | None = None
    best_timesteps: int | None = None
    next_eval: int = 0
    next_checkpoint: int = 0
    train_seconds: float = 0.0
    sessions: int = 1

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (non-finite floats become None)."""

        def clean(value: Any) -> Any:
            if isinstance(value, dict):
                return {k: clean(v) for k, v in value.items()}
            if isinstance(value, list):
                return [clean(v) for v in value]
            if isinstance(value, float) and not math.isfinite(value):
                return None
            return value

        return clean(asdict(self))


@dataclass
class Checkpoint:
    """A checkpoint read back: the model bytes (for ``PPO.load``), statistics and run state."""

    model_bytes: bytes
    normalization: dict[str, np.ndarray]
    state: RunState


def save_checkpoint(path: Path | str, model: Any, vec_normalize: Any, state: RunState) -> Path:
    """Write a checkpoint atomically.

    :param path: destination file.
    :param model: the PPO model.
    :param vec_normalize: the ``VecNormalize`` wrapper of the training env (or None).
    :param state: the run state.
    """
    model_bytes = io.BytesIO()
    model.save(model_bytes)
    members = {
        "state.json": json.dumps({"format": CHECKPOINT_FORMAT, **state.to_dict()}, indent=1).encode(),
        "model.zip": model_bytes.getvalue(),
    }
    if vec_normalize is not None:
        buffer = io.BytesIO()
        np.savez(
            buffer,
            obs_mean=vec_normalize.obs_rms.mean,
            obs_var=vec_normalize.obs_rms.var,
            obs_count=np.array(vec_normalize.obs_rms.count),
            ret_mean=vec_normalize.ret_rms.mean,
            ret_var=vec_normalize.ret_rms.var,
            ret_count=np.array(vec_normalize.ret_rms.count),
        )
        members["normalization.npz"] = buffer.getvalue()
    return write_archive(path, members)


def load_checkpoint(path: Path | str) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    :raises TriggerFileError: if the file is missing or corrupt.
    """
    members = read_archive(path, required=("state.json", "model.zip"))
    try:
        data = json.loads(members["state.json"])
        if data.pop("format", None) != CHECKPOINT_FORMAT:
            raise ValueError("not a training checkpoint")
        state = RunState(**data)
        normalization: dict[str, np.ndarray] = {}
        if "normalization.npz" in members:
            with np.load(io.BytesIO(members["normalization.npz"])) as stats:
                normalization = {k: stats[k] for k in stats.files}
    except (ValueError, TypeError, KeyError, OSError) as exc:
        raise TriggerFileError(f"{path} is not a readable training checkpoint ({exc})") from exc
    return Checkpoint(model_bytes=members["model.zip"], normalization=normalization, state=state)


def restore_normalization(vec_normalize: Any, stats: dict[str, np.ndarray]) -> None:
    """Put checkpointed statistics back into a ``VecNormalize`` wrapper."""
    if not stats:
        return
    vec_normalize.obs_rms.mean = stats["obs_mean"].copy()
    vec_normalize.obs_rms.var = stats["obs_var"].copy()
    vec_normalize.obs_rms.count = float(stats["obs_count"])
    vec_normalize.ret_rms.mean = stats["ret_mean"].copy()
    vec_normalize.ret_rms.var = stats["ret_var"].copy()
    vec_normalize.ret_rms.count = float(stats["ret_count"])
