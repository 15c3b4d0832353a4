"""Typed readers of the archives' JSON and arrays: each value checked for its type, range and
shape, or a ``SchemaError`` naming where.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from etc_gym.agents.serialization.errors import SchemaError
from etc_gym.agents.serialization.safe_zip import SHOWN_CHARACTERS, short_names
from etc_gym.checks import integer, real_number, short_repr
from etc_gym.errors import InvalidInputError

__all__ = [
    "FORMAT_VERSION",
    "MAX_TRAIN_DT",
    "MAX_FILE_INTEGER",
    "parse_json",
    "dump_json",
    "json_type_name",
    "read_object",
    "required_key",
    "read_int",
    "read_float",
    "read_bool",
    "read_str",
    "read_int_list",
    "read_betas",
    "check_metadata",
    "check_header",
    "checked_array",
]

FORMAT_VERSION = 1
"""The newest version of the trigger and checkpoint formats: this code reads versions 1 to this one."""


def _reject_constant(token: str) -> Any:
    raise InvalidInputError(f"non-finite number {token} is not allowed in JSON")


def parse_json(data: bytes, where: str) -> Any:
    """The JSON value of ``data`` (UTF-8; ``NaN`` and ``Infinity`` refused).

    :raises SchemaError: not valid JSON, or nested too deeply.
    """
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise SchemaError(f"{where} is not valid JSON: {exc}") from exc
    except RecursionError:
        raise SchemaError(
            f"{where} is nested too deeply (lists or objects inside each other) to be a settings file"
        ) from None


def dump_json(obj: Any, where: str) -> bytes:
    """``obj`` as indented JSON bytes (finite numbers only).

    :raises SchemaError: a value JSON cannot hold.
    """
    try:
        return json.dumps(obj, indent=1, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"cannot write {where}: {exc} (only JSON values with finite numbers are allowed)") from exc


def json_type_name(value: Any) -> str:
    """The JSON name of ``value``'s type (``object``, ``list``, ``string``, ``boolean``, ``null``, ``number``)."""
    return {dict: "object", list: "list", str: "string", bool: "boolean", type(None): "null"}.get(
        type(value), "number" if isinstance(value, (int, float)) else type(value).__name__
    )


def _of_type(value: Any, kind: type, what: str, where: str) -> Any:
    if not isinstance(value, kind):
        raise SchemaError(f"{where} must be {what}, got a {json_type_name(value)}")
    return value


def read_object(value: Any, where: str) -> dict:
    """``value`` if it is a JSON object; else a :class:`SchemaError` naming ``where``."""
    return _of_type(value, dict, "a JSON object", where)


def required_key(obj: dict, key: str, where: str) -> Any:
    """``obj[key]``; a :class:`SchemaError` naming ``where`` and the keys present if it is missing."""
    if key not in obj:
        raise SchemaError(
            f"{where} lacks the required key {key!r} (keys present: {short_names(sorted(map(str, obj)))})"
        )
    return obj[key]


MAX_TRAIN_DT = 1000.0
"""Longest training check period [s] a trigger file may state (the built-in plants train at 3 to 15 ms)."""
MAX_FILE_INTEGER = 2**63 - 1
"""Largest integer a field of a trigger file or a checkpoint may hold (int64, what numpy and torch count in)."""


def read_int(value: Any, where: str, minimum: int | None = None, maximum: int = MAX_FILE_INTEGER) -> int:
    """A JSON integer (not a boolean or a float) in ``[minimum, maximum]``; else a :class:`SchemaError`."""
    if json_type_name(value) != "number" or not isinstance(value, int):  # a boolean, a float, a string, ...
        raise SchemaError(
            f"{where} must be an integer, got {json_type_name(value)} {short_repr(value, SHOWN_CHARACTERS)}"
        )
    low = -MAX_FILE_INTEGER - 1 if minimum is None else minimum
    return integer(value, where, minimum=low, maximum=maximum, error=SchemaError)


def read_float(
    value: Any, where: str, positive: bool = False, nonneg: bool = False, maximum: float | None = None
) -> float:
    """A finite JSON number (``> 0`` if ``positive``, ``>= 0`` if ``nonneg``, ``<= maximum``); a JSON
    integer too large for a float is refused, not an ``OverflowError``.

    :raises SchemaError: naming ``where``.
    """
    if json_type_name(value) != "number":  # a boolean, a string, null, ...
        raise SchemaError(
            f"{where} must be a number, got {json_type_name(value)} {short_repr(value, SHOWN_CHARACTERS)}"
        )
    if positive:
        return real_number(value, where, minimum=0.0, low_open=True, maximum=maximum, error=SchemaError)
    if nonneg:
        return real_number(value, where, minimum=0.0, maximum=maximum, error=SchemaError)
    return real_number(value, where, maximum=maximum, error=SchemaError)


def read_bool(value: Any, where: str) -> bool:
    """A JSON ``true`` or ``false``; else a :class:`SchemaError`."""
    if not isinstance(value, bool):
        raise SchemaError(
            f"{where} must be true or false, got {json_type_name(value)} {short_repr(value, SHOWN_CHARACTERS)}"
        )
    return value


def read_str(value: Any, where: str, allowed: tuple[str, ...] | None = None) -> str:
    """A JSON string (one of ``allowed`` if given); else a :class:`SchemaError`."""
    if not isinstance(value, str):
        raise SchemaError(
            f"{where} must be a string, got {json_type_name(value)} {short_repr(value, SHOWN_CHARACTERS)}"
        )
    if allowed is not None and value not in allowed:
        raise SchemaError(f"{where} is {short_repr(value, SHOWN_CHARACTERS)}; allowed: {list(allowed)}")
    return value


def read_int_list(value: Any, where: str) -> list[int]:
    """A JSON list of positive integers; else a :class:`SchemaError`."""
    if not isinstance(value, list):
        raise SchemaError(f"{where} must be a list of positive integers, got {json_type_name(value)}")
    return [read_int(v, f"{where}[{i}]", 1) for i, v in enumerate(value)]


def read_betas(value: Any, where: str) -> tuple[float, float]:
    """Adam's ``betas``: two numbers in ``[0, 1)``; else a :class:`SchemaError`."""
    if not isinstance(value, list) or len(value) != 2:
        raise SchemaError(f"{where} must be a list of 2 numbers in [0, 1)")
    betas = (read_float(value[0], where), read_float(value[1], where))
    if not all(0.0 <= b < 1.0 for b in betas):
        raise SchemaError(f"{where} must be 2 numbers in [0, 1), got {list(betas)}")
    return betas


_METADATA_CHECKS: dict[str, Any] = {
    "plant": lambda v, w: read_str(v, w),
    "seed": lambda v, w: read_int(v, w, 0, 2**32 - 1),
    "timesteps": lambda v, w: read_int(v, w, 0),
    "update_cost": lambda v, w: read_float(v, w, nonneg=True),
    "train_dt": lambda v, w: None if v is None else read_float(v, w, positive=True, maximum=MAX_TRAIN_DT),
    "shield_rho": lambda v, w: None if v is None else _rho(v, w),
    "train_env": lambda v, w: dict(read_object(v, w)),
    "train_scenarios": lambda v, w: (
        None if v is None else [read_str(x, f"{w}[{i}]") for i, x in enumerate(_list(v, w))]
    ),
    "train_scenario_scale": lambda v, w: read_float(v, w, positive=True),
    "source": lambda v, w: read_str(v, w),
    "converted_from": lambda v, w: read_str(v, w),
}
"""The training metadata of a trigger file that etc-gym reads, each with its type and range check."""


def _rho(value: Any, where: str) -> float:
    rho = read_float(value, where)
    if not 0.0 <= rho < 1.0:
        raise SchemaError(f"{where} must be a number in [0, 1) (the certificate's rho), got {rho}")
    return rho


def _list(value: Any, where: str) -> list:
    return _of_type(value, list, "a list", where)


def check_metadata(metadata: dict, where: str) -> dict:
    """The training metadata with every field etc-gym reads type- and range-checked
    (``train_dt > 0``, ``shield_rho`` in ``[0, 1)``, ...); other fields are kept as they are
    (plain JSON, used by nothing).

    :raises SchemaError: naming the field.
    """
    return {k: _METADATA_CHECKS[k](v, f"{where}.{k}") if k in _METADATA_CHECKS else v for k, v in metadata.items()}


def check_header(obj: Any, fmt: str, where: str) -> dict:
    """The settings object of an archive, after checking its ``format`` is ``fmt`` and its
    ``version`` one this code reads.

    :raises SchemaError: another format, a newer version, or a malformed header.
    """
    obj = read_object(obj, where)
    got = read_str(required_key(obj, "format", where), f"{where} 'format'")
    if got != fmt:
        raise SchemaError(f"{where} 'format' is {short_repr(got, SHOWN_CHARACTERS)}, expected {fmt!r}")
    version = read_int(required_key(obj, "version", where), f"{where} 'version'", 1)
    if version > FORMAT_VERSION:
        raise SchemaError(f"{where} has format version {version}; this code reads versions 1..{FORMAT_VERSION}")
    return obj


def checked_array(arrays: dict, key: str, where: str, shape: tuple, dtype: Any, finite: bool = True) -> np.ndarray:
    """``arrays[key]``, checked to be there with this ``shape`` and ``dtype`` (and finite, if ``finite``).

    :raises SchemaError: naming the array and what differs.
    """
    if key not in arrays:
        raise SchemaError(f"{where} lacks array {key!r} (present: {short_names(sorted(arrays))})")
    arr = arrays[key]
    if arr.shape != tuple(shape):
        raise SchemaError(f"{where} array {key!r} has shape {arr.shape}, expected {tuple(shape)}")
    if arr.dtype != np.dtype(dtype):
        raise SchemaError(f"{where} array {key!r} has dtype {arr.dtype}, expected {np.dtype(dtype)}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise SchemaError(f"{where} array {key!r} contains NaN or infinite values")
    return arr
