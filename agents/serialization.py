"""Pickle-free trigger and checkpoint files for Stable-Baselines3 PPO: loading one executes no code.

Why: ``PPO.load`` unpickles the ``data`` member of an SB3 zip (base64 cloudpickle entries
marked ``":serialized:"``) and its ``*.pth`` members (``torch.load``), so a tampered trigger or
checkpoint runs arbitrary code when it is loaded.  The formats here hold only JSON and ``.npy``
arrays read with ``np.load(allow_pickle=False)``; the SB3 objects are rebuilt from the JSON
settings (only SB3's ``ActorCriticPolicy`` with a named activation and Adam can be stored).

Trigger archive (:func:`save_trigger_archive` / :func:`load_trigger_archive`; written by
:meth:`etc_gym.agents.LearnedTrigger.save`), a zip holding:

* ``trigger.json``: format, version, plant, observation_dim, observation space bounds,
  action n, policy settings (net_arch, activation name, ortho_init, log_std_init,
  share_features_extractor, normalize_images, optimizer name and kwargs) and metadata;
* ``policy.npz``: the policy ``state_dict`` (float32 arrays, one per tensor);
* ``normalization.npz`` (optional): ``mean``, ``var`` (float64, shape ``(d,)``),
  ``epsilon``, ``clip`` (float64 scalars).

Checkpoint archive (:func:`save_checkpoint_archive` / :func:`load_checkpoint_archive`; written
by :func:`etc_gym.agents.checkpoint.save_checkpoint`), a zip holding:

* ``checkpoint.json``: the above settings plus every PPO hyperparameter (learning rate and clip
  schedules as constant or linear), counters (num_timesteps, _total_timesteps, _n_updates,
  _episode_num, _current_progress_remaining), Adam ``param_groups``, the episode-info buffers,
  VecNormalize settings, the RNG state of Python's ``random`` and the caller's ``run_state``;
* ``policy.npz``; ``optimizer.npz`` (Adam ``state`` tensors, keys ``"<param index>.<name>"``);
* ``normalization.npz`` (optional): VecNormalize ``obs_mean, obs_var, obs_count, ret_mean,
  ret_var, ret_count, returns``;
* ``resume.npz``: ``_last_obs``, ``_last_episode_starts`` (and ``_last_original_obs``), torch
  and numpy global RNG states (used only with ``force_reset=False`` / ``restore_rng=True``).

Pickle-bearing archives (a plain SB3 zip, the legacy etc-gym trigger or checkpoint with
``model.zip``, any ``*.pth``/``*.pkl``/``data`` member or pickled bytes) are refused with
:class:`PickleRefusedError` unless ``allow_pickle=True`` is passed, which is **only for files
you trust**: it runs ``PPO.load``, i.e. unpickling.

Every read is bounded: per-member and total uncompressed sizes are checked from
``ZipInfo.file_size`` before anything is decompressed (outer archive and the zips inside
``.npz`` members), and again while reading in chunks.

Every error is a :class:`TriggerFileError` (a ``ValueError``): the command line prints it as
``error: ...`` and exits 2.
"""

from __future__ import annotations

import collections
import io
import json
import math
import random
import zipfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from etc_gym.atomic import atomic_write_bytes
from etc_gym.messages import one_line

__all__ = [
    "TRIGGER_FORMAT",
    "CHECKPOINT_FORMAT",
    "FORMAT_VERSION",
    "DEFAULT_MAX_MEMBER_BYTES",
    "DEFAULT_MAX_TOTAL_BYTES",
    "TriggerFileError",
    "SafeArchiveError",
    "PickleRefusedError",
    "ArchiveTooLargeError",
    "SchemaError",
    "TriggerArchive",
    "CheckpointArchive",
    "save_trigger_archive",
    "load_trigger_archive",
    "save_checkpoint_archive",
    "load_checkpoint_archive",
    "convert_legacy_trigger",
    "describe_old_trigger",
    "OldTriggerFile",
    "read_checkpoint_run_state",
    "normalization_from_vec_normalize",
]

TRIGGER_FORMAT = "etc-gym-ppo-trigger-safe"
CHECKPOINT_FORMAT = "etc-gym-ppo-checkpoint-safe"
FORMAT_VERSION = 1
DEFAULT_MAX_MEMBER_BYTES = 64 * 1024**2
DEFAULT_MAX_TOTAL_BYTES = 256 * 1024**2
_CHUNK = 1 << 20
_OPT_IN = (
    "allow_pickle=True (command line: --allow-pickle; only for files you trust: it runs SB3's PPO.load, "
    "which unpickles)"
)

TRIGGER_MEMBERS = ("trigger.json", "policy.npz", "normalization.npz")
CHECKPOINT_MEMBERS = ("checkpoint.json", "policy.npz", "optimizer.npz", "normalization.npz", "resume.npz")

ACTIVATIONS: dict[str, type[torch.nn.Module]] = {
    cls.__name__: cls
    for cls in (
        torch.nn.Tanh,
        torch.nn.ReLU,
        torch.nn.ELU,
        torch.nn.LeakyReLU,
        torch.nn.GELU,
        torch.nn.SiLU,
        torch.nn.Sigmoid,
        torch.nn.Softplus,
        torch.nn.Mish,
        torch.nn.Identity,
        torch.nn.SELU,
    )
}
OPTIMIZERS: dict[str, type[torch.optim.Optimizer]] = {"Adam": torch.optim.Adam}


class TriggerFileError(ValueError):
    """A trigger or checkpoint file is missing, corrupt, unsafe, malformed, or made for another plant.

    Its message is one line of at most :data:`etc_gym.messages.MAX_MESSAGE_CHARS` characters, whatever the file holds.
    """

    def __init__(self, message: object = "") -> None:
        super().__init__(one_line(str(message)))


class SafeArchiveError(TriggerFileError):
    """A trigger or checkpoint archive is missing, corrupt, unsafe or malformed."""


class PickleRefusedError(SafeArchiveError):
    """The archive holds pickled data, which would run code on load; refused without the opt-in."""


class ArchiveTooLargeError(SafeArchiveError):
    """A member or the whole archive decompresses to more than the allowed size (zip bomb guard)."""


class SchemaError(SafeArchiveError):
    """A JSON field or an array has the wrong type, shape, dtype or value."""


# --------------------------------------------------------------------------------------------
# bounded zip reading and pickle detection
# --------------------------------------------------------------------------------------------


def _names(items: Any, limit: int = 8) -> str:
    """A short list of names for a message: the first ``limit`` (each cut to 60 characters) and how many more."""
    items = list(items)
    shown = [repr(str(i)[:60]) for i in items[:limit]]
    more = f", ... and {len(items) - limit} more" if len(items) > limit else ""
    return "[" + ", ".join(shown) + more + "]"


def _shown(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters (a hostile file's value may be megabytes)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _pickle_reason(name: str) -> str | None:
    """Why a member of this name carries pickled data, or None."""
    base = name.rsplit("/", 1)[-1]
    lower = base.lower()
    if base == "data":
        return "an SB3 'data' member (JSON whose ':serialized:' entries are base64 cloudpickle)"
    if lower.endswith((".pth", ".pt", ".ckpt", ".bin")):
        return f"a torch pickle ({base!r}: torch.save output)"
    if lower.endswith((".pkl", ".pickle")):
        return f"a pickle file ({base!r})"
    if base == "model.zip":
        return "a nested SB3 model archive ('model.zip': PPO.save output with cloudpickle data and torch pickles)"
    return None


def _content_pickle_reason(name: str, data: bytes) -> str | None:
    """Why these bytes look pickled (pickle protocol 2+ opcode, torch zip, ':serialized:'), or None."""
    if len(data) >= 2 and data[0] == 0x80 and 2 <= data[1] <= 5:
        return f"{name!r} is raw pickle data (protocol {data[1]})"
    if b":serialized:" in data and name.endswith(".json"):
        return f"{name!r} contains SB3 ':serialized:' (cloudpickle) entries"
    return None


def _read_limited(stream: Any, declared: int, limit: int, name: str, total_so_far: int, max_total: int) -> bytes:
    """Read ``stream`` in chunks, refusing more than ``declared``/``limit`` bytes or the total budget."""
    buf = bytearray()
    while True:
        chunk = stream.read(_CHUNK)
        if not chunk:
            break
        buf += chunk
        if len(buf) > declared:
            raise ArchiveTooLargeError(
                f"member {name!r} decompresses to more than its declared size of {declared} bytes (corrupt or hostile)"
            )
        if len(buf) > limit:
            raise ArchiveTooLargeError(f"member {name!r} exceeds max_member_bytes={limit} while reading")
        if total_so_far + len(buf) > max_total:
            raise ArchiveTooLargeError(f"archive exceeds max_total_bytes={max_total} while reading {name!r}")
    return bytes(buf)


def _check_sizes(infos: list[zipfile.ZipInfo], max_member: int, max_total: int, where: str) -> None:
    total = 0
    for info in infos:
        if info.file_size > max_member:
            raise ArchiveTooLargeError(
                f"{where}: member {info.filename!r} would decompress to {info.file_size} bytes, more than "
                f"max_member_bytes={max_member}; refused before decompression"
            )
        total += info.file_size
    if total > max_total:
        raise ArchiveTooLargeError(
            f"{where}: members would decompress to {total} bytes in total, more than max_total_bytes={max_total}; "
            "refused before decompression"
        )


def _open_zip(source: Path | bytes, where: str) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(io.BytesIO(source) if isinstance(source, bytes) else source)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise SafeArchiveError(f"{where} is not a readable zip archive (corrupt or not a zip): {exc}") from exc


def _read_zip(
    source: Path | bytes, where: str, max_member: int, max_total: int, names: list[str] | None = None
) -> dict[str, bytes]:
    """Members of a zip, bounded in size (checked before decompression and while reading)."""
    with _open_zip(source, where) as archive:
        infos = archive.infolist()
        seen = [i.filename for i in infos]
        if len(set(seen)) != len(seen):
            duplicates = sorted({n for n, c in collections.Counter(seen).items() if c > 1})
            raise SafeArchiveError(f"{where}: duplicate member names {_names(duplicates)}")
        for info in infos:
            if info.flag_bits & 0x1:
                raise SafeArchiveError(f"{where}: member {info.filename!r} is encrypted")
        wanted = [i for i in infos if names is None or i.filename in names]
        _check_sizes(wanted, max_member, max_total, where)
        out: dict[str, bytes] = {}
        total = 0
        try:
            for info in wanted:
                with archive.open(info) as stream:
                    out[info.filename] = _read_limited(
                        stream, info.file_size, max_member, f"{where}:{info.filename}", total, max_total
                    )
                total += len(out[info.filename])
        except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError) as exc:
            raise SafeArchiveError(f"{where} is corrupt: {exc}") from exc
    return out


def _list_names(path: Path, where: str) -> list[str]:
    with _open_zip(path, where) as archive:
        return archive.namelist()


def _refuse_pickle(reasons: list[str], where: str) -> None:
    if reasons:
        listed = "; ".join(reasons[:4]) + (f"; and {len(reasons) - 4} more" if len(reasons) > 4 else "")
        raise PickleRefusedError(
            f"{where} holds pickled data, which would execute code when loaded: {listed}. "
            f"Refused. To load it anyway pass {_OPT_IN}; an old etc-gym trigger file converts once with "
            "'etc-gym convert-trigger OLD NEW' (convert_legacy_trigger)."
        )


def _check_path(path: Path | str) -> Path:
    path = Path(path)
    if not path.exists():
        raise SafeArchiveError(f"no such file: {path}")
    if not path.is_file():
        raise SafeArchiveError(f"{path} is not a file")
    return path


# --------------------------------------------------------------------------------------------
# JSON and npz helpers with schema checks
# --------------------------------------------------------------------------------------------


def _reject_constant(token: str) -> Any:
    raise ValueError(f"non-finite number {token} is not allowed in JSON")


def _parse_json(data: bytes, where: str) -> Any:
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise SchemaError(f"{where} is not valid JSON: {exc}") from exc
    except RecursionError:
        raise SchemaError(
            f"{where} is nested too deeply (lists or objects inside each other) to be a settings file"
        ) from None


def _dump_json(obj: Any, where: str) -> bytes:
    try:
        return json.dumps(obj, indent=1, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"cannot write {where}: {exc} (only JSON values with finite numbers are allowed)") from exc


def _tname(value: Any) -> str:
    return {dict: "object", list: "list", str: "string", bool: "boolean", type(None): "null"}.get(
        type(value), "number" if isinstance(value, (int, float)) else type(value).__name__
    )


def _of_type(value: Any, kind: type, what: str, where: str) -> Any:
    if not isinstance(value, kind):
        raise SchemaError(f"{where} must be {what}, got a {_tname(value)}")
    return value


def _obj(value: Any, where: str) -> dict:
    return _of_type(value, dict, "a JSON object", where)


def _key(obj: dict, key: str, where: str) -> Any:
    if key not in obj:
        raise SchemaError(f"{where} lacks the required key {key!r} (keys present: {_names(sorted(map(str, obj)))})")
    return obj[key]


def _int(value: Any, where: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SchemaError(f"{where} must be an integer, got {_tname(value)} {_shown(value)}")
    if minimum is not None and value < minimum:
        raise SchemaError(f"{where} must be >= {minimum}, got {value}")
    return value


def _float(value: Any, where: str, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SchemaError(f"{where} must be a number, got {_tname(value)} {_shown(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise SchemaError(f"{where} must be finite, got {value}")
    if positive and value <= 0:
        raise SchemaError(f"{where} must be > 0, got {value}")
    if nonneg and value < 0:
        raise SchemaError(f"{where} must be >= 0, got {value}")
    return value


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise SchemaError(f"{where} must be true or false, got {_tname(value)} {_shown(value)}")
    return value


def _str(value: Any, where: str, allowed: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise SchemaError(f"{where} must be a string, got {_tname(value)} {_shown(value)}")
    if allowed is not None and value not in allowed:
        raise SchemaError(f"{where} is {_shown(value)}; allowed: {list(allowed)}")
    return value


def _int_list(value: Any, where: str) -> list[int]:
    if not isinstance(value, list):
        raise SchemaError(f"{where} must be a list of positive integers, got {_tname(value)}")
    return [_int(v, f"{where}[{i}]", 1) for i, v in enumerate(value)]


def _betas(value: Any, where: str) -> tuple[float, float]:
    """Adam's ``betas``: two numbers in ``[0, 1)``."""
    if not isinstance(value, list) or len(value) != 2:
        raise SchemaError(f"{where} must be a list of 2 numbers in [0, 1)")
    betas = (_float(value[0], where), _float(value[1], where))
    if not all(0.0 <= b < 1.0 for b in betas):
        raise SchemaError(f"{where} must be 2 numbers in [0, 1), got {list(betas)}")
    return betas


_METADATA_CHECKS: dict[str, Any] = {
    "plant": lambda v, w: _str(v, w),
    "seed": lambda v, w: _int(v, w, 0),
    "timesteps": lambda v, w: _int(v, w, 0),
    "update_cost": lambda v, w: _float(v, w, nonneg=True),
    "train_dt": lambda v, w: None if v is None else _float(v, w, positive=True),
    "shield_rho": lambda v, w: None if v is None else _rho(v, w),
    "train_env": lambda v, w: dict(_obj(v, w)),
    "train_scenarios": lambda v, w: None if v is None else [_str(x, f"{w}[{i}]") for i, x in enumerate(_list(v, w))],
    "train_scenario_scale": lambda v, w: _float(v, w, positive=True),
    "source": lambda v, w: _str(v, w),
    "converted_from": lambda v, w: _str(v, w),
}
"""The training metadata of a trigger file that etc-gym reads, each with its type and range check."""


def _rho(value: Any, where: str) -> float:
    rho = _float(value, where)
    if not 0.0 <= rho < 1.0:
        raise SchemaError(f"{where} must be a number in [0, 1) (the certificate's rho), got {rho}")
    return rho


def _list(value: Any, where: str) -> list:
    return _of_type(value, list, "a list", where)


def _check_metadata(metadata: dict, where: str) -> dict:
    """The training metadata with every field etc-gym reads type- and range-checked
    (``train_dt > 0``, ``shield_rho`` in ``[0, 1)``, ...); other fields are kept as they are
    (plain JSON, used by nothing).

    :raises SchemaError: naming the field.
    """
    return {k: _METADATA_CHECKS[k](v, f"{where}.{k}") if k in _METADATA_CHECKS else v for k, v in metadata.items()}


def _check_header(obj: Any, fmt: str, where: str) -> dict:
    obj = _obj(obj, where)
    got = _str(_key(obj, "format", where), f"{where} 'format'")
    if got != fmt:
        raise SchemaError(f"{where} 'format' is {_shown(got)}, expected {fmt!r}")
    version = _int(_key(obj, "version", where), f"{where} 'version'", 1)
    if version > FORMAT_VERSION:
        raise SchemaError(f"{where} has format version {version}; this code reads versions 1..{FORMAT_VERSION}")
    return obj


def _save_npz(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _check_npy_header(blob: bytes, where: str) -> None:
    """The ``.npy`` header of ``blob`` declares a numeric array whose data is exactly the rest of the
    bytes (so reading it allocates no more than the file holds: a header of shape ``(10**13,)`` in a
    small member is refused before any allocation).

    :raises PickleRefusedError: an object array.
    :raises SchemaError: a malformed header, another dtype, or a size that does not match.
    """
    stream = io.BytesIO(blob)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise SchemaError(f"{where} is a .npy file of version {version}; only versions 1.0 and 2.0 are read")
    except (ValueError, EOFError, TypeError, SyntaxError) as exc:
        raise SchemaError(f"{where} is not a valid .npy array: {exc}") from exc
    if dtype.hasobject:
        raise PickleRefusedError(f"{where} is an object (pickled) array; refused")
    if dtype.kind not in "biuf" or dtype.fields is not None:
        raise SchemaError(f"{where} has dtype {dtype}; only numeric arrays are allowed")
    count = math.prod(int(k) for k in shape)
    data_bytes = len(blob) - stream.tell()
    if count * dtype.itemsize != data_bytes:
        raise SchemaError(
            f"{where} declares shape {_shown(tuple(shape))} of {dtype} ({count * dtype.itemsize} bytes) but holds "
            f"{data_bytes} bytes of data"
        )


def _load_npz(data: bytes, where: str, max_member: int, max_total: int) -> dict[str, np.ndarray]:
    """Arrays of an .npz (sizes of its inner zip checked first; object arrays refused)."""
    with _open_zip(data, where) as inner:
        names = inner.namelist()
    bad = [n for n in names if not n.endswith(".npy")]
    if bad:
        raise SchemaError(f"{where} holds members that are not .npy arrays: {_names(bad)}")
    raw = _read_zip(data, where, max_member, max_total)
    out: dict[str, np.ndarray] = {}
    for name, blob in raw.items():
        _check_npy_header(blob, f"{where}:{name}")
        try:
            arr = np.lib.format.read_array(io.BytesIO(blob), allow_pickle=False)
        except ValueError as exc:
            if "pickle" in str(exc).lower():
                raise PickleRefusedError(f"{where}:{name} is an object (pickled) array; refused ({exc})") from exc
            raise SchemaError(f"{where}:{name} is not a valid .npy array: {exc}") from exc
        if arr.dtype.kind not in "biuf" or arr.dtype.fields is not None:
            raise SchemaError(f"{where}:{name} has dtype {arr.dtype}; only numeric arrays are allowed")
        out[name[: -len(".npy")]] = arr
    return out


def _array(arrays: dict, key: str, where: str, shape: tuple, dtype: Any, finite: bool = True) -> np.ndarray:
    if key not in arrays:
        raise SchemaError(f"{where} lacks array {key!r} (present: {_names(sorted(arrays))})")
    arr = arrays[key]
    if arr.shape != tuple(shape):
        raise SchemaError(f"{where} array {key!r} has shape {arr.shape}, expected {tuple(shape)}")
    if arr.dtype != np.dtype(dtype):
        raise SchemaError(f"{where} array {key!r} has dtype {arr.dtype}, expected {np.dtype(dtype)}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise SchemaError(f"{where} array {key!r} contains NaN or infinite values")
    return arr


def _atomic_write(path: Path | str, members: dict[str, bytes]) -> Path:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, blob in members.items():
            archive.writestr(name, blob)
    return atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------------------------
# spaces, policy settings, schedules
# --------------------------------------------------------------------------------------------


def _enc_bound(x: float) -> float | str:
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _dec_bound(x: Any, where: str) -> float:
    if x in ("inf", "-inf"):
        return float(x)
    return _float(x, where)


def _spaces_to_json(observation_space: Any, action_space: Any) -> dict:
    from gymnasium import spaces

    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise SchemaError(f"only a 1-D Box observation space can be stored, got {observation_space}")
    if not isinstance(action_space, spaces.Discrete) or int(action_space.start) != 0:
        raise SchemaError(f"only a Discrete(n) action space starting at 0 can be stored, got {action_space}")
    return {
        "observation_dim": int(observation_space.shape[0]),
        "observation_space": {
            "type": "Box",
            "dtype": str(observation_space.dtype),
            "low": [_enc_bound(float(v)) for v in observation_space.low],
            "high": [_enc_bound(float(v)) for v in observation_space.high],
        },
        "action_n": int(action_space.n),
    }


def _spaces_from_json(obj: dict, where: str) -> tuple[Any, Any]:
    from gymnasium import spaces

    d = _int(_key(obj, "observation_dim", where), f"{where} 'observation_dim'", 1)
    box = _obj(_key(obj, "observation_space", where), f"{where} 'observation_space'")
    w = f"{where} 'observation_space'"
    _str(_key(box, "type", w), f"{w} 'type'", ("Box",))
    dtype = _str(_key(box, "dtype", w), f"{w} 'dtype'", ("float32", "float64"))
    bounds = {}
    for k in ("low", "high"):
        values = _key(box, k, w)
        if not isinstance(values, list) or len(values) != d:
            raise SchemaError(f"{w} '{k}' must be a list of {d} numbers (or 'inf'/'-inf'), got {_tname(values)}")
        bounds[k] = np.array([_dec_bound(v, f"{w} '{k}'[{i}]") for i, v in enumerate(values)], dtype=dtype)
    if np.any(bounds["low"] > bounds["high"]):
        raise SchemaError(f"{w}: 'low' exceeds 'high'")
    n = _int(_key(obj, "action_n", where), f"{where} 'action_n'", 2)
    box_space: Any = spaces.Box(bounds["low"], bounds["high"], shape=(d,), dtype=dtype)  # type: ignore[call-overload]
    return box_space, spaces.Discrete(n)


def _policy_to_json(policy: Any) -> dict:
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    if type(policy) is not ActorCriticPolicy:
        raise SchemaError(f"only SB3's ActorCriticPolicy ('MlpPolicy') can be stored, got {type(policy).__name__}")
    act = policy.activation_fn
    name = getattr(act, "__name__", "")
    if ACTIVATIONS.get(name) is not act:
        raise SchemaError(f"activation {act!r} cannot be stored; allowed: {sorted(ACTIVATIONS)}")
    opt_name = next((k for k, v in OPTIMIZERS.items() if v is policy.optimizer_class), None)
    if opt_name is None:
        raise SchemaError(f"optimizer {policy.optimizer_class!r} cannot be stored; allowed: {sorted(OPTIMIZERS)}")
    if policy.features_extractor_class is not FlattenExtractor or policy.features_extractor_kwargs:
        raise SchemaError("only the default FlattenExtractor without kwargs can be stored")
    if policy.use_sde or policy.squash_output:
        raise SchemaError("gSDE / squashed outputs are not supported")
    net_arch = policy.net_arch
    if isinstance(net_arch, dict):
        net_arch = {"pi": [int(v) for v in net_arch.get("pi", [])], "vf": [int(v) for v in net_arch.get("vf", [])]}
    else:
        net_arch = [int(v) for v in net_arch]
    opt_kwargs = dict(policy.optimizer_kwargs)
    for k, v in opt_kwargs.items():
        if isinstance(v, tuple):
            opt_kwargs[k] = list(v)
    return {
        "class": "ActorCriticPolicy",
        "net_arch": net_arch,
        "activation_fn": name,
        "ortho_init": bool(policy.ortho_init),
        "log_std_init": float(policy.log_std_init),
        "share_features_extractor": bool(policy.share_features_extractor),
        "normalize_images": bool(policy.normalize_images),
        "optimizer_class": opt_name,
        "optimizer_kwargs": opt_kwargs,
    }


def _policy_kwargs_from_json(obj: Any, where: str) -> dict:
    obj = _obj(obj, where)
    _str(_key(obj, "class", where), f"{where} 'class'", ("ActorCriticPolicy",))
    arch = _key(obj, "net_arch", where)
    if isinstance(arch, dict):
        extra = set(arch) - {"pi", "vf"}
        if extra:
            raise SchemaError(f"{where} 'net_arch' object has unknown keys {sorted(extra)}; allowed: ['pi', 'vf']")
        arch = {k: _int_list(arch.get(k, []), f"{where} 'net_arch'.{k}") for k in ("pi", "vf")}
    else:
        arch = _int_list(arch, f"{where} 'net_arch'")
    opt_kwargs = _obj(_key(obj, "optimizer_kwargs", where), f"{where} 'optimizer_kwargs'")
    clean: dict[str, Any] = {}
    for k, v in opt_kwargs.items():
        w = f"{where} 'optimizer_kwargs'.{k}"
        if k == "betas":
            clean[k] = _betas(v, w)
        elif k in ("amsgrad", "maximize", "foreach", "capturable", "differentiable", "fused"):
            clean[k] = None if v is None and k in ("foreach", "fused") else _bool(v, w)
        elif k in ("eps", "weight_decay"):
            clean[k] = _float(v, w, nonneg=True)
        else:
            raise SchemaError(
                f"{w}: not an Adam option of a policy (the learning rate is the schedule's); allowed: betas, eps, "
                "weight_decay, amsgrad, maximize, foreach, capturable, differentiable, fused"
            )
    return {
        "net_arch": arch,
        "activation_fn": ACTIVATIONS[
            _str(_key(obj, "activation_fn", where), f"{where} 'activation_fn'", tuple(ACTIVATIONS))
        ],
        "ortho_init": _bool(_key(obj, "ortho_init", where), f"{where} 'ortho_init'"),
        "log_std_init": _float(_key(obj, "log_std_init", where), f"{where} 'log_std_init'"),
        "share_features_extractor": _bool(
            _key(obj, "share_features_extractor", where), f"{where} 'share_features_extractor'"
        ),
        "normalize_images": _bool(_key(obj, "normalize_images", where), f"{where} 'normalize_images'"),
        "optimizer_class": OPTIMIZERS[
            _str(_key(obj, "optimizer_class", where), f"{where} 'optimizer_class'", tuple(OPTIMIZERS))
        ],
        "optimizer_kwargs": clean,
    }


def _schedule_to_json(value: Any, name: str) -> dict | None:
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    if value is None:
        return None
    if isinstance(value, FloatSchedule):
        value = value.value_schedule
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return {"type": "constant", "value": float(value)}
    if isinstance(value, ConstantSchedule):
        return {"type": "constant", "value": float(value.val)}
    if isinstance(value, LinearSchedule):
        return {
            "type": "linear",
            "start": float(value.start),
            "end": float(value.end),
            "end_fraction": float(value.end_fraction),
        }
    raise SchemaError(
        f"{name} schedule {value!r} cannot be stored without pickle; use a float, ConstantSchedule or LinearSchedule"
    )


def _schedule_from_json(obj: Any, where: str, optional: bool = False) -> Any:
    from stable_baselines3.common.utils import LinearSchedule

    if obj is None and optional:
        return None
    obj = _obj(obj, where)
    kind = _str(_key(obj, "type", where), f"{where} 'type'", ("constant", "linear"))
    if kind == "constant":
        return _float(_key(obj, "value", where), f"{where} 'value'")
    return LinearSchedule(
        _float(_key(obj, "start", where), f"{where} 'start'"),
        _float(_key(obj, "end", where), f"{where} 'end'"),
        _float(_key(obj, "end_fraction", where), f"{where} 'end_fraction'", positive=True),
    )


def _state_dict_to_arrays(state_dict: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in state_dict.items()}


MAX_WEIGHT_MAGNITUDE = 1e6
"""Largest weight magnitude accepted in a policy (trained networks stay far below; larger ones
overflow float32 in the first layers, so the trigger would fail on first use)."""
MAX_ROLLOUT_BYTES = 2 * 1024**3
"""Largest PPO rollout buffer a checkpoint or a run may ask for (``n_steps x n_envs`` transitions)."""
MAX_EPOCHS = 1000
"""Most PPO epochs per rollout a checkpoint may ask for."""


def policy_shapes(
    observation_dim: int, action_n: int, net_arch: list[int] | dict[str, list[int]]
) -> dict[str, tuple[int, ...]]:
    """The ``state_dict`` shapes of SB3's ``ActorCriticPolicy`` for a flat observation of
    ``observation_dim`` entries, ``Discrete(action_n)`` and ``net_arch`` (from the sizes alone,
    before anything is allocated): the two MLPs of ``mlp_extractor`` (a linear layer at every
    other index, activations between), ``action_net`` and ``value_net``."""
    shapes: dict[str, tuple[int, ...]] = {}
    outputs = {}
    for net, key in (("policy_net", "pi"), ("value_net", "vf")):
        widths = list(net_arch[key] if isinstance(net_arch, dict) else net_arch)
        inputs = observation_dim
        for i, width in enumerate(widths):
            shapes[f"mlp_extractor.{net}.{2 * i}.weight"] = (width, inputs)
            shapes[f"mlp_extractor.{net}.{2 * i}.bias"] = (width,)
            inputs = width
        outputs[key] = inputs
    shapes.update(
        {
            "action_net.weight": (action_n, outputs["pi"]),
            "action_net.bias": (action_n,),
            "value_net.weight": (1, outputs["vf"]),
            "value_net.bias": (1,),
        }
    )
    return shapes


def policy_parameter_count(observation_dim: int, action_n: int, net_arch: list[int] | dict[str, list[int]]) -> int:
    """Parameters of that policy (:func:`policy_shapes`)."""
    return sum(math.prod(shape) for shape in policy_shapes(observation_dim, action_n, net_arch).values())


def rollout_buffer_bytes(n_steps: int, n_envs: int, observation_dim: int) -> int:
    """Bytes of SB3's rollout buffer: ``n_steps x n_envs`` transitions of a float32 observation and 8 float32s."""
    return n_steps * n_envs * (observation_dim + 8) * 4


def _check_weights(arrays: dict[str, np.ndarray], shapes: dict[str, tuple[int, ...]], where: str) -> None:
    """``arrays`` are exactly the weights of a network of these ``shapes``: the same names, each of its
    shape, float32, finite and of magnitude at most :data:`MAX_WEIGHT_MAGNITUDE`.

    Run on the shapes the settings describe before the network is built, so a small file cannot
    make the loader allocate (and initialise) a huge network: every parameter must be a weight of
    the file, whose size is bounded by ``max_member_bytes``.

    :raises SchemaError: naming the first difference.
    """
    missing = sorted(set(shapes) - set(arrays))
    extra = sorted(set(arrays) - set(shapes))
    if missing or extra:
        raise SchemaError(
            f"{where} does not match the network of the settings: missing {_names(missing)}, unexpected {_names(extra)}"
        )
    for key, shape in shapes.items():
        arr = _array(arrays, key, where, shape, np.float32)
        if arr.size and float(np.abs(arr).max()) > MAX_WEIGHT_MAGNITUDE:
            raise SchemaError(
                f"{where} array {key!r} has weights of magnitude {float(np.abs(arr).max()):.3g}, more than "
                f"{MAX_WEIGHT_MAGNITUDE:g} (no trained network has them; they overflow on first use)"
            )


def _check_network_size(
    arrays: dict[str, np.ndarray], observation_space: Any, action_space: Any, net_arch: Any, where: str
) -> None:
    """:func:`_check_weights` against the network the settings describe, before it is built."""
    _check_weights(arrays, policy_shapes(int(observation_space.shape[0]), int(action_space.n), net_arch), where)


def _load_weights(policy: Any, arrays: dict[str, np.ndarray], where: str) -> None:
    expected = policy.state_dict()
    if any(ref.dtype != torch.float32 for ref in expected.values()):
        raise SchemaError(f"{where}: only float32 networks can be loaded")
    _check_weights(arrays, {key: tuple(ref.shape) for key, ref in expected.items()}, where)
    policy.load_state_dict({key: torch.from_numpy(arrays[key].copy()) for key in expected}, strict=True)


def _as_policy(model: Any) -> Any:
    return getattr(model, "policy", model)


def _lr_schedule_stub(_: float) -> float:
    return 0.0


def _build_policy(observation_space: Any, action_space: Any, policy_kwargs: dict, lr_schedule: Any = None) -> Any:
    from stable_baselines3.common.policies import ActorCriticPolicy

    return ActorCriticPolicy(observation_space, action_space, lr_schedule or _lr_schedule_stub, **policy_kwargs)


# --------------------------------------------------------------------------------------------
# trigger archives
# --------------------------------------------------------------------------------------------


def normalization_from_vec_normalize(vec_normalize: Any) -> dict | None:
    """The trigger normalization dict (``mean``, ``var``, ``epsilon``, ``clip``) of a VecNormalize, or None."""
    if vec_normalize is None or not getattr(vec_normalize, "norm_obs", False):
        return None
    rms = vec_normalize.obs_rms
    return {"mean": rms.mean, "var": rms.var, "epsilon": vec_normalize.epsilon, "clip": vec_normalize.clip_obs}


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


def _sb3_version() -> str:
    import stable_baselines3

    return stable_baselines3.__version__


def _inference_ppo(policy: Any) -> Any:
    """A PPO object without env around a policy (``predict`` works; ``learn`` needs ``set_env``)."""
    from stable_baselines3 import PPO

    model = PPO(policy="MlpPolicy", env=None, device="cpu", _init_setup_model=False)  # type: ignore[arg-type]
    model.observation_space = policy.observation_space
    model.action_space = policy.action_space
    model.n_envs = 1
    model.policy = policy
    model.policy_kwargs = {}
    return model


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


def _ppo_load_trusted(source: Any, env: Any = None, **kwargs: Any) -> Any:
    """``PPO.load`` -- unpickles: call only after the caller opted in with allow_pickle=True."""
    from stable_baselines3 import PPO

    try:
        return PPO.load(source, env=env, device="cpu", **kwargs)
    except Exception as exc:  # SB3 raises many kinds of errors for a damaged archive
        raise SafeArchiveError(f"the SB3 model cannot be loaded ({type(exc).__name__}: {exc})") from exc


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


# --------------------------------------------------------------------------------------------
# checkpoint archives
# --------------------------------------------------------------------------------------------

_ALGO_FLOATS = ("gamma", "gae_lambda", "ent_coef", "vf_coef", "max_grad_norm")
_ALGO_INTS = ("n_steps", "batch_size", "n_epochs", "stats_window_size")
_PROGRESS_INTS = ("num_timesteps", "_total_timesteps", "_num_timesteps_at_start", "_n_updates", "_episode_num")
_VECNORM_SETTINGS = ("norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon")


@dataclass
class CheckpointArchive:
    """A loaded checkpoint: the PPO model bound to ``env``, the caller's run state and the statistics."""

    model: Any
    run_state: dict
    normalization: dict[str, np.ndarray] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    source: str = "safe"


def _optimizer_to_parts(optimizer: torch.optim.Optimizer) -> tuple[list[dict], dict[str, np.ndarray]]:
    sd = optimizer.state_dict()
    groups = []
    for g in sd["param_groups"]:
        group = {}
        for k, v in g.items():
            if isinstance(v, torch.Tensor):
                raise SchemaError(f"optimizer param_group option {k!r} is a tensor; not supported")
            group[k] = list(v) if isinstance(v, tuple) else v
        groups.append(group)
    arrays = {}
    for idx, st in sd["state"].items():
        for name, value in st.items():
            if not isinstance(value, torch.Tensor):
                raise SchemaError(f"optimizer state {idx}.{name} is not a tensor ({type(value).__name__})")
            arrays[f"{int(idx)}.{name}"] = value.detach().cpu().numpy().copy()
    return groups, arrays


def _optimizer_from_parts(
    optimizer: torch.optim.Optimizer, groups: Any, arrays: dict, params: list, where: str
) -> None:
    ref = optimizer.state_dict()["param_groups"]
    if not isinstance(groups, list) or len(groups) != len(ref):
        raise SchemaError(f"{where} 'param_groups' must be a list of {len(ref)} objects, got {_tname(groups)}")
    clean_groups = []
    for i, (g, r) in enumerate(zip(groups, ref)):
        w = f"{where} 'param_groups'[{i}]"
        g = _obj(g, w)
        if set(g) != set(r):
            raise SchemaError(f"{w} keys {sorted(g)} differ from Adam's {sorted(r)}")
        out: dict[str, Any] = {}
        for k, rv in r.items():
            v = g[k]
            if k == "params":
                if not isinstance(v, list) or any(isinstance(p, bool) or not isinstance(p, int) for p in v) or v != rv:
                    raise SchemaError(f"{w} 'params' must be the list of parameter indices {rv}, got {v!r}")
                out[k] = list(v)
            elif k == "betas":
                out[k] = _betas(v, f"{w} 'betas'")
            elif isinstance(rv, bool):
                out[k] = _bool(v, f"{w} {k!r}")
            elif rv is None:
                if v is not None and not isinstance(v, bool):
                    raise SchemaError(f"{w} {k!r} must be null or a boolean")
                out[k] = v
            elif isinstance(rv, (int, float)):
                out[k] = _float(v, f"{w} {k!r}", nonneg=True)
            else:
                raise SchemaError(f"{w} {k!r}: unsupported option type {type(rv).__name__}")
        clean_groups.append(out)
    index_to_param = {i: p for i, p in enumerate(params)}
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, arr in arrays.items():
        idx_s, _, name = key.partition(".")
        if (
            not idx_s.isdigit()
            or int(idx_s) not in index_to_param
            or name not in ("step", "exp_avg", "exp_avg_sq", "max_exp_avg_sq")
        ):
            raise SchemaError(
                f"{where} optimizer.npz has unexpected array {key!r} (allowed: '<param index>.step|exp_avg|exp_avg_sq|max_exp_avg_sq')"
            )
        p = index_to_param[int(idx_s)]
        shape = () if name == "step" else tuple(p.shape)
        _array(arrays, key, f"{where} optimizer.npz", shape, np.float32)
        state.setdefault(int(idx_s), {})[name] = torch.from_numpy(arr.copy())
    for idx, st in state.items():
        if not {"step", "exp_avg", "exp_avg_sq"} <= set(st):
            raise SchemaError(f"{where} optimizer.npz: parameter {idx} has incomplete Adam state {sorted(st)}")
    optimizer.load_state_dict({"state": state, "param_groups": clean_groups})


def save_checkpoint_archive(path: Path | str, model: Any, vec_normalize: Any, run_state: dict) -> Path:
    """Write a pickle-free training checkpoint atomically; returns the path.

    :param model: the SB3 PPO model (Discrete actions, 1-D Box observations, MlpPolicy, Adam).
    :param vec_normalize: the ``VecNormalize`` of the training env, or None.
    :param run_state: JSON-ready dict of the caller's own state (e.g. ``RunState.to_dict()``).
    """
    from stable_baselines3 import PPO

    if type(model) is not PPO:
        raise SchemaError(f"only a stable_baselines3 PPO model can be checkpointed, got {type(model).__name__}")
    if model.use_sde:
        raise SchemaError("gSDE is not supported")
    if model.rollout_buffer_kwargs or getattr(model.rollout_buffer_class, "__name__", "") != "RolloutBuffer":
        raise SchemaError("only the default RolloutBuffer without kwargs is supported")
    policy = model.policy
    groups, opt_arrays = _optimizer_to_parts(policy.optimizer)
    algorithm: dict[str, Any] = {k: float(getattr(model, k)) for k in _ALGO_FLOATS}
    algorithm.update({k: int(getattr(model, k)) for k in ("n_steps", "batch_size", "n_epochs")})
    algorithm.update(
        stats_window_size=int(model._stats_window_size),
        learning_rate=_schedule_to_json(model.learning_rate, "learning_rate"),
        clip_range=_schedule_to_json(model.clip_range, "clip_range"),
        clip_range_vf=_schedule_to_json(model.clip_range_vf, "clip_range_vf"),
        normalize_advantage=bool(model.normalize_advantage),
        target_kl=None if model.target_kl is None else float(model.target_kl),
        seed=None if model.seed is None else int(model.seed),
    )
    progress: dict[str, Any] = {k: int(getattr(model, k)) for k in _PROGRESS_INTS}
    progress["_current_progress_remaining"] = float(model._current_progress_remaining)
    progress["n_envs"] = int(model.n_envs)

    def episodes(buffer: Any) -> list:
        out: list[Any] = []
        for item in buffer or []:
            if isinstance(item, dict):
                out.append({str(k): float(v) for k, v in item.items() if isinstance(v, (int, float, np.number))})
            else:
                out.append(bool(item) if isinstance(item, (bool, np.bool_)) else float(item))
        return out

    py_state: Any = random.getstate()
    resume: dict[str, np.ndarray] = {"torch_rng": torch.get_rng_state().numpy().copy()}
    np_state: Any = np.random.get_state()
    resume["numpy_rng_key"] = np.asarray(np_state[1], dtype=np.uint32)
    if model._last_obs is not None and isinstance(model._last_obs, np.ndarray):
        resume["last_obs"] = np.asarray(model._last_obs)
        resume["last_episode_starts"] = np.asarray(model._last_episode_starts, dtype=bool)
        if model._last_original_obs is not None:
            resume["last_original_obs"] = np.asarray(model._last_original_obs)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": FORMAT_VERSION,
        **_spaces_to_json(model.observation_space, model.action_space),
        "policy": _policy_to_json(policy),
        "algorithm": algorithm,
        "progress": progress,
        "optimizer": {"class": "Adam", "param_groups": groups},
        "ep_info_buffer": episodes(model.ep_info_buffer),
        "ep_success_buffer": episodes(model.ep_success_buffer),
        "has_ep_buffers": model.ep_info_buffer is not None,
        "rng": {
            "python": [py_state[0], list(py_state[1]), py_state[2]],
            "numpy": {"pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        },
        "vec_normalize": None,
        "sb3_version": _sb3_version(),
        "run_state": run_state,
    }
    members = {
        "policy.npz": _save_npz(_state_dict_to_arrays(policy.state_dict())),
        "optimizer.npz": _save_npz(opt_arrays),
        "resume.npz": _save_npz(resume),
    }
    if vec_normalize is not None:
        meta["vec_normalize"] = {k: getattr(vec_normalize, k) for k in _VECNORM_SETTINGS}
        meta["vec_normalize"].update(training=bool(vec_normalize.training))
        members["normalization.npz"] = _save_npz(
            {
                "obs_mean": np.asarray(vec_normalize.obs_rms.mean, dtype=np.float64),
                "obs_var": np.asarray(vec_normalize.obs_rms.var, dtype=np.float64),
                "obs_count": np.asarray(vec_normalize.obs_rms.count, dtype=np.float64),
                "ret_mean": np.asarray(vec_normalize.ret_rms.mean, dtype=np.float64),
                "ret_var": np.asarray(vec_normalize.ret_rms.var, dtype=np.float64),
                "ret_count": np.asarray(vec_normalize.ret_rms.count, dtype=np.float64),
                "returns": np.asarray(vec_normalize.returns, dtype=np.float64),
            }
        )
    members["checkpoint.json"] = _dump_json(meta, "checkpoint.json")
    return _atomic_write(path, members)


def read_checkpoint_run_state(
    path: Path | str,
    *,
    allow_pickle: bool = False,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> dict:
    """The caller's ``run_state`` of a checkpoint, read from its JSON alone (no model is built).

    The archive is vetted like :func:`load_checkpoint_archive` does (pickle-bearing members refused
    without the opt-in, sizes checked before decompression, header checked), so a caller can check a
    checkpoint before starting any work.  With ``allow_pickle=True`` a legacy checkpoint's
    ``state.json`` is read (still without unpickling anything).
    """
    path = _check_path(path)
    where = str(path)
    names = _list_names(path, where)
    reasons = [f"member {n!r} is {r}" for n in names if (r := _pickle_reason(n))]
    _refuse_pickle(reasons if not allow_pickle else [], where)
    with _open_zip(path, where) as archive:
        _check_sizes(archive.infolist(), max_member_bytes, max_total_bytes, where)
    if reasons:
        if "state.json" not in names:
            raise SafeArchiveError(f"{where} is not an etc-gym checkpoint (no checkpoint.json or state.json inside)")
        blob = _read_zip(path, where, max_member_bytes, max_member_bytes, ["state.json"])["state.json"]
        state = dict(_obj(_parse_json(blob, f"{where}:state.json"), f"{where}:state.json"))
        state.pop("format", None)
        return state
    if "checkpoint.json" not in names:
        raise SafeArchiveError(f"{where} is not a safe etc-gym checkpoint: it lacks 'checkpoint.json'")
    blob = _read_zip(path, where, max_member_bytes, max_member_bytes, ["checkpoint.json"])["checkpoint.json"]
    _refuse_pickle([r] if (r := _content_pickle_reason("checkpoint.json", blob)) else [], where)
    w = f"{where}:checkpoint.json"
    meta = _check_header(_parse_json(blob, w), CHECKPOINT_FORMAT, w)
    return dict(_obj(meta.get("run_state", {}), f"{w} 'run_state'"))


def _restore_vec_normalize(venv: Any, settings: dict, stats: dict, d: int, n_envs: int, where: str) -> dict:
    w = f"{where} 'vec_normalize'"
    s = _obj(settings, w)
    for k in ("norm_obs", "norm_reward"):
        _bool(_key(s, k, w), f"{w} {k!r}")
    for k in ("clip_obs", "clip_reward", "epsilon"):
        _float(_key(s, k, w), f"{w} {k!r}", positive=True)
    _float(_key(s, "gamma", w), f"{w} 'gamma'", nonneg=True)
    mismatch = {k: (s[k], getattr(venv, k)) for k in _VECNORM_SETTINGS if float(s[k]) != float(getattr(venv, k))}
    if mismatch:
        raise SchemaError(
            f"{where}: the env's VecNormalize settings differ from the checkpoint's (saved, env): {mismatch}"
        )
    nw = f"{where}:normalization.npz"
    extra = sorted(set(stats) - {"obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count", "returns"})
    if extra:
        raise SchemaError(f"{nw} has unexpected arrays {_names(extra)}")
    out = {
        "obs_mean": _array(stats, "obs_mean", nw, (d,), np.float64),
        "obs_var": _array(stats, "obs_var", nw, (d,), np.float64),
        "obs_count": _array(stats, "obs_count", nw, (), np.float64),
        "ret_mean": _array(stats, "ret_mean", nw, (), np.float64),
        "ret_var": _array(stats, "ret_var", nw, (), np.float64),
        "ret_count": _array(stats, "ret_count", nw, (), np.float64),
        "returns": _array(stats, "returns", nw, stats.get("returns", np.zeros(0)).shape, np.float64),
    }
    if np.any(out["obs_var"] < 0) or out["ret_var"] < 0 or out["obs_count"] <= 0 or out["ret_count"] <= 0:
        raise SchemaError(f"{nw}: variances must be >= 0 and counts > 0")
    venv.obs_rms.mean = out["obs_mean"].copy()
    venv.obs_rms.var = out["obs_var"].copy()
    venv.obs_rms.count = float(out["obs_count"])
    venv.ret_rms.mean = out["ret_mean"].copy()
    venv.ret_rms.var = out["ret_var"].copy()
    venv.ret_rms.count = float(out["ret_count"])
    venv.training = _bool(s.get("training", True), f"{w} 'training'")
    if out["returns"].shape == (n_envs,):
        venv.returns = out["returns"].copy()
    return out


def load_checkpoint_archive(
    path: Path | str,
    env: Any,
    *,
    force_reset: bool = True,
    restore_rng: bool = False,
    allow_pickle: bool = False,
    tensorboard_log: str | None = None,
    verbose: int = 0,
    max_member_bytes: int = DEFAULT_MAX_MEMBER_BYTES,
    max_total_bytes: int = DEFAULT_MAX_TOTAL_BYTES,
) -> CheckpointArchive:
    """Rebuild a PPO model bound to ``env`` from a checkpoint, ready for ``model.learn(..., reset_num_timesteps=False)``.

    Restores weights, Adam state, counters and schedule progress, the episode-info buffers and (into the
    VecNormalize found in ``env``) the normalization statistics.  Like ``PPO.load(path, env)``, the model
    is rebuilt with the saved seed (so the RNGs are re-seeded) and, with ``force_reset=True``, the env is
    reset at the next ``learn``.  ``force_reset=False`` keeps the saved last observation (only meaningful
    when ``env`` is the very env object that was running); ``restore_rng=True`` puts back the torch /
    numpy / random global RNG states of the moment of saving.  With both and the same live env, the
    continued run equals an uninterrupted one.

    :param allow_pickle: also accept a legacy checkpoint (``state.json`` + SB3 ``model.zip``) via ``PPO.load``.
        **Only for files you trust.**
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import check_for_correct_spaces
    from stable_baselines3.common.vec_env import unwrap_vec_normalize

    if env is None:
        raise SafeArchiveError(
            "load_checkpoint_archive needs the training env (use load_trigger_archive for inference)"
        )
    path = _check_path(path)
    where = str(path)
    names = _list_names(path, where)
    reasons = [f"member {n!r} is {r}" for n in names if (r := _pickle_reason(n))]
    if reasons:
        _refuse_pickle(reasons if not allow_pickle else [], where)
        return _load_checkpoint_with_pickle(path, env, names, max_member_bytes, max_total_bytes, tensorboard_log)
    unknown = sorted(set(names) - set(CHECKPOINT_MEMBERS))
    if unknown:
        raise SafeArchiveError(
            f"{where}: unexpected members {_names(unknown)}; a checkpoint holds only {list(CHECKPOINT_MEMBERS)}"
        )
    for required in ("checkpoint.json", "policy.npz", "optimizer.npz"):
        if required not in names:
            raise SafeArchiveError(f"{where} is not a safe etc-gym checkpoint: it lacks {required!r}")
    members = _read_zip(path, where, max_member_bytes, max_total_bytes)
    for name, blob in members.items():
        _refuse_pickle([r] if (r := _content_pickle_reason(name, blob)) else [], where)
    w = f"{where}:checkpoint.json"
    meta = _check_header(_parse_json(members["checkpoint.json"], w), CHECKPOINT_FORMAT, w)
    obs_space, act_space = _spaces_from_json(meta, w)
    policy_kwargs = _policy_kwargs_from_json(_key(meta, "policy", w), f"{w} 'policy'")
    algo = _obj(_key(meta, "algorithm", w), f"{w} 'algorithm'")
    aw = f"{w} 'algorithm'"
    kwargs: dict[str, Any] = {k: _float(_key(algo, k, aw), f"{aw} {k!r}", nonneg=True) for k in _ALGO_FLOATS}
    kwargs.update({k: _int(_key(algo, k, aw), f"{aw} {k!r}", 1) for k in _ALGO_INTS})
    if kwargs["n_epochs"] > MAX_EPOCHS:
        raise SchemaError(f"{aw} 'n_epochs' is {kwargs['n_epochs']}; at most {MAX_EPOCHS} are allowed")
    if kwargs["stats_window_size"] > 10**6:
        raise SchemaError(f"{aw} 'stats_window_size' is {kwargs['stats_window_size']}; at most 1000000 are allowed")
    kwargs["learning_rate"] = _schedule_from_json(_key(algo, "learning_rate", aw), f"{aw} 'learning_rate'")
    kwargs["clip_range"] = _schedule_from_json(_key(algo, "clip_range", aw), f"{aw} 'clip_range'")
    kwargs["clip_range_vf"] = _schedule_from_json(
        _key(algo, "clip_range_vf", aw), f"{aw} 'clip_range_vf'", optional=True
    )
    kwargs["normalize_advantage"] = _bool(_key(algo, "normalize_advantage", aw), f"{aw} 'normalize_advantage'")
    target_kl = _key(algo, "target_kl", aw)
    kwargs["target_kl"] = None if target_kl is None else _float(target_kl, f"{aw} 'target_kl'", positive=True)
    seed = _key(algo, "seed", aw)
    seed = None if seed is None else _int(seed, f"{aw} 'seed'", 0)
    prog = _obj(_key(meta, "progress", w), f"{w} 'progress'")
    pw = f"{w} 'progress'"
    progress = {k: _int(_key(prog, k, pw), f"{pw} {k!r}", 0) for k in _PROGRESS_INTS}
    remaining = _float(_key(prog, "_current_progress_remaining", pw), f"{pw} '_current_progress_remaining'")
    opt = _obj(_key(meta, "optimizer", w), f"{w} 'optimizer'")
    _str(_key(opt, "class", f"{w} 'optimizer'"), f"{w} 'optimizer' 'class'", ("Adam",))
    run_state = _obj(meta.get("run_state", {}), f"{w} 'run_state'")
    opt_arrays = _load_npz(members["optimizer.npz"], f"{where}:optimizer.npz", max_member_bytes, max_total_bytes)
    weights = _load_npz(members["policy.npz"], f"{where}:policy.npz", max_member_bytes, max_total_bytes)
    _check_network_size(weights, obs_space, act_space, policy_kwargs["net_arch"], f"{where}:policy.npz")
    buffer_bytes = rollout_buffer_bytes(kwargs["n_steps"], int(env.num_envs), int(obs_space.shape[0]))
    if buffer_bytes > MAX_ROLLOUT_BYTES:
        raise SchemaError(
            f"{aw}: n_steps {kwargs['n_steps']} x {env.num_envs} envs needs a rollout buffer of {buffer_bytes} bytes, "
            f"more than {MAX_ROLLOUT_BYTES}; refused before allocating it"
        )

    # Same construction sequence as PPO.load: __init__ (wraps env), then _setup_model (seeds the RNGs
    # with the saved seed, builds the rollout buffer and the policy), then the state dicts.
    model = PPO(
        "MlpPolicy",
        env,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
        verbose=verbose,
        tensorboard_log=tensorboard_log,
        _init_setup_model=False,
        **kwargs,
    )
    check_for_correct_spaces(model.env, obs_space, act_space)  # type: ignore[arg-type]
    model.observation_space, model.action_space = obs_space, act_space
    model._setup_model()
    _load_weights(model.policy, weights, f"{where}:policy.npz")
    _optimizer_from_parts(
        model.policy.optimizer,
        _key(opt, "param_groups", f"{w} 'optimizer'"),
        opt_arrays,
        list(model.policy.parameters()),
        f"{w} 'optimizer'",
    )
    for k, v in progress.items():
        setattr(model, k, v)
    model._current_progress_remaining = remaining
    if _bool(meta.get("has_ep_buffers", False), f"{w} 'has_ep_buffers'"):
        model.ep_info_buffer = deque(
            _episode_list(meta.get("ep_info_buffer", []), f"{w} 'ep_info_buffer'"), maxlen=kwargs["stats_window_size"]
        )
        model.ep_success_buffer = deque(
            _episode_list(meta.get("ep_success_buffer", []), f"{w} 'ep_success_buffer'"),
            maxlen=kwargs["stats_window_size"],
        )

    vecnorm = unwrap_vec_normalize(model.env)  # type: ignore[arg-type]
    saved_vn = meta.get("vec_normalize")
    normalization: dict[str, np.ndarray] = {}
    if (saved_vn is None) != ("normalization.npz" not in members):
        raise SchemaError(f"{w}: 'vec_normalize' settings and normalization.npz must come together")
    if saved_vn is not None:
        if vecnorm is None:
            raise SafeArchiveError(
                f"{where} was trained with VecNormalize but env has none: wrap it in VecNormalize to resume"
            )
        stats = _load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member_bytes, max_total_bytes)
        normalization = _restore_vec_normalize(vecnorm, saved_vn, stats, obs_space.shape[0], model.n_envs, where)
    elif vecnorm is not None:
        raise SafeArchiveError(f"{where} has no normalization statistics but env has a VecNormalize wrapper")

    if "resume.npz" in members and (restore_rng or not force_reset):
        resume = _load_npz(members["resume.npz"], f"{where}:resume.npz", max_member_bytes, max_total_bytes)
        rw = f"{where}:resume.npz"
        if not force_reset and "last_obs" in resume:
            shape = (model.n_envs, obs_space.shape[0])
            obs_dtype = resume["last_obs"].dtype
            if obs_dtype.kind != "f":
                raise SchemaError(f"{rw} array 'last_obs' has dtype {obs_dtype}; expected float32 or float64")
            model._last_obs = _array(resume, "last_obs", rw, shape, obs_dtype).copy()
            model._last_episode_starts = _array(resume, "last_episode_starts", rw, (model.n_envs,), np.bool_).copy()
            if "last_original_obs" in resume:
                model._last_original_obs = _array(
                    resume, "last_original_obs", rw, shape, resume["last_original_obs"].dtype
                ).copy()
        if restore_rng:
            _restore_rng(meta, resume, w, rw)
    return CheckpointArchive(model, dict(run_state), normalization, meta, "safe")


def _episode_list(items: Any, where: str) -> list:
    if not isinstance(items, list):
        raise SchemaError(f"{where} must be a list, got {_tname(items)}")
    out: list[Any] = []
    for i, item in enumerate(items):
        if isinstance(item, dict):
            out.append({k: _float(v, f"{where}[{i}].{k}") for k, v in item.items()})
        elif isinstance(item, bool):
            out.append(item)
        else:
            out.append(_float(item, f"{where}[{i}]"))
    return out


def _restore_rng(meta: dict, resume: dict, w: str, rw: str) -> None:
    rng = _obj(_key(meta, "rng", w), f"{w} 'rng'")
    py = _key(rng, "python", f"{w} 'rng'")
    if not (isinstance(py, list) and len(py) == 3 and isinstance(py[1], list) and len(py[1]) == 625):
        raise SchemaError(f"{w} 'rng'.python must be [version, list of 625 integers, gauss_next]")
    version = _int(py[0], f"{w} 'rng'.python[0]")
    internal = tuple(_int(v, f"{w} 'rng'.python[1]", 0) for v in py[1])
    gauss = None if py[2] is None else _float(py[2], f"{w} 'rng'.python[2]")
    npm = _obj(_key(rng, "numpy", f"{w} 'rng'"), f"{w} 'rng'.numpy")
    key = _array(resume, "numpy_rng_key", rw, (624,), np.uint32)
    torch_state = _array(
        resume, "torch_rng", rw, resume["torch_rng"].shape if "torch_rng" in resume else (0,), np.uint8
    )
    np_state = (
        "MT19937",
        key.copy(),
        _int(_key(npm, "pos", f"{w} 'rng'.numpy"), f"{w} 'rng'.numpy.pos", 0),
        _int(_key(npm, "has_gauss", f"{w} 'rng'.numpy"), f"{w} 'rng'.numpy.has_gauss", 0),
        _float(_key(npm, "cached_gaussian", f"{w} 'rng'.numpy"), f"{w} 'rng'.numpy.cached_gaussian"),
    )
    try:
        torch.set_rng_state(torch.from_numpy(torch_state.copy()))
        np.random.set_state(np_state)
        random.setstate((version, internal, gauss))
    except (RuntimeError, ValueError, TypeError) as exc:
        raise SchemaError(f"{rw}: invalid RNG state ({exc})") from exc


def _load_checkpoint_with_pickle(
    path: Path, env: Any, names: list[str], max_member: int, max_total: int, tensorboard_log: Any
) -> CheckpointArchive:
    """Legacy checkpoint (``state.json`` + ``model.zip`` + ``normalization.npz``) via PPO.load: trusted files only."""
    from stable_baselines3.common.vec_env import unwrap_vec_normalize

    where = str(path)
    _check_sizes(_open_zip(path, where).infolist(), max_member, max_total, where)
    if "data" in names and "policy.pth" in names:
        model = _ppo_load_trusted(path, env, tensorboard_log=tensorboard_log)
        return CheckpointArchive(model, {}, {}, {}, "sb3-pickle")
    members = _read_zip(path, where, max_member, max_total)
    if "model.zip" not in members:
        raise SafeArchiveError(f"{where}: legacy checkpoint lacks 'model.zip'")
    state = _obj(_parse_json(members.get("state.json", b"{}"), f"{where}:state.json"), f"{where}:state.json")
    model = _ppo_load_trusted(io.BytesIO(members["model.zip"]), env, tensorboard_log=tensorboard_log)
    normalization: dict[str, np.ndarray] = {}
    if "normalization.npz" in members:
        normalization = _load_npz(members["normalization.npz"], f"{where}:normalization.npz", max_member, max_total)
        vn: Any = unwrap_vec_normalize(model.env) if model.env is not None else None
        if vn is not None:
            vn.obs_rms.mean = normalization["obs_mean"].copy()
            vn.obs_rms.var = normalization["obs_var"].copy()
            vn.obs_rms.count = float(normalization["obs_count"])
            vn.ret_rms.mean = normalization["ret_mean"].copy()
            vn.ret_rms.var = normalization["ret_var"].copy()
            vn.ret_rms.count = float(normalization["ret_count"])
    state.pop("format", None)
    return CheckpointArchive(model, state, normalization, {}, "legacy-pickle")
