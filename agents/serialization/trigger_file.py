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
    check_sizes,
    content_pickle_reason,
    existing_file,
    load_npz,
    member_names,
    npz_bytes,
    open_zip,
    pickle_reason,
    read_zip,
    refuse_pickle,
    short_names,
    write_zip_atomically,
)
from etc_gym.agents.serialization.sb3_codec import (
    build_policy,
    check_network_size,
    inference_ppo,
    load_weights,
    policy_kwargs_from_json,
    policy_of,
    policy_to_json,
    ppo_load_trusted,
    sb3_version,
    spaces_from_json,
    spaces_to_json,
    state_dict_to_arrays,
)
from etc_gym.agents.serialization.schema import (
    FORMAT_VERSION,
    check_header,
    check_metadata,
    checked_array,
    dump_json,
    parse_json,
    read_int,
    read_object,
    read_str,
    required_key,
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
        raise SchemaError(f"{where} has unexpected arrays {short_names(extra)}; allowed: mean, var, epsilon, clip")
    mean = checked_array(arrays, "mean", where, (d,), np.float64)
    var = checked_array(arrays, "var", where, (d,), np.float64)
    eps = checked_array(arrays, "epsilon", where, (), np.float64)
    clip = checked_array(arrays, "clip", where, (), np.float64)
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
    settings = dict(read_object(settings, "settings"))
    plant = read_str(required_key(settings, "plant", "settings"), "settings 'plant'")
    metadata = dict(read_object(settings.pop("metadata", {}), "settings 'metadata'"))
    metadata.update({k: v for k, v in settings.items() if k not in ("plant", "metadata", "format", "version")})
    policy = policy_of(model)
    spaces_json = spaces_to_json(policy.observation_space, policy.action_space)
    meta = {
        "format": TRIGGER_FORMAT,
        "version": FORMAT_VERSION,
        "plant": plant,
        **spaces_json,
        "policy": policy_to_json(policy),
        "sb3_version": sb3_version(),
        "metadata": metadata,
    }
    members = {
        "trigger.json": dump_json(meta, "trigger.json"),
        "policy.npz": npz_bytes(state_dict_to_arrays(policy.state_dict())),
    }
    if normalization is not None:
        members["normalization.npz"] = npz_bytes(
            _trigger_normalization_arrays(normalization, spaces_json["observation_dim"])
        )
    return write_zip_atomically(path, members)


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
    path = existing_file(path)
    where = str(path)
    names = member_names(path, where)
    reasons = [f"member {n!r} is {r}" for n in names if (r := pickle_reason(n))]
    if reasons:
        refuse_pickle(reasons if not allow_pickle else [], where)
        return _load_trigger_with_pickle(path, names, max_member_bytes, max_total_bytes)
    unknown = sorted(set(names) - set(TRIGGER_MEMBERS))
    if unknown:
        raise SafeArchiveError(
            f"{where}: unexpected members {short_names(unknown)}; a trigger file holds only {list(TRIGGER_MEMBERS)}"
        )
    for required in ("trigger.json", "policy.npz"):
        if required not in names:
            raise SafeArchiveError(f"{where} is not a safe etc-gym trigger file: it lacks {required!r}")
    members = read_zip(path, where, max_member_bytes, max_total_bytes)
    for name, blob in members.items():
        refuse_pickle([r] if (r := content_pickle_reason(name, blob)) else [], where)
    meta = check_header(
        parse_json(members["trigger.json"], f"{where}:trigger.json"), TRIGGER_FORMAT, f"{where}:trigger.json"
    )
    w = f"{where}:trigger.json"
    plant = read_str(required_key(meta, "plant", w), f"{w} 'plant'")
    obs_space, act_space = spaces_from_json(meta, w)
    policy_kwargs = policy_kwargs_from_json(required_key(meta, "policy", w), f"{w} 'policy'")
    metadata = read_object(meta.get("metadata", {}), f"{w} 'metadata'")
    metadata = check_metadata(metadata, f"{w} 'metadata'")
    arrays = load_npz(members["policy.npz"], f"{where}:policy.npz", max_member_bytes, max_total_bytes)
    check_network_size(arrays, obs_space, act_space, policy_kwargs["net_arch"], f"{where}:policy.npz")
    policy = build_policy(obs_space, act_space, policy_kwargs)
    load_weights(policy, arrays, f"{where}:policy.npz")
    policy.set_training_mode(False)
    norm = None
    if "normalization.npz" in members:
        stats = load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member_bytes, max_total_bytes)
        norm = _check_trigger_normalization(stats, obs_space.shape[0], f"{where}:normalization.npz")
    return TriggerArchive(
        inference_ppo(policy), policy, plant, int(obs_space.shape[0]), meta, dict(metadata), norm, "safe"
    )


def _load_trigger_with_pickle(path: Path, names: list[str], max_member: int, max_total: int) -> TriggerArchive:
    where = str(path)
    check_sizes(open_zip(path, where).infolist(), max_member, max_total, where)
    if "trigger.json" not in names:
        if "data" in names and "policy.pth" in names:
            model = ppo_load_trusted(path)
            d = int(model.observation_space.shape[0])
            return TriggerArchive(model, model.policy, None, d, {}, {"source": "sb3"}, None, "sb3-pickle")
        raise SafeArchiveError(
            f"{where} is neither an etc-gym trigger nor an SB3 model archive (members {short_names(names)})"
        )
    members = read_zip(path, where, max_member, max_total)
    meta = read_object(parse_json(members["trigger.json"], f"{where}:trigger.json"), f"{where}:trigger.json")
    if "model.zip" not in members:
        raise SafeArchiveError(f"{where}: legacy trigger file lacks 'model.zip'")
    check_sizes(
        open_zip(members["model.zip"], f"{where}:model.zip").infolist(), max_member, max_total, f"{where}:model.zip"
    )
    model = ppo_load_trusted(io.BytesIO(members["model.zip"]))
    d = int(model.observation_space.shape[0])
    if "observation_dim" in meta and read_int(meta["observation_dim"], f"{where}:trigger.json 'observation_dim'") != d:
        raise SchemaError(
            f"{where}: trigger.json 'observation_dim' disagrees with the model ({meta['observation_dim']} vs {d})"
        )
    plant = read_str(required_key(meta, "plant", f"{where}:trigger.json"), f"{where}:trigger.json 'plant'")
    norm = None
    if "normalization.npz" in members:
        stats = load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member, max_total)
        norm = _check_trigger_normalization(stats, d, f"{where}:normalization.npz")
    metadata = check_metadata(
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
    meta = parse_json(data, where)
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
    path = existing_file(path)
    where = str(path)
    names = member_names(path, where)
    if not any(pickle_reason(n) for n in names):
        return OldTriggerFile("safe", None, None, None, "nothing")
    if "trigger.json" in names and "model.zip" in names:
        members = read_zip(path, where, max_member_bytes, max_total_bytes, ["trigger.json", "model.zip"])
        meta = read_object(parse_json(members["trigger.json"], f"{where}:trigger.json"), f"{where}:trigger.json")
        plant = read_str(required_key(meta, "plant", f"{where}:trigger.json"), f"{where}:trigger.json 'plant'")
        inner = read_zip(members["model.zip"], f"{where}:model.zip", max_member_bytes, max_total_bytes, ["data"])
        d, n = _sb3_readable_sizes(inner.get("data", b"{}"), f"{where}:model.zip:data")
        return OldTriggerFile(
            "legacy", plant, d, n, f"{path} (its model.zip: SB3's cloudpickle data and torch pickles)"
        )
    if "data" in names and "policy.pth" in names:
        d, n = _sb3_readable_sizes(read_zip(path, where, max_member_bytes, max_total_bytes, ["data"])["data"], where)
        return OldTriggerFile("sb3", None, d, n, f"{path} (a plain SB3 model: cloudpickle data and torch pickles)")
    raise SafeArchiveError(
        f"{where} is neither an old etc-gym trigger file (trigger.json + model.zip) nor a plain SB3 model "
        f"(data + policy.pth); members {short_names(names)}"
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
