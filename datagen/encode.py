"""The project's one encoder of each file type it writes: PNG, OpenEXR and PLY, as bytes.

numpy and the standard library only (``zlib``, ``struct``): Blender's bundled Python, which has
numpy but neither Pillow, OpenEXR's bindings nor trimesh, writes datasets through these exactly
like the renderer does. Readers stay elsewhere (:mod:`datagen.dataset` reads EXR with the OpenEXR
bindings and PNG with Pillow; they read what this writes, a test checks it).

- :func:`png_bytes`: 8-bit grey, grey + alpha, RGB or RGBA, 16-bit grey (the PNG 1.2 spec;
  filter type 4, Paeth, on every row, zlib level 6). Deterministic.
- :func:`exr_bytes`: a single-part scanline OpenEXR of FLOAT (32-bit) channels, uncompressed or
  ZIP (16 lines per block, OpenEXR's byte split and delta predictor, then zlib), as the OpenEXR
  file-layout document describes; channels stored in name order, as the format requires.
- :func:`ply_bytes`: binary little-endian PLY, float32 ``x y z`` vertices and triangles as
  ``list uchar int vertex_indices`` (what trimesh and Blender's importer read).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

# ----------------------------------------------------------------------------------------------
# PNG

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: PNG colour types by channel count: grey, grey + alpha, RGB, RGBA.
_PNG_COLOUR_TYPES = {1: 0, 2: 4, 3: 2, 4: 6}


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + kind
        + data
        + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )


def _paeth_filtered(rows: np.ndarray, bpp: int) -> np.ndarray:
    """Rows (H, N) of raw bytes -> PNG filter type 4 (Paeth) bytes, vectorised: the predictor
    reads only raw neighbours (left a, up b, up-left c), so every row filters at once."""
    raw = rows.astype(np.int16)
    a = np.zeros_like(raw)
    a[:, bpp:] = raw[:, :-bpp]
    b = np.zeros_like(raw)
    b[1:] = raw[:-1]
    c = np.zeros_like(raw)
    c[1:, bpp:] = raw[:-1, :-bpp]
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
    return ((raw - pred) & 0xFF).astype(np.uint8)


def png_bytes(image: np.ndarray, compress_level: int = 6) -> bytes:
    """Encode ``image`` as a PNG.

    image: (H, W) uint8 or uint16 (grey, 16-bit for uint16), or (H, W, C) uint8 with C = 1 (grey),
    2 (grey + alpha), 3 (RGB) or 4 (RGBA; straight alpha, as PNG defines it). Raises ValueError
    for anything else (other dtypes are not silently converted).
    """
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] not in _PNG_COLOUR_TYPES:
        raise ValueError(
            f"PNG needs an (H, W) or (H, W, 1|2|3|4) image, got shape {np.shape(image)}"
        )
    if a.dtype == np.uint16:
        if a.shape[2] != 1:
            raise ValueError("16-bit PNG is written for grey images only")
        depth, samples = 16, a.astype(">u2")
    elif a.dtype == np.uint8:
        depth, samples = 8, a
    else:
        raise ValueError(f"PNG needs uint8 (or uint16 grey) pixels, got {a.dtype}")
    H, W, C = a.shape
    rows = np.ascontiguousarray(samples).view(np.uint8).reshape(H, -1)
    filtered = _paeth_filtered(rows, bpp=C * depth // 8)
    body = np.empty((H, rows.shape[1] + 1), dtype=np.uint8)
    body[:, 0] = 4
    body[:, 1:] = filtered
    ihdr = struct.pack(">IIBBBBB", W, H, depth, _PNG_COLOUR_TYPES[C], 0, 0, 0)
    return (
        PNG_SIGNATURE
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(body.tobytes(), compress_level))
        + _png_chunk(b"IEND", b"")
    )


def png_header(data: bytes) -> tuple[int, int, int, int]:
    """``(width, height, bit depth, colour type)`` from the start of a PNG file; ValueError when
    it is not one. Colour type 6 is RGBA, 2 RGB, 0 grey, 4 grey + alpha, 3 palette."""
    if len(data) < 29 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise ValueError("not a PNG file (no PNG signature and IHDR chunk)")
    w, h, depth, colour = struct.unpack(">IIBB", data[16:26])
    return int(w), int(h), int(depth), int(colour)


# ----------------------------------------------------------------------------------------------
# OpenEXR

EXR_MAGIC = 20000630
#: Compression codes of the header's ``compression`` attribute that this writer produces.
EXR_NO_COMPRESSION, EXR_ZIP_COMPRESSION = 0, 3
#: Scanlines per chunk: ZIP compresses blocks of 16 lines, no compression stores one per chunk.
_EXR_LINES = {EXR_NO_COMPRESSION: 1, EXR_ZIP_COMPRESSION: 16}
_EXR_FLOAT = 2  # pixel type FLOAT in a chlist


def _exr_attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _exr_zip(raw: bytes, level: int) -> bytes:
    """OpenEXR's ZIP block coding (ImfZip.cpp): even bytes first then odd bytes, each byte
    replaced by its difference to the previous one plus 128 (mod 256), then zlib."""
    b = np.frombuffer(raw, dtype=np.uint8)
    split = np.concatenate([b[0::2], b[1::2]])
    delta = split.copy()
    delta[1:] = (split[1:].astype(np.int16) - split[:-1].astype(np.int16) + 128) & 0xFF
    return zlib.compress(delta.tobytes(), level)


def exr_bytes(channels: dict[str, np.ndarray], compression: str = "zip", level: int = 6) -> bytes:
    """Encode float channels, each (H, W), as a single-part scanline OpenEXR file.

    Every channel is stored as 32-bit FLOAT (input converted with ``astype(float32)``); names are
    sorted (the format requires it). ``compression``: ``"zip"`` (lossless, 16-line blocks; a
    block that would not shrink is stored raw, as OpenEXR itself does) or ``"none"``.
    """
    codes = {"none": EXR_NO_COMPRESSION, "zip": EXR_ZIP_COMPRESSION}
    if compression not in codes:
        raise ValueError(f"compression must be one of {sorted(codes)}, got {compression!r}")
    if not channels:
        raise ValueError("an EXR needs at least one channel")
    names = sorted(channels)
    if any(not n or "\0" in n or len(n.encode()) > 255 for n in names):
        raise ValueError(f"EXR channel names must be 1 to 255 bytes without NUL, got {names}")
    arrays = [np.ascontiguousarray(channels[n], dtype="<f4") for n in names]
    shape = arrays[0].shape
    if len(shape) != 2 or shape[0] < 1 or shape[1] < 1 or any(a.shape != shape for a in arrays):
        raise ValueError(
            f"every EXR channel must be one (H, W) array, got {[a.shape for a in arrays]}"
        )
    H, W = shape
    code = codes[compression]
    chlist = (
        b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", _EXR_FLOAT, 0, 1, 1) for n in names)
        + b"\0"
    )
    box = struct.pack("<iiii", 0, 0, W - 1, H - 1)
    header = (
        b"".join(
            [
                _exr_attr("channels", "chlist", chlist),
                _exr_attr("compression", "compression", bytes([code])),
                _exr_attr("dataWindow", "box2i", box),
                _exr_attr("displayWindow", "box2i", box),
                _exr_attr("lineOrder", "lineOrder", b"\0"),  # INCREASING_Y
                _exr_attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
                _exr_attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
                _exr_attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
            ]
        )
        + b"\0"
    )
    # Per scanline, each channel's W pixels in turn (channel order = sorted names).
    lines = np.stack(arrays, axis=1).reshape(H, -1).view(np.uint8)
    step = _EXR_LINES[code]
    chunks = []
    for y in range(0, H, step):
        raw = lines[y : y + step].tobytes()
        data = raw
        if code == EXR_ZIP_COMPRESSION:
            packed = _exr_zip(raw, level)
            data = packed if len(packed) < len(raw) else raw
        chunks.append(struct.pack("<ii", y, len(data)) + data)
    prefix = struct.pack("<ii", EXR_MAGIC, 2) + header  # version 2, single-part scanline
    offsets = np.cumsum([0] + [len(c) for c in chunks[:-1]], dtype=np.uint64) + np.uint64(
        len(prefix) + 8 * len(chunks)
    )
    return prefix + offsets.astype("<u8").tobytes() + b"".join(chunks)


# ----------------------------------------------------------------------------------------------
# PLY


def ply_bytes(vertices: np.ndarray, faces: np.ndarray, comment: str = "neural-scenes") -> bytes:
    """Binary little-endian PLY of a triangle mesh: float32 ``x y z`` per vertex, each face a
    ``list uchar int vertex_indices`` of 3. Raises ValueError for misshapen arrays or face
    indices outside the vertex list."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (N, 3), got {v.shape}")
    f = f.reshape(0, 3) if f.size == 0 else f
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and not np.issubdtype(f.dtype, np.integer)):
        raise ValueError(f"faces must be (M, 3) integer indices, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices must lie in [0, {len(v)}), got {f.min()}..{f.max()}")
    if "\n" in comment:
        raise ValueError("a PLY comment is one line")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        + (f"comment {comment}\n" if comment else "")
        + f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    return header + np.ascontiguousarray(v, dtype="<f4").tobytes() + rec.tobytes()


__all__ = ["exr_bytes", "ply_bytes", "png_bytes", "png_header"]
