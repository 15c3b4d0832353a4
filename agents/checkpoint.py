"""Atomic, pickle-free training checkpoints: the model (with its optimizer), the normalization statistics and the run state.

A checkpoint is one zip archive written through a temporary file and ``os.replace``, so an
interrupted write never leaves a broken file, and read without unpickling anything
(:mod:`etc_gym.agents.serialization`: ``checkpoint.json`` with the PPO settings, counters and
the :class:`RunState`; ``policy.npz``, ``optimizer.npz``, ``normalization.npz``,
``resume.npz``).  A checkpoint of the old format (``state.json`` + SB3 ``model.zip``) holds
pickled data and is refused unless ``allow_pickle=True`` (only for files you trust).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from etc_gym.agents.hyperparams.base import PPOHyperparams
from etc_gym.agents.serialization import (
    TriggerFileError,
    load_checkpoint_archive,
    read_checkpoint_run_state,
    save_checkpoint_archive,
)
from etc_gym.checks import non_negative_number, real_number
from etc_gym.errors import InvalidInputError
from etc_gym.moved import module_getattr

__all__ = [
    "RunState",
    "Checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "read_run_state",
    "CURVE_FIELDS",
]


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
    """A checkpoint read back: the PPO model bound to the training env, the run state and the statistics."""

    model: Any
    state: RunState
    normalization: dict[str, np.ndarray]


def save_checkpoint(path: Path | str, model: Any, vec_normalize: Any, state: RunState) -> Path:
    """Write a checkpoint atomically.

    :param path: destination file.
    :param model: the PPO model.
    :param vec_normalize: the ``VecNormalize`` wrapper of the training env (or None).
    :param state: the run state.
    """
    return save_checkpoint_archive(path, model, vec_normalize, state.to_dict())


CURVE_FIELDS = (
    "timesteps",
    "train_seconds",
    "train_episode_return",
    "score",
    "updates_mean",
    "inter_event_mean",
    "inter_event_min",
    "failures",
    "violation_rate",
    "cost_ratio_mean",
)
"""Columns of ``learning_curve.csv`` (one row per evaluation on the validation states)."""
_CURVE_EXTRA = ("eval_seconds", "best")  # kept in the run state, not in the CSV

_RUN_STATE_TYPES: dict[str, tuple[type, ...]] = {
    "plant": (str,),
    "seed": (int,),
    "hyperparams": (dict,),
    "curve": (list,),
    "best_key": (list, type(None)),
    "best_timesteps": (int, type(None)),
    "next_eval": (int,),
    "next_checkpoint": (int,),
    "train_seconds": (int, float),
    "sessions": (int,),
}


def _finite_number(value: Any) -> bool:
    """A finite number of a JSON file (not a boolean; an integer too large for a float is not one)."""
    try:
        real_number(value, "value")
    except InvalidInputError:
        return False
    return True


def _curve_problem(curve: list[Any]) -> str | None:
    """Why ``curve`` is not a learning curve of this package (None when it is one)."""
    allowed = (*CURVE_FIELDS, *_CURVE_EXTRA)
    for i, point in enumerate(curve):
        if not isinstance(point, dict):
            return f"'curve'[{i}] must be an object"
        unknown = sorted(map(str, set(point) - set(allowed)))
        if unknown:
            return f"'curve'[{i}] has unknown fields {unknown[:8]}; allowed: {list(allowed)}"
        if not isinstance(point.get("timesteps"), int) or isinstance(point.get("timesteps"), bool):
            return f"'curve'[{i}] lacks its integer 'timesteps'"
        for key, value in point.items():
            if key == "best":
                if not isinstance(value, bool):
                    return f"'curve'[{i}].best must be true or false"
            elif value is not None and not _finite_number(value):
                return f"'curve'[{i}].{key} must be a finite number or null, got {str(value)[:40]!r}"
    return None


def _run_state(data: dict[str, Any], path: Path | str) -> RunState:
    where = f"{path}: the run state"
    names = {f.name for f in fields(RunState)}
    unknown = sorted(map(str, set(data) - names))
    if unknown:
        raise TriggerFileError(f"{where} has unknown keys {unknown[:8]}; allowed: {sorted(names)}")
    for key in ("plant", "seed", "hyperparams"):
        if key not in data:
            raise TriggerFileError(f"{where} lacks {key!r}")
    for key, value in data.items():
        allowed = _RUN_STATE_TYPES[key]
        if isinstance(value, bool) or not isinstance(value, allowed):
            raise TriggerFileError(
                f"{where}: {key!r} has type {type(value).__name__}; expected {' or '.join(t.__name__ for t in allowed)}"
            )
    for key, low in (("seed", 0), ("next_eval", 0), ("next_checkpoint", 0), ("sessions", 1), ("best_timesteps", 0)):
        if data.get(key) is not None and data[key] < low:
            raise TriggerFileError(f"{where}: {key!r} must be at least {low}, got {data[key]}")
    if "train_seconds" in data:
        non_negative_number(data["train_seconds"], f"{where}: 'train_seconds'", error=TriggerFileError)
    best_key = data.get("best_key")
    if best_key is not None and (len(best_key) != 2 or not all(map(_finite_number, best_key))):
        raise TriggerFileError(f"{where}: 'best_key' must be null or two finite numbers")
    problem = _curve_problem(data.get("curve", []))
    if problem is not None:
        raise TriggerFileError(f"{where}: {problem}")
    try:
        hyperparams = PPOHyperparams.from_dict(data["hyperparams"])
    except (ValueError, TypeError) as exc:
        raise TriggerFileError(f"{where}: 'hyperparams' {exc}") from None
    if hyperparams.plant != data["plant"]:
        raise TriggerFileError(
            f"{where}: 'hyperparams' are for plant {hyperparams.plant!r}, the run for {data['plant']!r}"
        )
    return RunState(**data)


def read_run_state(path: Path | str, *, allow_pickle: bool = False) -> RunState:
    """The run state of a checkpoint, without building the model (checks the file before any work).

    Every field is type- and range-checked: the counters, the learning curve (known fields,
    finite numbers), the best score, and the hyperparameters (every field of
    :class:`~etc_gym.agents.hyperparams.PPOHyperparams`, no unknown one).

    :raises TriggerFileError: missing, corrupt, malformed, or holding pickled data (without ``allow_pickle``).
    """
    return _run_state(read_checkpoint_run_state(path, allow_pickle=allow_pickle), path)


def load_checkpoint(
    path: Path | str, env: Any, *, allow_pickle: bool = False, tensorboard_log: str | None = None, verbose: int = 0
) -> Checkpoint:
    """Rebuild the PPO model of a checkpoint on the training env ``env`` (its ``VecNormalize`` gets the statistics).

    Equivalent to SB3's ``PPO.load(path, env)`` resume (weights, Adam state, counters, schedules,
    re-seeded with the run's seed, env reset at the next ``learn``), without unpickling.

    :param allow_pickle: also accept an old-format checkpoint (SB3 ``model.zip`` inside).  **Only for
        files you trust**: it unpickles.
    :raises TriggerFileError: missing, corrupt, malformed, pickled (without the opt-in), or made for another env.
    """
    archive = load_checkpoint_archive(
        path, env, allow_pickle=allow_pickle, tensorboard_log=tensorboard_log, verbose=verbose
    )
    return Checkpoint(
        model=archive.model, state=_run_state(archive.run_state, path), normalization=archive.normalization
    )


__getattr__ = module_getattr(__name__)  # the names that moved away warn and resolve (etc_gym.moved.MOVED)
