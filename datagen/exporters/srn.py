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
    png_bytes,
    rotated_c2w,
    shared_camera,
    split_lists,
    write_file,
)

DEPTH_UNITS_PER_METRE = 1e4  # data_util.load_depth multiplies by 1e-4


def intrinsics_txt(K: np.ndarray, width: int, height: int) -> str:
    """SRN ``intrinsics.txt`` for our K (converted to integer pixel centres here)."""
    Ki = cv.K_to_integer_centres(K)
    return f"{Ki[0, 0]!r} {Ki[0, 2]!r} {Ki[1, 2]!r} 0.\n0. 0. 0.\n1.\n{int(height)} {int(width)}\n"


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
) -> dict[str, Any]:
    """Write the SRN layout of the selected instances into ``dest``.

    ``split=None`` exports every split of the dataset into its own ``<class>_<split>`` folder
    (instances listed in no split are not exported); ``depth=True`` adds ``depth/``;
    ``background`` is the sRGB colour images are composited onto (SRN: white).
    """
    background = check_background(background)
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
            root = dest / f"{inst.class_name}_{name}" / inst.name
            write_file(root / "intrinsics.txt", intrinsics_txt(K, W, H).encode())
            for i, v in enumerate(views):
                write_file(
                    root / "rgb" / f"{i:06d}.png",
                    png_bytes(composited_rgb(inst.load_rgba(i), background)),
                )
                write_file(
                    root / "pose" / f"{i:06d}.txt", pose_txt(rotated_c2w(v, rotation)).encode()
                )
                if depth:
                    write_file(
                        root / "depth" / f"{i:06d}.png", depth_png16(inst, i, DEPTH_UNITS_PER_METRE)
                    )
            exported.append(inst.id)
    return {
        "instances": exported,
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
