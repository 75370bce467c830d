"""Scene Representation Networks (SRN) layout, as read by vsitzmann/scene-representation-networks
(``dataio.py``, ``data_util.py``, ``util.parse_intrinsics``) and pixelNeRF's SRN loader.

Written per dataset split, like the published ``cars_train``/``cars_test`` folders::

    <out>/<class>_<split>/<instance>/
        intrinsics.txt      f cx cy 0 / 0. 0. 0. (grid barycenter) / 1. (scale) / H W
        rgb/000000.png ...  8-bit sRGB RGB, composited onto white
        pose/000000.txt ... OpenCV camera-to-world, 16 numbers on one line (row-major 4x4)
        depth/000000.png    optional (``depth=True``): 16-bit, planar depth in units of 1e-4 m

Conversions, from the SRN code:

- SRN casts rays through *integer* pixel coordinates (``uv = np.mgrid[0:H, 0:W]``, no +0.5), so
  ``cx, cy`` are written in the integer-pixel-centre convention:
  ``conventions.K_to_integer_centres`` (our cx minus 0.5). A reader adds 0.5 back.
- One ``f`` for both axes and one intrinsics file per instance: every view must share K, have
  fx == fy and be square (SRN centre-crops to a square, which would move the principal point);
  otherwise :class:`ExportError`.
- Poses are camera-to-world in the OpenCV frame (``geometry.lift`` uses x right, y down, +z
  forward): our ``c2w`` as is.
- SRN keeps only the first three channels (``imread(path)[:, :, :3]``) and trains on white
  backgrounds, so RGB is composited onto white (``datagen.dataset.composite``).
- Depth as ``data_util.load_depth`` reads it: 16-bit PNG times 1e-4 gives metres (max 6.5535 m).

Two loader assumptions to know (``shared/reference/LOADERS.md``):

- SRN's loader rescales intrinsics to its training side length as ``cx / W * side``, exact only
  when cx = W/2 in its own (integer-centre) convention; ours is W/2 - 0.5 there, so training at
  another side than the export's shifts every ray by 0.5 (1 - side/W) px. Export at the side you
  train at (``resolution=64``): images are resampled (area-averaging Pillow filter) and K is
  scaled exactly (pixel-centre convention: u' = u * side / W), so the loader needs no rescale.
- pixelNeRF's SRN loader hard-codes near/far (chairs 1.25-2.75, other classes 0.8-1.8):
  ``depth_range=(1.25, 2.75)`` scales each instance about the world origin so its foreground
  depths fit; the scale is written to the sidecar (``scene_scales``) and to ``scene_scale.txt``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .. import conventions as cv
from ..dataset import Dataset
from ._common import (
    ExportError,
    check_background,
    composited_rgb,
    depth_png16,
    depth_range_scale,
    png_bytes,
    rotated_c2w,
    scaled_c2w,
    shared_camera,
    split_lists,
    write_file,
)

DEPTH_UNITS_PER_METRE = 1e4  # data_util.load_depth multiplies by 1e-4


def intrinsics_txt(K: np.ndarray, width: int, height: int) -> str:
    """SRN ``intrinsics.txt`` for our K (converted to integer pixel centres here)."""
    Ki = cv.K_to_integer_centres(K)
    return f"{Ki[0, 0]!r} {Ki[0, 2]!r} {Ki[1, 2]!r} 0.\n0. 0. 0.\n1.\n{int(height)} {int(width)}\n"


def resized_K(K: np.ndarray, width: int, side: int) -> np.ndarray:
    """K of a square ``width``-pixel image resampled to ``side`` pixels: in the pixel-centre
    convention image coordinates scale as u' = u * side / width, so fx, fy, cx, cy all scale."""
    out = np.array(K, dtype=np.float64)
    out[:2] *= side / width
    return out


def resample(rgb: np.ndarray, side: int) -> np.ndarray:
    """(W, W, 3) uint8 -> (side, side, 3): Pillow's BOX filter (area average) when shrinking,
    bicubic when enlarging; unchanged when the size already matches."""
    from PIL import Image

    if rgb.shape[0] == side:
        return rgb
    im = Image.fromarray(rgb)
    flt = Image.Resampling.BOX if side < rgb.shape[0] else Image.Resampling.BICUBIC
    return np.asarray(im.resize((side, side), flt))


def resample_nearest(png: bytes, side: int) -> np.ndarray:
    """A 16-bit depth PNG resampled to ``side`` by nearest neighbour (averaging depths across an
    edge would invent surfaces)."""
    import io

    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.resize((side, side), Image.Resampling.NEAREST)).astype(np.uint16)


def pose_txt(c2w: np.ndarray) -> str:
    """One line of 16 space-separated numbers, row-major (``data_util.load_pose`` splits on " ")."""
    return " ".join(repr(float(x)) for x in np.asarray(c2w, dtype=np.float64).reshape(16)) + "\n"


def write(
    ds: Dataset,
    dest: Path,
    *,
    split: str | None,
    rotation: np.ndarray,
    depth: bool = False,
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    resolution: int | None = None,
    depth_range: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Write the SRN layout of the selected instances into ``dest``.

    ``split=None`` exports every split of the dataset into its own ``<class>_<split>`` folder
    (instances listed in no split are not exported); ``depth=True`` adds ``depth/``;
    ``background`` is the sRGB colour images are composited onto (SRN: white).
    ``resolution``: side length to resample images (and K) to, None for the dataset's.
    ``depth_range``: (near, far) to scale each instance into (see the module docstring).
    """
    background = check_background(background)
    if resolution is not None and (
        isinstance(resolution, bool)
        or not isinstance(resolution, int)
        or not 8 <= resolution <= 8192
    ):
        raise ValueError(
            f"resolution must be an integer side length from 8 to 8192, got {resolution!r}"
        )
    scales: dict[str, float] = {}
    lists = split_lists(ds)
    if split is not None:
        lists = {split: lists[split]}
    exported = []
    for name, ids in lists.items():
        for iid in ids:
            inst = ds.instance(iid)
            views = inst.views()
            if not views:
                raise ExportError(f"{inst.id}: has no views")
            shared = shared_camera(views)
            if shared is None:
                raise ExportError(
                    f"{inst.id}: SRN needs one intrinsics.txt per instance, but the views differ in K or size"
                )
            K, W, H = shared
            if W != H:
                raise ExportError(
                    f"{inst.id}: SRN needs square images (it centre-crops), got {W}x{H}"
                )
            if not np.isclose(K[0, 0], K[1, 1], rtol=1e-9, atol=0.0):
                raise ExportError(
                    f"{inst.id}: SRN has one focal length, got fx={K[0, 0]!r} fy={K[1, 1]!r}"
                )
            side = W if resolution is None else resolution
            scale = depth_range_scale(inst, depth_range)[0] if depth_range else 1.0
            scales[inst.id] = scale
            root = dest / f"{inst.class_name}_{name}" / inst.name
            write_file(
                root / "intrinsics.txt", intrinsics_txt(resized_K(K, W, side), side, side).encode()
            )
            if depth_range:
                write_file(root / "scene_scale.txt", f"{scale!r}\n".encode())
            for i, v in enumerate(views):
                rgb = composited_rgb(inst.load_rgba(i), background)
                write_file(root / "rgb" / f"{i:06d}.png", png_bytes(resample(rgb, side)))
                c2w = scaled_c2w(rotated_c2w(v, rotation), scale)
                write_file(root / "pose" / f"{i:06d}.txt", pose_txt(c2w).encode())
                if depth:
                    data = depth_png16(inst, i, DEPTH_UNITS_PER_METRE, scale)
                    if side != W:
                        data = png_bytes(resample_nearest(data, side))
                    write_file(root / "depth" / f"{i:06d}.png", data)
            exported.append(inst.id)
    return {
        "instances": exported,
        "resolution": resolution,
        "depth_range": list(depth_range) if depth_range else None,
        "scene_scales": scales,
        "layout": "<class>_<split>/<instance>/{intrinsics.txt, rgb/, pose/"
        + (", depth/" if depth else "")
        + "}",
        "notes": [
            "intrinsics.txt: integer pixel centres (cx, cy = ours - 0.5), lines f cx cy 0 / 0. 0. 0. / 1. / H W",
            "pose/*.txt: OpenCV camera-to-world, 16 numbers row-major on one line",
            f"rgb: RGB composited onto {background} in sRGB",
        ]
        + (["depth: planar z-depth, 16-bit PNG, 1e-4 m units"] if depth else []),
    }
