"""NeRF "Blender synthetic" / nerfstudio layout, one scene per instance.

Written per instance (``<out>/<class>/<instance>/``)::

    transforms_train.json transforms_val.json transforms_test.json   original NeRF (bmild/nerf)
    transforms.json                                                   nerfstudio-data, all frames
    train/r_000000.png ...  val/...  test/...                         RGBA 8-bit sRGB PNG
    train/r_000000_depth.png ...                                      16-bit PNG, planar depth in mm

Conversions (checked against bmild/nerf ``load_blender.py`` and nerfstudio's
``blender_dataparser.py`` / ``nerfstudio_dataparser.py``):

- ``transform_matrix`` is the Blender/OpenGL camera-to-world (camera looks along -Z, +Y up), i.e.
  ``conventions.c2w_to_matrix_world(c2w)``; a reader gets our OpenCV c2w back with
  ``transform_matrix @ diag(1, -1, -1, 1)``.
- ``camera_angle_x = 2 atan(w / (2 fl_x))`` (the original loaders derive the focal length from it
  and assume cx = w/2, fy = fx); ``fl_x, fl_y, cx, cy, w, h`` carry the exact intrinsics in our
  pixel-centre convention, which is also nerfstudio's (rays through ``pixel + 0.5``).
- In ``transforms_{split}.json`` ``file_path`` has no extension (the original loader appends
  ``.png``); in ``transforms.json`` it has one, as nerfstudio-data expects, and
  ``{train,val,test}_filenames`` give the split.
- Images are the dataset's RGBA PNGs unchanged (straight alpha, transparent background), as in the
  original synthetic scenes; pass ``background=(r, g, b)`` to composite instead.
- ``depth_file_path``: planar z-depth (not ray length) as 16-bit PNG in millimetres, 0 =
  background: nerfstudio's default ``depth_unit_scale_factor = 1e-3`` turns it into metres, and its
  depth losses treat it as z-depth (``is_euclidean_depth = False``) by default.

The views of an instance are split into frames deterministically (see :func:`frame_splits`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .. import conventions as cv
from ..dataset import SPLITS, Dataset, View
from ._common import (
    check_background,
    composited_rgb,
    copy_rgba_png,
    depth_png16,
    png_bytes,
    rotated_c2w,
    selected_instances,
    shared_camera,
    write_file,
)

DEPTH_UNITS_PER_METRE = 1000.0  # nerfstudio's default depth_unit_scale_factor is 1e-3


def _evenly_spaced(items: list[int], k: int) -> list[int]:
    """``k`` items spread over ``items`` (the middle of each of k equal runs)."""
    n = len(items)
    return [items[int((j + 0.5) * n / k)] for j in range(k)]


def frame_splits(
    n_views: int, val_fraction: float = 0.1, test_fraction: float = 0.1
) -> dict[str, list[int]]:
    """Split view indices ``0..n_views-1`` into train/val/test frames.

    ``round(fraction * n)`` views each for test and val, at least one each when the fraction is
    positive and there are three or more views, and never all of them (train keeps at least one).
    Test views are evenly spaced over the view sequence, val views evenly spaced over the rest, so
    held-out views are spread over the camera path rather than clustered at its end. Deterministic,
    so re-exporting gives the same frames.
    """
    if not (
        0.0 <= val_fraction < 1.0
        and 0.0 <= test_fraction < 1.0
        and val_fraction + test_fraction < 1.0
    ):
        raise ValueError(
            f"need 0 <= fractions and val + test < 1, got {val_fraction}, {test_fraction}"
        )

    def count(fraction: float) -> int:
        k = round(fraction * n_views)
        return max(k, 1) if fraction > 0 and n_views >= 3 else k

    n_test, n_val = count(test_fraction), count(val_fraction)
    while n_test + n_val >= n_views and n_test + n_val > 0:  # keep at least one training view
        if n_val >= n_test:
            n_val -= 1
        else:
            n_test -= 1
    everything = list(range(n_views))
    test = _evenly_spaced(everything, n_test) if n_test else []
    rest = [i for i in everything if i not in set(test)]
    val = _evenly_spaced(rest, n_val) if n_val else []
    train = [i for i in rest if i not in set(val)]
    return {"train": train, "val": val, "test": test}


def _intrinsics(K: np.ndarray, width: int, height: int) -> dict[str, Any]:
    fx, fy = float(K[0, 0]), float(K[1, 1])
    return {
        "camera_angle_x": 2.0 * math.atan(width / (2.0 * fx)),
        "camera_angle_y": 2.0 * math.atan(height / (2.0 * fy)),
        "fl_x": fx,
        "fl_y": fy,
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "w": int(width),
        "h": int(height),
    }


def _frame_intrinsics(v: View) -> dict[str, Any]:
    d = _intrinsics(v.K, v.width, v.height)
    del d["camera_angle_x"], d["camera_angle_y"]  # per-frame keys are nerfstudio's only
    return d


def write(
    ds: Dataset,
    dest: Path,
    *,
    split: str | None,
    rotation: np.ndarray,
    val_fraction: float = 0.1,
    test_fraction: float = 0.1,
    depth: bool = True,
    background: tuple[float, float, float] | None = None,
) -> dict[str, Any]:
    """Write the NeRF/nerfstudio layout of the selected instances into ``dest``.

    ``val_fraction``/``test_fraction``: share of each instance's views held out as val/test frames
    (:func:`frame_splits`). ``depth``: export ``depth_file_path`` when every view has depth.
    ``background``: None keeps RGBA; an sRGB triple in [0, 1] writes RGB composited onto it.
    """
    if background is not None:
        background = check_background(background)
    exported = []
    for inst in selected_instances(ds, split):
        views = inst.views()
        root = dest / inst.class_name / inst.name
        shared = shared_camera(views)
        with_depth = depth and all(v.depth is not None for v in views)
        header: dict[str, Any] = _intrinsics(*shared) if shared is not None else {}
        header["neural_scenes"] = {"instance": inst.id, "camera": "opengl c2w (transform_matrix)"}
        studio_frames: list[dict[str, Any]] = []
        studio_splits: dict[str, list[str]] = {}
        for name, indices in frame_splits(len(views), val_fraction, test_fraction).items():
            frames = []
            for i in indices:
                v = views[i]
                stem = f"{name}/r_{i:06d}"
                if background is None:
                    write_file(root / f"{stem}.png", copy_rgba_png(inst, i))
                else:
                    write_file(
                        root / f"{stem}.png",
                        png_bytes(composited_rgb(inst.load_rgba(i), background)),
                    )
                frame: dict[str, Any] = {
                    "file_path": f"./{stem}",
                    "transform_matrix": cv.c2w_to_matrix_world(rotated_c2w(v, rotation)).tolist(),
                    "view_index": i,
                }
                if shared is None:
                    frame.update(_frame_intrinsics(v))
                if with_depth:
                    write_file(
                        root / f"{stem}_depth.png", depth_png16(inst, i, DEPTH_UNITS_PER_METRE)
                    )
                    frame["depth_file_path"] = f"./{stem}_depth.png"
                frames.append(frame)
                studio_frames.append({**frame, "file_path": f"./{stem}.png"})
            write_file(root / f"transforms_{name}.json", _json({**header, "frames": frames}))
            studio_splits[f"{name}_filenames"] = [f"./{name}/r_{i:06d}.png" for i in indices]
        studio = {**header, "frames": studio_frames, **studio_splits}
        if with_depth:
            studio["depth_unit_scale_factor"] = 1.0 / DEPTH_UNITS_PER_METRE
        write_file(root / "transforms.json", _json(studio))
        exported.append(inst.id)
    return {
        "instances": exported,
        "layout": "<class>/<instance>/transforms_{" + ",".join(SPLITS) + "}.json + transforms.json",
        "notes": [
            "transform_matrix = Blender/OpenGL camera-to-world = c2w_opencv @ diag(1, -1, -1, 1)",
            "fl_x, fl_y, cx, cy in pixels with pixel (i, j) centred at (i + 0.5, j + 0.5)",
            "depth: planar z-depth, 16-bit PNG, millimetres, 0 = background",
            f"frames: test/val = round(fraction * views) evenly spaced views "
            f"(val_fraction={val_fraction}, test_fraction={test_fraction})",
            "images: RGBA as rendered" if background is None else f"images: RGB over {background}",
        ],
    }


def _json(doc: Any) -> bytes:
    return (json.dumps(doc, indent=2) + "\n").encode()
