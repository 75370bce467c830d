"""A minimal OpenEXR writer (numpy + stdlib): single part, scanline, uncompressed, FLOAT channels.

Blender's Python has no OpenEXR bindings, and Blender's own EXR output is a multilayer file or
needs the compositor (whose API changed in 5.0). This writes exactly what the dataset format wants
(``depth/*.exr`` with channel ``Z``, ``normal/*.exr`` with ``X, Y, Z``), readable by
``datagen.dataset.read_depth``/``read_normal`` and any EXR reader. Layout per the OpenEXR file
specification: magic, version 2, header attributes, scanline offset table, one line per chunk.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from ..datagen.dataset import atomic_write_bytes

_MAGIC = struct.pack("<i", 20000630)
_FLOAT = 2


def _attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def exr_bytes(channels: dict[str, np.ndarray]) -> bytes:
    """Encode (H, W) float channels. Channel names are stored sorted, as the format requires."""
    if not channels:
        raise ValueError("no channels")
    names = sorted(channels)
    arrays = [np.ascontiguousarray(channels[n], dtype="<f4") for n in names]
    H, W = arrays[0].shape
    if any(a.shape != (H, W) for a in arrays):
        raise ValueError("all channels must have the same (H, W) shape")
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", _FLOAT, 0, 1, 1) for n in names) + b"\0"
    box = struct.pack("<iiii", 0, 0, W - 1, H - 1)
    header = b"".join(
        [
            _attr("channels", "chlist", chlist),
            _attr("compression", "compression", b"\0"),  # NO_COMPRESSION
            _attr("dataWindow", "box2i", box),
            _attr("displayWindow", "box2i", box),
            _attr("lineOrder", "lineOrder", b"\0"),  # INCREASING_Y
            _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
            _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
            _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        ]
    ) + b"\0"
    prefix = _MAGIC + struct.pack("<i", 2) + header
    line_bytes = 4 * W * len(names)
    chunk = 8 + line_bytes
    start = len(prefix) + 8 * H
    offsets = np.arange(H, dtype="<u8") * chunk + start
    stacked = np.stack(arrays, axis=1)  # (H, C, W): per line, each channel's pixels in turn
    lines = np.empty((H, chunk), dtype=np.uint8)
    lines[:, :4] = np.arange(H, dtype="<i4").view(np.uint8).reshape(H, 4)
    lines[:, 4:8] = np.frombuffer(struct.pack("<i", line_bytes), dtype=np.uint8)
    lines[:, 8:] = stacked.reshape(H, -1).view(np.uint8)
    return prefix + offsets.tobytes() + lines.tobytes()


def write_exr(path: str | os.PathLike[str], channels: dict[str, np.ndarray]) -> None:
    atomic_write_bytes(path, exr_bytes(channels))


def write_depth(path: str | os.PathLike[str], depth: np.ndarray) -> None:
    """Planar depth (H, W), metres, 0 = background, as channel ``Z`` (the dataset format)."""
    write_exr(path, {"Z": depth})


def write_normal(path: str | os.PathLike[str], normal: np.ndarray) -> None:
    """World-frame unit normals (H, W, 3), 0 = background, as channels X, Y, Z."""
    write_exr(path, {"X": normal[..., 0], "Y": normal[..., 1], "Z": normal[..., 2]})
