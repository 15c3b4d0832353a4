"""The on-disk cache of plant analyses: every number and polynomial coefficient, as JSON.

A cache hit does no symbolic work at all (no linearization, no series, no sympy parsing).  Files
live in ``$ETC_GYM_CACHE`` (default ``~/.cache/etc_gym``), one per spec fingerprint and order;
they hold plain data only (numbers, exact fractions as ``"p/q"`` strings) and are written
atomically.  Every file carries the fingerprint of the spec it was computed for and a SHA-256
checksum of its own content; a file that is unreadable, not a regular file, too large, stale, for
another spec or altered is ignored with a :class:`CacheWarning` (the analysis is recomputed and
rewritten).  The checksum only detects damage: whoever can write the file can recompute it.  So
:func:`etc_gym.plants.analysis.analyze` also checks what it reads against the plant's equations:
the linear parts (``A``, ``B``, ``K``, the split, ``E``, ``M``, ``K1``, ``Q``, the eigenvalues)
are recomputed from the spec and compared, ``p`` and the leading term must be the stored series',
``E`` and ``P`` must solve their equations, and the manifold and the reduced dynamics must fit the
vector field.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from etc_gym.atomic import atomic_write_text, read_regular_file
from etc_gym.plants.spec import SPEC_VERSION, PlantSpec
from etc_gym.theory.center_manifold import Coefficient

__all__ = ["ARRAY_KEYS", "MAX_CACHE_BYTES", "CacheWarning", "cache_dir", "cache_path", "read_data", "write_data"]


class CacheWarning(UserWarning):
    """A cached analysis was not used (unreadable, stale, for another spec, altered or inconsistent)."""


ARRAY_KEYS = ("A", "B", "K", "T", "A1", "A2", "B2", "K11", "K12", "A21", "A_K", "E", "M", "M_inv", "K1", "Q", "P")
"""The matrices of an analysis, stored as nested lists."""


def cache_dir() -> Path:
    """Directory of the on-disk analysis cache (``$ETC_GYM_CACHE`` or ``~/.cache/etc_gym``)."""
    return Path(os.environ.get("ETC_GYM_CACHE", Path.home() / ".cache" / "etc_gym"))


def cache_path(spec: PlantSpec, order: int) -> Path:
    """The cache file of ``spec``'s analysis at manifold ``order``."""
    return cache_dir() / f"{spec.name}-{spec.fingerprint()}-order{order}.json"


def _encode_coefficient(c: Coefficient) -> str | float:
    return f"{c.numerator}/{c.denominator}" if isinstance(c, Fraction) else float(c)


def _decode_coefficient(c: str | float) -> Coefficient:
    return Fraction(c) if isinstance(c, str) else float(c)


def _encode_parts(parts: dict[int, list[dict]]) -> dict[str, list[list]]:
    return {
        str(d): [[[list(mono), _encode_coefficient(c)] for mono, c in sorted(p.items())] for p in ps]
        for d, ps in parts.items()
    }


def _decode_parts(data: dict[str, list[list]]) -> dict[int, list[dict]]:
    return {int(d): [{tuple(mono): _decode_coefficient(c) for mono, c in p} for p in ps] for d, ps in data.items()}


def _checksum(content: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _to_json(spec: PlantSpec, order: int, data: dict[str, Any]) -> str:
    out: dict[str, Any] = {key: np.asarray(data[key], dtype=float).tolist() for key in ARRAY_KEYS}
    eig = np.asarray(data["eigenvalues"], dtype=complex)
    out.update(
        version=SPEC_VERSION,
        k=int(data["k"]),
        eigenvalues_real=eig.real.tolist(),
        eigenvalues_imag=eig.imag.tolist(),
        reduced_exponent=int(data["reduced_exponent"]),
        reduced_leading=np.asarray(data["reduced_leading"], dtype=float).tolist(),
        is_polynomial=bool(data["is_polynomial"]),
        taylor_degree=data["taylor_degree"],
        zero_tolerance=float(data["zero_tolerance"]),
        series_parts=_encode_parts(data["series_parts"]),
        series_reduced=_encode_parts(data["series_reduced"]),
        spec_fingerprint=spec.fingerprint(),
        order=int(order),
    )
    out["checksum"] = _checksum(out)
    return json.dumps(out)


def _from_json(spec: PlantSpec, order: int, text: str) -> dict[str, Any]:
    raw = json.loads(text)
    if not isinstance(raw, dict):
        raise ValueError("not a JSON object")
    if raw.get("version") != SPEC_VERSION:
        raise ValueError(f"stale cache format (version {raw.get('version')!r}, expected {SPEC_VERSION})")
    checksum = raw.pop("checksum", None)
    if checksum != _checksum(raw):
        raise ValueError("its checksum does not match its content (the file was altered or damaged)")
    if raw.get("spec_fingerprint") != spec.fingerprint() or raw.get("order") != order:
        raise ValueError("it was written for another spec or order")
    n, m = len(spec.states), len(spec.inputs)
    data: dict[str, Any] = {key: np.array(raw[key], dtype=float) for key in ARRAY_KEYS}
    data["A"] = data["A"].reshape(n, n)
    data["B"] = data["B"].reshape(n, m)
    data["K"] = data["K"].reshape(m, n)
    data.update(
        k=int(raw["k"]),
        eigenvalues=np.array(raw["eigenvalues_real"]) + 1j * np.array(raw["eigenvalues_imag"]),
        reduced_exponent=int(raw["reduced_exponent"]),
        reduced_leading=np.asarray(raw["reduced_leading"], dtype=float),
        is_polynomial=bool(raw["is_polynomial"]),
        taylor_degree=raw["taylor_degree"],
        zero_tolerance=float(raw["zero_tolerance"]),
        series_parts=_decode_parts(raw["series_parts"]),
        series_reduced=_decode_parts(raw["series_reduced"]),
    )
    return data


MAX_CACHE_BYTES = 64 * 1024**2
"""Largest cache file read (the MIP at order 8 needs under 1 MiB)."""


def read_data(spec: PlantSpec, order: int) -> dict[str, Any] | None:
    """The cached analysis data of ``spec`` at ``order``, or None (no file; or a bad one, with a warning).

    A path that is not a regular file (a FIFO, a device, a folder) or larger than
    :data:`MAX_CACHE_BYTES` is a bad file.  What a file holds is checked further against the spec by
    :func:`etc_gym.plants.analysis.verify_analysis`.
    """
    path = cache_path(spec, order)
    try:
        data = read_regular_file(path, MAX_CACHE_BYTES)
        return None if data is None else _from_json(spec, order, data.decode("utf-8"))
    except Exception as exc:  # noqa: BLE001 - any bad file: the caller recomputes and overwrites it
        warnings.warn(f"analysis cache {path} not used: {exc}; recomputing", CacheWarning, stacklevel=3)
        return None


def write_data(spec: PlantSpec, order: int, data: dict[str, Any]) -> None:
    """Store the analysis data atomically (silently skipped on a read-only file system)."""
    try:
        atomic_write_text(cache_path(spec, order), _to_json(spec, order, data))
    except OSError:  # read-only home: the in-memory cache still works
        pass
