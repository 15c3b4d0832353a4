"""The trigger file: a policy and its normalization for inference (save, load, the pickled formats
behind the opt-in, conversion).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from etc_gym.agents.serialization.errors import SafeArchiveError, SchemaError
from etc_gym.agents.serialization.safe_zip import (
    DEFAULT_MAX_MEMBER_BYTES,
    DEFAULT_MAX_TOTAL_BYTES,
    _atomic_write,
    _check_path,
    _check_sizes,
    _content_pickle_reason,
    _list_names,
    _load_npz,
    _names,
    _open_zip,
    _pickle_reason,
    _read_zip,
    _refuse_pickle,
    _save_npz,
)
from etc_gym.agents.serialization.sb3_codec import (
    _as_policy,
    _build_policy,
    _check_network_size,
    _inference_ppo,
    _load_weights,
    _policy_kwargs_from_json,
    _policy_to_json,
    _ppo_load_trusted,
    _sb3_version,
    _spaces_from_json,
    _spaces_to_json,
    _state_dict_to_arrays,
)
from etc_gym.agents.serialization.schema import (
    FORMAT_VERSION,
    _array,
    _check_header,
    _check_metadata,
    _dump_json,
    _int,
    _key,
    _obj,
    _parse_json,
    _str,
)

TRIGGER_FORMAT = "etc-gym-ppo-trigger-safe"

TRIGGER_MEMBERS = ("trigger.json", "policy.npz", "normalization.npz")


@dataclass
class TriggerArchive:
    """A loaded trigger: ``model`` (PPO for inference, no env), its ``policy``, the settings and statistics.

    ``source`` is ``"safe"`` (this format), ``"sb3-pickle"`` or ``"legacy-pickle"`` (loaded with the opt-in).
    """

    model: Any
    policy: Any
    plant: str | None
    observation_dim: int
    settings: dict
    metadata: dict
    normalization: dict | None
    source: str = "safe"


def _trigger_normalization_arrays(norm: dict, d: int) -> dict[str, np.ndarray]:
    missing = [k for k in ("mean", "var", "epsilon", "clip") if k not in norm]
    if missing:
        raise SchemaError(f"normalization lacks {missing}; expected keys mean, var, epsilon, clip")
    arrays = {
        "mean": np.asarray(norm["mean"], dtype=np.float64),
        "var": np.asarray(norm["var"], dtype=np.float64),
        "epsilon": np.asarray(float(norm["epsilon"]), dtype=np.float64),
        "clip": np.asarray(float(norm["clip"]), dtype=np.float64),
    }
    _check_trigger_normalization(arrays, d, "normalization")
    return arrays


def _check_trigger_normalization(arrays: dict, d: int, where: str) -> dict:
    extra = sorted(set(arrays) - {"mean", "var", "epsilon", "clip"})
    if extra:
        raise SchemaError(f"{where} has unexpected arrays {_names(extra)}; allowed: mean, var, epsilon, clip")
    mean = _array(arrays, "mean", where, (d,), np.float64)
    var = _array(arrays, "var", where, (d,), np.float64)
    eps = _array(arrays, "epsilon", where, (), np.float64)
    clip = _array(arrays, "clip", where, (), np.float64)
    if np.any(var < 0):
        raise SchemaError(f"{where} 'var' has negative entries")
    if not (eps > 0 and clip > 0):
        raise SchemaError(f"{where} 'epsilon' and 'clip' must be > 0, got {float(eps)}, {float(clip)}")
    return {"mean": mean.copy(), "var": var.copy(), "epsilon": float(eps), "clip": float(clip)}


def save_trigger_archive(path: Path | str, model: Any, settings: dict, normalization: dict | None = None) -> Path:
    """Write a pickle-free trigger file atomically; returns the path.

    :param model: an SB3 PPO model or its ``ActorCriticPolicy``.
    :param settings: ``{"plant": name, ...}``; every other key is training metadata (JSON values only).
    :param normalization: ``{"mean", "var", "epsilon", "clip"}`` of the observation normalization, or None
        (see :func:`normalization_from_vec_normalize`).
    """
    settings = dict(_obj(settings, "settings"))
    plant = _str(_key(settings, "plant", "settings"), "settings 'plant'")
    metadata = dict(_obj(settings.pop("metadata", {}), "settings 'metadata'"))
    metadata.update({k: v for k, v in settings.items() if k not in ("plant", "metadata", "format", "version")})
    policy = _as_policy(model)
    spaces_json = _spaces_to_json(policy.observation_space, policy.action_space)
    meta = {
        "format": TRIGGER_FORMAT,
        "version": FORMAT_VERSION,
        "plant": plant,
        **spaces_json,
        "policy": _policy_to_json(policy),
        "sb3_version": _sb3_version(),
        "metadata": metadata,
    }
    members = {
        "trigger.json": _dump_json(meta, "trigger.json"),
        "policy.npz": _save_npz(_state_dict_to_arrays(policy.state_dict())),
    }
    if normalization is not None:
        members["normalization.npz"] = _save_npz(
            _trigger_normalization_arrays(normalization, spaces_json["observation_dim"])
        )
    return _atomic_write(path, members)


def load_trigger_archive(
    path: Path | str,
    *,
    allow_pickle: bool = False,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> TriggerArchive:
    """Load a trigger file written by :func:`save_trigger_archive` without executing code.

    :param allow_pickle: also load pickle-bearing files (a plain SB3 PPO zip, or a legacy etc-gym trigger
        with ``model.zip``) through ``PPO.load``. **Only for files you trust**: unpickling runs code.
    :raises PickleRefusedError: pickled content without the opt-in.
    :raises ArchiveTooLargeError: a member or the total would decompress past the limits.
    :raises SchemaError: a JSON field or array is malformed (the message names it and what is allowed).
    :raises SafeArchiveError: missing, not a zip, or lacking members.
    """
    path = _check_path(path)
    where = str(path)
    names = _list_names(path, where)
    reasons = [f"member {n!r} is {r}" for n in names if (r := _pickle_reason(n))]
    if reasons:
        _refuse_pickle(reasons if not allow_pickle else [], where)
        return _load_trigger_with_pickle(path, names, max_member_bytes, max_total_bytes)
    unknown = sorted(set(names) - set(TRIGGER_MEMBERS))
    if unknown:
        raise SafeArchiveError(
            f"{where}: unexpected members {_names(unknown)}; a trigger file holds only {list(TRIGGER_MEMBERS)}"
        )
    for required in ("trigger.json", "policy.npz"):
        if required not in names:
            raise SafeArchiveError(f"{where} is not a safe etc-gym trigger file: it lacks {required!r}")
    members = _read_zip(path, where, max_member_bytes, max_total_bytes)
    for name, blob in members.items():
        _refuse_pickle([r] if (r := _content_pickle_reason(name, blob)) else [], where)
    meta = _check_header(
        _parse_json(members["trigger.json"], f"{where}:trigger.json"), TRIGGER_FORMAT, f"{where}:trigger.json"
    )
    w = f"{where}:trigger.json"
    plant = _str(_key(meta, "plant", w), f"{w} 'plant'")
    obs_space, act_space = _spaces_from_json(meta, w)
    policy_kwargs = _policy_kwargs_from_json(_key(meta, "policy", w), f"{w} 'policy'")
    metadata = _obj(meta.get("metadata", {}), f"{w} 'metadata'")
    metadata = _check_metadata(metadata, f"{w} 'metadata'")
    arrays = _load_npz(members["policy.npz"], f"{where}:policy.npz", max_member_bytes, max_total_bytes)
    _check_network_size(arrays, obs_space, act_space, policy_kwargs["net_arch"], f"{where}:policy.npz")
    policy = _build_policy(obs_space, act_space, policy_kwargs)
    _load_weights(policy, arrays, f"{where}:policy.npz")
    policy.set_training_mode(False)
    norm = None
    if "normalization.npz" in members:
        stats = _load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member_bytes, max_total_bytes)
        norm = _check_trigger_normalization(stats, obs_space.shape[0], f"{where}:normalization.npz")
    return TriggerArchive(
        _inference_ppo(policy), policy, plant, int(obs_space.shape[0]), meta, dict(metadata), norm, "safe"
    )


def _load_trigger_with_pickle(path: Path, names: list[str], max_member: int, max_total: int) -> TriggerArchive:
    where = str(path)
    _check_sizes(_open_zip(path, where).infolist(), max_member, max_total, where)
    if "trigger.json" not in names:
        if "data" in names and "policy.pth" in names:
            model = _ppo_load_trusted(path)
            d = int(model.observation_space.shape[0])
            return TriggerArchive(model, model.policy, None, d, {}, {"source": "sb3"}, None, "sb3-pickle")
        raise SafeArchiveError(
            f"{where} is neither an etc-gym trigger nor an SB3 model archive (members {_names(names)})"
        )
    members = _read_zip(path, where, max_member, max_total)
    meta = _obj(_parse_json(members["trigger.json"], f"{where}:trigger.json"), f"{where}:trigger.json")
    if "model.zip" not in members:
        raise SafeArchiveError(f"{where}: legacy trigger file lacks 'model.zip'")
    _check_sizes(
        _open_zip(members["model.zip"], f"{where}:model.zip").infolist(), max_member, max_total, f"{where}:model.zip"
    )
    model = _ppo_load_trusted(io.BytesIO(members["model.zip"]))
    d = int(model.observation_space.shape[0])
    if "observation_dim" in meta and _int(meta["observation_dim"], f"{where}:trigger.json 'observation_dim'") != d:
        raise SchemaError(
            f"{where}: trigger.json 'observation_dim' disagrees with the model ({meta['observation_dim']} vs {d})"
        )
    plant = _str(_key(meta, "plant", f"{where}:trigger.json"), f"{where}:trigger.json 'plant'")
    norm = None
    if "normalization.npz" in members:
        stats = _load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member, max_total)
        norm = _check_trigger_normalization(stats, d, f"{where}:normalization.npz")
    metadata = _check_metadata(
        {k: v for k, v in meta.items() if k not in ("format", "version", "plant", "observation_dim")},
        f"{where}:trigger.json",
    )
    return TriggerArchive(model, model.policy, plant, d, meta, metadata, norm, "legacy-pickle")


@dataclass(frozen=True)
class OldTriggerFile:
    """What an old (pickle-bearing) trigger file is, read without unpickling anything.

    :param kind: ``"legacy"`` (an etc-gym trigger file with ``model.zip``), ``"sb3"`` (a plain
        SB3 PPO zip) or ``"safe"`` (already this package's pickle-free format).
    :param plant: the plant a legacy file names (None for the others).
    :param observation_dim: the observation size its readable settings state (None if they state none).
    :param action_n: the number of actions they state (None if none).
    :param pickled: what loading it unpickles, for messages.
    """

    kind: str
    plant: str | None
    observation_dim: int | None
    action_n: int | None
    pickled: str


def _sb3_readable_sizes(data: bytes, where: str) -> tuple[int | None, int | None]:
    """Observation size and action count from the readable (not pickled) fields of an SB3 ``data`` JSON."""
    meta = _parse_json(data, where)
    if not isinstance(meta, dict):
        raise SchemaError(f"{where} is not an SB3 'data' object")
    obs, act = meta.get("observation_space"), meta.get("action_space")
    shape = obs.get("_shape") if isinstance(obs, dict) else None
    d = shape[0] if isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) else None
    n_text = act.get("n") if isinstance(act, dict) else None
    n = int(n_text) if isinstance(n_text, str) and n_text.isdigit() and len(n_text) < 10 else None
    return d, n


def describe_old_trigger(
    path: Path | str,
    *,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> OldTriggerFile:
    """What a trigger file to convert is (:class:`OldTriggerFile`), from its member names and JSON only.

    Nothing is unpickled: a conversion checks its arguments against this before it opens the
    file with the pickle opt-in.

    :raises SafeArchiveError: missing, not a zip, or neither kind of trigger file.
    """
    path = _check_path(path)
    where = str(path)
    names = _list_names(path, where)
    if not any(_pickle_reason(n) for n in names):
        return OldTriggerFile("safe", None, None, None, "nothing")
    if "trigger.json" in names and "model.zip" in names:
        members = _read_zip(path, where, max_member_bytes, max_total_bytes, ["trigger.json", "model.zip"])
        meta = _obj(_parse_json(members["trigger.json"], f"{where}:trigger.json"), f"{where}:trigger.json")
        plant = _str(_key(meta, "plant", f"{where}:trigger.json"), f"{where}:trigger.json 'plant'")
        inner = _read_zip(members["model.zip"], f"{where}:model.zip", max_member_bytes, max_total_bytes, ["data"])
        d, n = _sb3_readable_sizes(inner.get("data", b"{}"), f"{where}:model.zip:data")
        return OldTriggerFile(
            "legacy", plant, d, n, f"{path} (its model.zip: SB3's cloudpickle data and torch pickles)"
        )
    if "data" in names and "policy.pth" in names:
        d, n = _sb3_readable_sizes(_read_zip(path, where, max_member_bytes, max_total_bytes, ["data"])["data"], where)
        return OldTriggerFile("sb3", None, d, n, f"{path} (a plain SB3 model: cloudpickle data and torch pickles)")
    raise SafeArchiveError(
        f"{where} is neither an old etc-gym trigger file (trigger.json + model.zip) nor a plain SB3 model "
        f"(data + policy.pth); members {_names(names)}"
    )


def convert_legacy_trigger(
    old_path: Path | str,
    new_path: Path | str,
    *,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> Path:
    """Convert once an old trigger (trigger.json + model.zip + normalization.npz of ``LearnedTrigger.save``).

    **This unpickles the old file** (``PPO.load`` with the ``allow_pickle=True`` opt-in inside): run it only on
    files you trust (ones you trained yourself). The new file loads without pickle afterwards.
    """
    kind = describe_old_trigger(old_path, max_member_bytes=max_member_bytes, max_total_bytes=max_total_bytes).kind
    if kind != "legacy":  # decided from names and JSON: nothing is unpickled for another kind of file
        raise SafeArchiveError(f"{old_path} is not a legacy etc-gym trigger file (it is {kind!r})")
    old = load_trigger_archive(
        old_path, allow_pickle=True, max_member_bytes=max_member_bytes, max_total_bytes=max_total_bytes
    )
    settings = {"plant": old.plant, **old.metadata, "converted_from": "legacy etc-gym trigger (model.zip)"}
    return save_trigger_archive(new_path, old.model, settings, old.normalization)
