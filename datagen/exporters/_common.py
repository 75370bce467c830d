"""Pieces every exporter shares: instance selection, the up-axis rotation, image encoding.

Nothing here knows a target format; the format modules (``nerf``, ``srn``, ``onet``, ``idr``) do.
Imports numpy and the standard library at module level; PNGs are encoded with
:func:`datagen.encode.png_bytes` (the project's one PNG encoder), Pillow is imported lazily where an
image is read or resampled.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import conventions as cv
from ..dataset import SPLITS, Dataset, Instance, View, composite
from ..encode import png_bytes as encode_png

#: The up-axis rotation and its names live in :mod:`datagen.conventions` (re-exported here).
Z_UP_TO_Y_UP = cv.Z_UP_TO_Y_UP
UP_AXES = cv.UP_AXES


class ExportError(ValueError):
    """The dataset is valid but cannot be expressed in the target format (e.g. SRN needs square
    images with one shared focal length). ``str(err)`` names the instance and the reason."""


def up_axis_rotation(up_axis: str) -> np.ndarray:
    """4x4 rigid transform applied to the world (cameras, points, normals, meshes) on export:
    :func:`datagen.conventions.up_axis_rotation` (identity for ``"z"``, :data:`Z_UP_TO_Y_UP` for
    ``"y"``)."""
    return cv.up_axis_rotation(up_axis)


def rotated_c2w(view: View, rotation: np.ndarray) -> np.ndarray:
    """The view's OpenCV c2w in the export world frame (``rotation @ c2w``)."""
    return np.asarray(rotation, dtype=np.float64) @ view.c2w


def split_lists(ds: Dataset) -> dict[str, list[str]]:
    """Complete instance ids per dataset split, from ``splits/*.lst``.

    A split whose list file is absent is empty (``Dataset.split`` would fall back to *all*
    instances, which would put every instance in every split); without any list file every
    complete instance counts as ``train``.
    """
    complete = set(ds.instance_ids())
    files = {s: ds.root / "splits" / f"{s}.lst" for s in SPLITS}
    if not any(p.is_file() for p in files.values()):
        return {"train": sorted(complete), "val": [], "test": []}
    return {
        s: [i for i in ds.split(s) if i in complete] if files[s].is_file() else [] for s in SPLITS
    }


def selected_instances(ds: Dataset, split: str | None) -> list[Instance]:
    """All complete instances (``split=None``) or the complete ones listed in ``split``."""
    if split is None:
        return ds.instances()
    if split not in SPLITS:
        raise ValueError(f"split must be None or one of {SPLITS}, got {split!r}")
    return [ds.instance(i) for i in split_lists(ds)[split]]


def foreground_depth_range(inst: Instance) -> tuple[float, float]:
    """(min, max) planar depth in metres of what an instance's views see: the foreground of its
    depth maps where every view has one, else the views' ``near``/``far`` (a bound of the
    object's box). :class:`ExportError` when neither is known."""
    views = inst.views()
    if views and all(v.depth is not None for v in views):
        lo, hi = np.inf, 0.0
        for i in range(len(views)):
            d = inst.load_depth(i)
            fg = d[d > 0]
            if fg.size:
                lo, hi = min(lo, float(fg.min())), max(hi, float(fg.max()))
        if hi > 0:
            return lo, hi
    known = [(v.near, v.far) for v in views if v.far > 0 and v.near > 0]
    if not known:
        raise ExportError(
            f"{inst.id}: no depth maps and no near/far in cameras.json; "
            "cannot fit the scene into a depth range (pass depth_range=None)"
        )
    return min(n for n, _ in known), max(f for _, f in known)


def depth_range_scale(
    inst: Instance, depth_range: tuple[float, float]
) -> tuple[float, tuple[float, float]]:
    """``(s, (lo, hi))``: the world scale ``s`` (about the origin) that puts every foreground depth
    of ``inst`` inside ``depth_range``, and the instance's unscaled foreground range.

    Scaling the world by ``s`` multiplies every planar depth by ``s``, so a fit exists when
    ``hi / lo <= far / near``; ``s`` is then the geometric middle of the admissible interval
    ``[near / lo, far / hi]`` (equal margins, in ratio, at both ends). Raises
    :class:`ExportError` naming the instance when the depths span too wide a ratio.
    """
    near, far = (float(x) for x in depth_range)
    if not (0 < near < far and np.isfinite(far)):
        raise ValueError(f"depth_range must be two numbers 0 < near < far, got {depth_range!r}")
    lo, hi = foreground_depth_range(inst)
    s_min, s_max = near / lo, far / hi
    if s_min > s_max:
        raise ExportError(
            f"{inst.id}: its depths {lo:.4g}-{hi:.4g} m span a ratio {hi / lo:.3g}, more than the "
            f"depth range {near:g}-{far:g} allows ({far / near:.3g}); pass a wider depth_range"
        )
    return float(np.sqrt(s_min * s_max)), (lo, hi)


def scaled_c2w(c2w: np.ndarray, scale: float) -> np.ndarray:
    """A camera-to-world after the world is scaled by ``scale`` about the origin (the rotation
    is unchanged; the camera centre moves with the world)."""
    out = np.array(c2w, dtype=np.float64)
    out[:3, 3] *= scale
    return out


def shared_camera(views: list[View]) -> tuple[np.ndarray, int, int] | None:
    """``(K, W, H)`` when every view of the instance has the same intrinsics and size, else None."""
    K0, W0, H0 = views[0].K, views[0].width, views[0].height
    for v in views[1:]:
        if (v.width, v.height) != (W0, H0) or not np.allclose(v.K, K0, rtol=0.0, atol=1e-9):
            return None
    return K0, W0, H0


def png_bytes(array: np.ndarray) -> bytes:
    """Encode (H, W) uint8/uint16, (H, W, 3) or (H, W, 4) uint8 as PNG (16-bit grey for uint16),
    with the project's one PNG encoder (:func:`datagen.encode.png_bytes`)."""
    return encode_png(array)


def write_file(path: Path, data: bytes) -> None:
    """Plain write inside an export's temporary directory: the whole directory is renamed into
    place at the end, so per-file atomic renames (and their fsyncs) would only cost time."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """[0, 1] float image -> uint8, rounded (not truncated, which would darken by half a level)."""
    return np.clip(np.round(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)


def depth_png16(inst: Instance, i: int, units_per_metre: float, scene_scale: float = 1.0) -> bytes:
    """View ``i``'s planar depth as a 16-bit PNG in integer units (1000 = millimetres for
    nerfstudio, 10000 = SRN's 0.1 mm); background 0 stays 0. ``scene_scale``: the export's world
    scale (depths scale with it). Raises :class:`ExportError` when the depth exceeds the 16-bit
    range instead of wrapping around silently."""
    depth = inst.load_depth(i).astype(np.float64) * scene_scale
    q = np.round(depth * units_per_metre)
    if q.max(initial=0.0) > 65535:
        raise ExportError(
            f"{inst.id} view {i}: depth {depth.max():.4g} m does not fit a 16-bit PNG at "
            f"{units_per_metre:g} units per metre (max {65535 / units_per_metre:.4g} m)"
        )
    return png_bytes(q.astype(np.uint16))


def copy_rgba_png(inst: Instance, i: int) -> bytes:
    """View ``i``'s image as RGBA 8-bit PNG bytes: the original file when it already is one (byte
    for byte), otherwise re-encoded. The image is decoded either way, so a corrupt file raises
    :class:`DatasetError` naming it."""
    from PIL import Image

    rgba = inst.load_rgba(i)
    src = inst.path(inst.views()[i].rgb or "")
    with Image.open(src) as im:
        original = im.format == "PNG" and im.mode == "RGBA"
    return src.read_bytes() if original else png_bytes(rgba)


def composited_rgb(rgba: np.ndarray, background: tuple[float, float, float]) -> np.ndarray:
    """(H, W, 4) uint8 straight-alpha image composited onto ``background`` (sRGB in [0, 1]) as
    (H, W, 3) uint8, blending in sRGB like the SRN/pixelNeRF loaders (``dataset.composite``)."""
    return to_uint8(composite(rgba, background))


def check_background(background: tuple[float, float, float]) -> tuple[float, float, float]:
    bg = tuple(float(c) for c in background)
    if len(bg) != 3 or not all(0.0 <= c <= 1.0 for c in bg):
        raise ValueError(f"background must be three sRGB values in [0, 1], got {background!r}")
    return bg  # type: ignore[return-value]
