"""The one-file trigger format: :func:`load_trigger`, :func:`convert_trigger` and their checks.

A trigger file is a zip archive written atomically that loading cannot turn into code
(:mod:`etc_gym.agents.serialization`): ``trigger.json`` (format, version, plant, observation
space, network settings, training metadata), ``policy.npz`` (the network weights) and
``normalization.npz`` (the observation statistics of ``VecNormalize``, absent when the model
was trained without observation normalization).  No member is pickled; PPO is rebuilt from
the settings.

:func:`load_trigger` reads it back into a :class:`~etc_gym.agents.learned.LearnedTrigger` (behind
the shield it was trained with, or as the per-check event-level trigger, as its metadata say).
Files holding pickled data (a plain SB3 ``.zip``, a trigger file of etc-gym 0.1 with its
``model.zip``) are refused unless ``allow_pickle=True``, which is only for files you trust;
:func:`convert_trigger` turns an old trigger file into the new format once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from etc_gym.agents.events import EventLevelTrigger, event_trigger_from_metadata
from etc_gym.agents.learned import LearnedTrigger
from etc_gym.agents.serialization import (
    DEFAULT_MAX_MEMBER_BYTES,
    DEFAULT_MAX_TOTAL_BYTES,
    FORMAT_VERSION,
    OldTriggerFile,
    TriggerFileError,
    describe_old_trigger,
    load_trigger_archive,
    normalization_from_vec_normalize,
    save_trigger_archive,
)
from etc_gym.agents.shielded import ShieldedTrigger
from etc_gym.moved import module_getattr
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import get_plant

__all__ = [
    "TRIGGER_FORMAT_VERSION",
    "load_trigger",
    "convert_trigger",
    "check_conversion",
    "check_compatible",
]

TRIGGER_FORMAT_VERSION = FORMAT_VERSION
"""The newest version of the trigger file format this code writes and reads."""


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
        extra_inputs=(len(holds) if holds and archive.metadata.get("lookahead") is True else 0)
        + int(bool(holds) and archive.metadata.get("certified_feature") is True),
    )
    norm: dict[str, Any] = {}
    if archive.normalization is not None:
        stats = archive.normalization
        norm = {"obs_mean": stats["mean"], "obs_var": stats["var"], "epsilon": stats["epsilon"], "clip": stats["clip"]}
    metadata = {"source": "sb3", **archive.metadata} if archive.source == "sb3-pickle" else archive.metadata
    trigger = LearnedTrigger(archive.model, plant, metadata=metadata, decision=decision, seed=seed, **norm)
    if event_level:  # one decision per update: a per-check trigger behind its shield
        return event_trigger_from_metadata(trigger)
    if shield and metadata.get("shield_rho") is not None:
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


__getattr__ = module_getattr(__name__)  # the names that moved away warn and resolve (etc_gym.moved.MOVED)
