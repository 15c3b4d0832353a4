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

Subfolders hold generated code (:func:`trusted_folder`): ``snapshots/`` the kernel source of the
built-in plants (:mod:`etc_gym.plants.snapshot`), ``jit/`` the compiled step's modules and, in
``jit/__pycache__`` (or a subfolder of ``$NUMBA_CACHE_DIR``), numba's cache files, which numba
unpickles (:mod:`etc_gym.envs.jit_module`).  Code runs from them, so every one of these folders
is used only when it is owned by the user and writable by no one else (:func:`trusted_subfolder`,
:func:`trusted_external_folder`; missing ones are created owner-only, whatever the umask), as
Python's own ``.pyc`` files are trusted.  A snapshot is bound to the analysis file it was written with: an edited
analysis file is not read through its snapshot but through :func:`~etc_gym.plants.analysis.analyze`
and its checks.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import warnings
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym.atomic import atomic_write_text, read_regular_file
from etc_gym.errors import EtcGymError, EtcGymWarning, InvalidInputError
from etc_gym.plants.spec import SPEC_VERSION, PlantSpec
from etc_gym.variables import cache_folder

if TYPE_CHECKING:
    from etc_gym.theory.taylor import Coefficient

__all__ = [
    "ARRAY_KEYS",
    "CacheWarning",
    "UntrustedCacheError",
    "cache_dir",
    "cache_path",
    "code_folder",
    "content_checksum",
    "MAX_CACHE_BYTES",
    "data_from_text",
    "read_data",
    "read_owned_text",
    "trusted_external_folder",
    "trusted_folder",
    "trusted_subfolder",
    "warn_refused",
    "write_data",
]


class CacheWarning(EtcGymWarning):
    """A cached analysis was not used (unreadable, stale, for another spec, altered or inconsistent)."""


ARRAY_KEYS = ("A", "B", "K", "T", "A1", "A2", "B2", "K11", "K12", "A21", "A_K", "E", "M", "M_inv", "K1", "Q", "P")
"""The matrices of an analysis, stored as nested lists."""


def cache_dir() -> Path:
    """Directory of the on-disk analysis cache (``$ETC_GYM_CACHE`` or ``~/.cache/etc_gym``,
    :func:`etc_gym.variables.cache_folder`)."""
    return cache_folder()


def cache_path(spec: PlantSpec, order: int) -> Path:
    """The cache file of ``spec``'s analysis at manifold ``order``."""
    return cache_dir() / f"{spec.name}-{spec.fingerprint()}-order{order}.json"


class UntrustedCacheError(EtcGymError, PermissionError):
    """A cache folder that others could write to (or that is not the user's): its code is not run."""


def _check_owned(path: Path, follow: bool) -> None:
    """Raise :class:`UntrustedCacheError` unless ``path`` is a folder of the user's, writable only by them."""
    info = os.stat(path) if follow else os.lstat(path)
    if stat.S_ISLNK(info.st_mode):
        raise UntrustedCacheError(f"cache folder {path} is a symbolic link")
    if not stat.S_ISDIR(info.st_mode):
        raise UntrustedCacheError(f"cache folder {path} is not a folder")
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        raise UntrustedCacheError(f"cache folder {path} is owned by another user (uid {info.st_uid})")
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise UntrustedCacheError(
            f"cache folder {path} is writable by others (mode {stat.S_IMODE(info.st_mode):o}); "
            f"make it the user's alone (chmod go-w {path}) or set ETC_GYM_CACHE to another folder"
        )


def trusted_folder(name: str) -> Path:
    """The subfolder ``name`` of :func:`cache_dir` for generated code, created (owner-only) if missing.

    Both the cache folder (a symbolic link to a folder is followed) and the subfolder (not a
    symbolic link) must be owned by the user and writable by no one else.

    :raises UntrustedCacheError: if they are not; :raises OSError: if they cannot be created.
    """
    root = cache_dir()
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    _check_owned(root, follow=True)
    return trusted_subfolder(root, name)


def trusted_subfolder(folder: Path, name: str) -> Path:
    """``folder / name`` (``folder`` already checked, e.g. by :func:`trusted_folder`), created owner-only
    (mode 700) if missing, and checked: not a symbolic link, the user's, writable by no one else.

    :raises UntrustedCacheError: if it is not; :raises OSError: if it cannot be created.
    """
    sub = folder / name
    try:
        sub.mkdir(mode=0o700)
    except FileExistsError:
        pass
    _check_owned(sub, follow=False)
    return sub


def trusted_external_folder(path: Path, variable: str) -> Path:
    """A folder outside the cache that an environment variable names (``NUMBA_CACHE_DIR``), created
    owner-only if missing, and checked as the cache folder is (a link to a folder is followed): the
    user's, writable by no one else (a shared ``/tmp``-like folder of mode 1777 is refused).

    :raises UntrustedCacheError: if it is not (naming ``variable``); :raises OSError: if it cannot be created.
    """
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    try:
        _check_owned(path, follow=True)
    except UntrustedCacheError as exc:
        raise UntrustedCacheError(f"{variable}: {exc} (or point {variable} to a folder of your own)") from None
    return path


_REFUSED: set[str] = set()


def code_folder(name: str) -> Path | None:
    """:func:`trusted_folder` ``name``, or None with a :class:`CacheWarning` (once per folder and
    reason) if it is refused or cannot be made: the caller then works without it (no cached code)."""
    try:
        return trusted_folder(name)
    except OSError as exc:
        warn_refused(exc)
        return None


def warn_refused(exc: OSError) -> None:
    """A :class:`CacheWarning` that a folder of generated code is not used, and why (once per reason)."""
    reason = str(exc)
    if reason not in _REFUSED:
        _REFUSED.add(reason)
        warnings.warn(f"etc-gym's cache of generated code is not used: {reason}", CacheWarning, stacklevel=4)


def content_checksum(content: dict[str, Any]) -> str:
    """The SHA-256 of a JSON object's canonical text (what every cache file carries as ``checksum``)."""
    return _checksum(content)


def read_owned_text(path: Path) -> str | None:
    """The text of ``path`` if it is a regular file of the user's (opened without following a symbolic
    link) of at most :data:`MAX_CACHE_BYTES`, else None (missing, a link, someone else's, too large,
    unreadable or not UTF-8)."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return None
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode) or (hasattr(os, "getuid") and info.st_uid != os.getuid()):
            return None
        if info.st_size > MAX_CACHE_BYTES:
            return None
        try:
            return handle.read(MAX_CACHE_BYTES + 1).decode("utf-8")
        except (OSError, UnicodeDecodeError):
            return None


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
        raise InvalidInputError("not a JSON object")
    if raw.get("version") != SPEC_VERSION:
        raise InvalidInputError(f"stale cache format (version {raw.get('version')!r}, expected {SPEC_VERSION})")
    checksum = raw.pop("checksum", None)
    if checksum != _checksum(raw):
        raise InvalidInputError("its checksum does not match its content (the file was altered or damaged)")
    if raw.get("spec_fingerprint") != spec.fingerprint() or raw.get("order") != order:
        raise InvalidInputError("it was written for another spec or order")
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


def data_from_text(spec: PlantSpec, order: int, text: str) -> dict[str, Any]:
    """The analysis data in ``text`` (a cache file's content) with :func:`read_data`'s checks.

    ``spec`` needs only its ``fingerprint()`` and the lengths of ``states`` and ``inputs``.

    :raises ValueError: for a text :func:`read_data` would not use.
    """
    return _from_json(spec, order, text)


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
