"""Bounded zip reading: sizes checked before and while decompressing, pickled members refused,
``.npz`` without pickle.
"""

from __future__ import annotations

import collections
import io
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from etc_gym.agents.serialization.errors import ArchiveTooLargeError, PickleRefusedError, SafeArchiveError, SchemaError
from etc_gym.atomic import atomic_write_bytes
from etc_gym.checks import short_repr

__all__ = [
    "DEFAULT_MAX_MEMBER_BYTES",
    "DEFAULT_MAX_TOTAL_BYTES",
    "SHOWN_CHARACTERS",
    "short_names",
    "pickle_reason",
    "content_pickle_reason",
    "read_limited",
    "check_sizes",
    "open_zip",
    "read_zip",
    "member_names",
    "refuse_pickle",
    "existing_file",
    "npz_bytes",
    "load_npz",
    "write_zip_atomically",
]

DEFAULT_MAX_MEMBER_BYTES = 64 * 1024**2
"""Largest uncompressed member of an archive read by default (checked before decompression)."""
DEFAULT_MAX_TOTAL_BYTES = 256 * 1024**2
"""Largest uncompressed total of an archive read by default."""
SHOWN_CHARACTERS = 80
"""Characters of a file's value shown in an error message (a hostile file's value may be megabytes)."""
_CHUNK = 1 << 20
_OPT_IN = (
    "allow_pickle=True (command line: --allow-pickle; only for files you trust: it runs SB3's PPO.load, "
    "which unpickles)"
)


def short_names(items: Any, limit: int = 8) -> str:
    """A short list of names for a message: the first ``limit`` (each cut to 60 characters) and how many more."""
    items = list(items)
    shown = [repr(str(i)[:60]) for i in items[:limit]]
    more = f", ... and {len(items) - limit} more" if len(items) > limit else ""
    return "[" + ", ".join(shown) + more + "]"


def pickle_reason(name: str) -> str | None:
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


def content_pickle_reason(name: str, data: bytes) -> str | None:
    """Why these bytes look pickled (pickle protocol 2+ opcode, torch zip, ':serialized:'), or None."""
    if len(data) >= 2 and data[0] == 0x80 and 2 <= data[1] <= 5:
        return f"{name!r} is raw pickle data (protocol {data[1]})"
    if b":serialized:" in data and name.endswith(".json"):
        return f"{name!r} contains SB3 ':serialized:' (cloudpickle) entries"
    return None


def read_limited(stream: Any, declared: int, limit: int, name: str, total_so_far: int, max_total: int) -> bytes:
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


def check_sizes(infos: list[zipfile.ZipInfo], max_member: int, max_total: int, where: str) -> None:
    """Refuse members whose declared uncompressed sizes exceed ``max_member`` each or ``max_total``
    together, before anything is decompressed.

    :raises ArchiveTooLargeError: naming ``where`` and the member.
    """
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


def open_zip(source: Path | bytes, where: str) -> zipfile.ZipFile:
    """The zip archive at ``source`` (a path, or the bytes of a member that is itself a zip).

    :raises SafeArchiveError: not a readable zip archive.
    """
    try:
        return zipfile.ZipFile(io.BytesIO(source) if isinstance(source, bytes) else source)
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise SafeArchiveError(f"{where} is not a readable zip archive (corrupt or not a zip): {exc}") from exc


def read_zip(
    source: Path | bytes, where: str, max_member: int, max_total: int, names: list[str] | None = None
) -> dict[str, bytes]:
    """Members of a zip (those in ``names``, or all), bounded in size (checked before decompression
    and while reading); duplicate names and encrypted members are refused.

    :raises SafeArchiveError: a corrupt archive, duplicate or encrypted members.
    :raises ArchiveTooLargeError: a member or the total over its bound.
    """
    with open_zip(source, where) as archive:
        infos = archive.infolist()
        seen = [i.filename for i in infos]
        if len(set(seen)) != len(seen):
            duplicates = sorted({n for n, c in collections.Counter(seen).items() if c > 1})
            raise SafeArchiveError(f"{where}: duplicate member names {short_names(duplicates)}")
        for info in infos:
            if info.flag_bits & 0x1:
                raise SafeArchiveError(f"{where}: member {info.filename!r} is encrypted")
        wanted = [i for i in infos if names is None or i.filename in names]
        check_sizes(wanted, max_member, max_total, where)
        out: dict[str, bytes] = {}
        total = 0
        try:
            for info in wanted:
                with archive.open(info) as stream:
                    out[info.filename] = read_limited(
                        stream, info.file_size, max_member, f"{where}:{info.filename}", total, max_total
                    )
                total += len(out[info.filename])
        except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError) as exc:
            raise SafeArchiveError(f"{where} is corrupt: {exc}") from exc
    return out


def member_names(path: Path, where: str) -> list[str]:
    """The member names of the zip at ``path`` (nothing decompressed)."""
    with open_zip(path, where) as archive:
        return archive.namelist()


def refuse_pickle(reasons: list[str], where: str) -> None:
    """Raise :class:`PickleRefusedError` listing ``reasons`` (why members are pickled), if there are any."""
    if reasons:
        listed = "; ".join(reasons[:4]) + (f"; and {len(reasons) - 4} more" if len(reasons) > 4 else "")
        raise PickleRefusedError(
            f"{where} holds pickled data, which would execute code when loaded: {listed}. "
            f"Refused. To load it anyway pass {_OPT_IN}; an old etc-gym trigger file converts once with "
            "'etc-gym convert-trigger OLD NEW' (convert_legacy_trigger)."
        )


def existing_file(path: Path | str) -> Path:
    """``path`` as a :class:`~pathlib.Path` of an existing regular file.

    :raises SafeArchiveError: no such file, or not a file.
    """
    path = Path(path)
    if not path.exists():
        raise SafeArchiveError(f"no such file: {path}")
    if not path.is_file():
        raise SafeArchiveError(f"{path} is not a file")
    return path


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The ``.npz`` file of ``arrays`` (numeric arrays, no pickle) as bytes."""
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
            f"{where} declares shape {short_repr(tuple(shape), SHOWN_CHARACTERS)} of {dtype} ({count * dtype.itemsize} bytes) but holds "
            f"{data_bytes} bytes of data"
        )


def load_npz(data: bytes, where: str, max_member: int, max_total: int) -> dict[str, np.ndarray]:
    """Arrays of an .npz (sizes of its inner zip checked first; object arrays refused)."""
    with open_zip(data, where) as inner:
        names = inner.namelist()
    bad = [n for n in names if not n.endswith(".npy")]
    if bad:
        raise SchemaError(f"{where} holds members that are not .npy arrays: {short_names(bad)}")
    raw = read_zip(data, where, max_member, max_total)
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


def write_zip_atomically(path: Path | str, members: dict[str, bytes]) -> Path:
    """Write a deflated zip of ``members`` (name -> bytes) to ``path`` atomically; returns the path."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, blob in members.items():
            archive.writestr(name, blob)
    return atomic_write_bytes(path, buf.getvalue())
