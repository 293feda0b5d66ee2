"""String attributes of an EXR header read without the OpenEXR module (pure Python, bpy-free).

The pip OpenEXR module must never load inside a Blender process (it clashes with Blender's own
OpenEXR library and crashes it), yet the pipeline decides in that process whether a novel view's
EXR is current (its ``poiRenderKey``). The header of a single-part scanline EXR is: the magic
number 20000630, a 4-byte version field, then attributes ``name\\0 type\\0 size(int32 LE) value``
up to an empty name (OpenEXR file layout). Only the header is read, never the pixels.
"""
from __future__ import annotations

import struct
from pathlib import Path

from ..core.errors import InputError

EXR_MAGIC = 20000630
MAX_HEADER_BYTES = 1 << 20


def _cstring(data: bytes, pos: int, path) -> tuple[str, int]:
    end = data.find(b"\0", pos)
    if end < 0 or end - pos > 255:
        raise InputError(path, "truncated or damaged EXR header")
    return data[pos:end].decode("latin-1"), end + 1


def read_string_attributes(path) -> dict[str, str]:
    """Every attribute of type ``string`` in the (first) header of the EXR at ``path``."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_HEADER_BYTES)
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None
    if len(data) < 8 or struct.unpack_from("<i", data, 0)[0] != EXR_MAGIC:
        raise InputError(path, "not an OpenEXR file")
    pos, out = 8, {}
    while True:
        if pos >= len(data):
            raise InputError(path, "truncated or damaged EXR header")
        name, pos = _cstring(data, pos, path)
        if not name:
            return out
        kind, pos = _cstring(data, pos, path)
        if pos + 4 > len(data):
            raise InputError(path, "truncated or damaged EXR header")
        (size,) = struct.unpack_from("<i", data, pos)
        pos += 4
        if size < 0 or pos + size > len(data):
            raise InputError(path, "truncated or damaged EXR header")
        if kind == "string":
            out[name] = data[pos:pos + size].decode("utf-8", errors="replace")
        pos += size


def read_string_attribute(path, name: str) -> str | None:
    """One string attribute of the header (None when the file has no such attribute)."""
    return read_string_attributes(path).get(name)
