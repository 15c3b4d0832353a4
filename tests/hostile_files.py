"""Builders of hostile files for the tests of the pickle-free formats (tests/test_safe_files.py,
tests/test_serialization.py, tests/hostile_doors.py): a payload whose unpickling creates a marker
file (a harmless stand-in for arbitrary code), and zips that carry it."""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import IO

import torch


class Payload:
    """Unpickling this creates the marker file: a harmless stand-in for arbitrary code."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def rewrite_zip(
    src: Path | bytes,
    dst: Path | IO[bytes],
    replace: dict[str, bytes] | None = None,
    drop=(),
    add=None,
    compression: int = zipfile.ZIP_DEFLATED,
):
    """``src`` (a zip file or its bytes) written again to ``dst``: members ``replace``-d, ``drop``-ped
    and ``add``-ed; returns ``dst``."""
    data = src.read_bytes() if isinstance(src, Path) else src
    with zipfile.ZipFile(io.BytesIO(data)) as zin, zipfile.ZipFile(dst, "w", compression) as zout:
        for name in zin.namelist():
            if name not in drop:
                zout.writestr(name, (replace or {}).get(name, zin.read(name)))
        for name, blob in (add or {}).items():
            zout.writestr(name, blob)
    return dst


def sb3_bytes(model) -> bytes:
    """The plain SB3 zip of ``model``."""
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


def evil_sb3_zip(model, marker: Path, compression: int = zipfile.ZIP_STORED) -> bytes:
    """A plain SB3 zip whose ``data`` JSON has one extra ``":serialized:"`` entry (base64 pickle of the payload)."""
    raw = sb3_bytes(model)
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        data = json.loads(z.read("data"))
    data["evil"] = {":type:": "<class 'x'>", ":serialized:": base64.b64encode(pickle.dumps(Payload(marker))).decode()}
    out = io.BytesIO()
    rewrite_zip(raw, out, replace={"data": json.dumps(data).encode()}, compression=compression)
    return out.getvalue()


def evil_pth(marker: Path) -> bytes:
    """A torch ``.pth`` whose unpickling runs the payload (``__reduce__``)."""
    buf = io.BytesIO()
    torch.save(Payload(marker), buf)
    return buf.getvalue()
