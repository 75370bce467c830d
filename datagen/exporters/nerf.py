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

Two things the original NeRF code assumes that our data need not satisfy, handled explicitly
(measured with the original loaders, ``shared/reference/LOADERS.md``):

- It reads one ``camera_angle_x`` per file, one focal length for both axes, and cx = W/2. The
  default ``flavour="synthetic"`` refuses a lens shift, fx != fy or per-view intrinsics with an
  error naming the view; ``flavour="nerfstudio"`` writes only ``transforms.json``, which keeps them.
- Its training script hard-codes near = 2, far = 6 for this dataset type, while our objects sit
  at depths of about 1 to 2.6 m (92 % of foreground pixels would be clipped). ``depth_range``
  scales each scene about the world origin so every foreground depth falls inside (2, 6) by
  default for the synthetic flavour; the scale is recorded as ``neural_scenes.scene_scale`` in
  every transforms file (with ``neural_scenes.up_axis``, the rotation applied) and in the
  export's sidecar, and our importer divides it out (and turns the up axis back).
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
    ExportError,
    check_background,
    composited_rgb,
    copy_rgba_png,
    depth_png16,
    depth_range_scale,
    png_bytes,
    rotated_c2w,
    scaled_c2w,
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


#: Flavours: "synthetic" writes the original NeRF files (transforms_{train,val,test}.json) and
#: nerfstudio's transforms.json, and must be exact for the original loaders; "nerfstudio" writes
#: transforms.json only, with per-frame intrinsics and any principal point.
FLAVOURS = ("synthetic", "nerfstudio")

#: The near/far planes bmild/nerf's run_nerf.py hard-codes for the Blender synthetic scenes.
NERF_SYNTHETIC_DEPTH_RANGE = (2.0, 6.0)

#: Principal points within this many pixels of the image centre count as centred.
CENTRE_TOLERANCE_PX = 1e-4


def check_synthetic(inst_id: str, views: list[View]) -> None:
    """Refuse (:class:`ExportError`, naming the view) what the original NeRF loaders would read
    wrong: they take one ``camera_angle_x`` per file, derive one focal length from it for both
    axes, and put the principal point at the image centre."""
    shared = shared_camera(views)
    if shared is None:
        raise ExportError(
            f"{inst_id}: the views differ in intrinsics or size, but the original NeRF files hold "
            "one camera_angle_x; export with flavour='nerfstudio' (per-frame intrinsics)"
        )
    K, W, H = shared
    if abs(K[0, 2] - W / 2) > CENTRE_TOLERANCE_PX or abs(K[1, 2] - H / 2) > CENTRE_TOLERANCE_PX:
        raise ExportError(
            f"{inst_id} views[0]: principal point ({K[0, 2]:.4g}, {K[1, 2]:.4g}) is not the image "
            f"centre ({W / 2:g}, {H / 2:g}) (a lens shift); the original NeRF loaders assume "
            "cx = W/2 and would lose it silently: export with flavour='nerfstudio', which keeps cx, cy"
        )
    if not np.isclose(K[0, 0], K[1, 1], rtol=1e-9, atol=0.0):
        raise ExportError(
            f"{inst_id} views[0]: fx={K[0, 0]:.6g} and fy={K[1, 1]:.6g} differ; the original NeRF "
            "loaders use one focal length: export with flavour='nerfstudio'"
        )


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
    flavour: str = "synthetic",
    depth_range: tuple[float, float] | str | None = "default",
) -> dict[str, Any]:
    """Write the NeRF/nerfstudio layout of the selected instances into ``dest``.

    ``val_fraction``/``test_fraction``: share of each instance's views held out as val/test frames
    (:func:`frame_splits`). ``depth``: export ``depth_file_path`` when every view has depth.
    ``background``: None keeps RGBA; an sRGB triple in [0, 1] writes RGB composited onto it.
    ``flavour``: see :data:`FLAVOURS`; "synthetic" refuses cameras the original loaders cannot
    read right (:func:`check_synthetic`). ``depth_range``: (near, far) to scale each scene into,
    about the world origin, so that every foreground depth lies inside it
    (:func:`._common.depth_range_scale`); "default" is :data:`NERF_SYNTHETIC_DEPTH_RANGE` for
    "synthetic" (the planes the original training scripts hard-code) and None (no scaling) for
    "nerfstudio". The scale is recorded per scene as ``neural_scenes.scene_scale`` and the up axis
    as ``neural_scenes.up_axis``: export world = scene_scale * (up-axis rotation @ dataset world).
    """
    if flavour not in FLAVOURS:
        raise ValueError(f"flavour must be one of {FLAVOURS}, got {flavour!r}")
    if isinstance(depth_range, str):
        if depth_range != "default":
            raise ValueError(
                f"depth_range must be (near, far), None or 'default', got {depth_range!r}"
            )
        depth_range = NERF_SYNTHETIC_DEPTH_RANGE if flavour == "synthetic" else None
    if background is not None:
        background = check_background(background)
    up_axis = cv.up_axis_of(rotation)
    if up_axis is None:
        raise ValueError(
            "rotation must be an up-axis rotation (datagen.conventions.up_axis_rotation)"
        )
    exported = []
    scales: dict[str, float] = {}
    for inst in selected_instances(ds, split):
        views = inst.views()
        if flavour == "synthetic":
            check_synthetic(inst.id, views)
        scale, seen = depth_range_scale(inst, depth_range) if depth_range else (1.0, None)
        scales[inst.id] = scale
        root = dest / inst.class_name / inst.name
        shared = shared_camera(views)
        with_depth = depth and all(v.depth is not None for v in views)
        header: dict[str, Any] = _intrinsics(*shared) if shared is not None else {}
        header["neural_scenes"] = {
            "instance": inst.id,
            "camera": "opengl c2w (transform_matrix)",
            "scene_scale": scale,
            "up_axis": up_axis,
            "world": "scene_scale * (up-axis rotation @ dataset world), about the origin",
            "depth_range": list(depth_range) if depth_range else None,
            "foreground_depth": [seen[0] * scale, seen[1] * scale] if seen else None,
        }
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
                c2w = scaled_c2w(rotated_c2w(v, rotation), scale)
                frame: dict[str, Any] = {
                    "file_path": f"./{stem}",
                    "transform_matrix": cv.c2w_to_matrix_world(c2w).tolist(),
                    "view_index": i,
                }
                if shared is None:
                    frame.update(_frame_intrinsics(v))
                if with_depth:
                    write_file(
                        root / f"{stem}_depth.png",
                        depth_png16(inst, i, DEPTH_UNITS_PER_METRE, scale),
                    )
                    frame["depth_file_path"] = f"./{stem}_depth.png"
                frames.append(frame)
                studio_frames.append({**frame, "file_path": f"./{stem}.png"})
            if flavour == "synthetic":
                write_file(root / f"transforms_{name}.json", _json({**header, "frames": frames}))
            studio_splits[f"{name}_filenames"] = [f"./{name}/r_{i:06d}.png" for i in indices]
        studio = {**header, "frames": studio_frames, **studio_splits}
        if with_depth:
            studio["depth_unit_scale_factor"] = 1.0 / DEPTH_UNITS_PER_METRE
        write_file(root / "transforms.json", _json(studio))
        exported.append(inst.id)
    files = "transforms_{" + ",".join(SPLITS) + "}.json + " if flavour == "synthetic" else ""
    return {
        "instances": exported,
        "flavour": flavour,
        "depth_range": list(depth_range) if depth_range else None,
        "scene_scales": scales,
        "layout": "<class>/<instance>/" + files + "transforms.json",
        "notes": [
            "transform_matrix = Blender/OpenGL camera-to-world = c2w_opencv @ diag(1, -1, -1, 1)",
            "fl_x, fl_y, cx, cy in pixels with pixel (i, j) centred at (i + 0.5, j + 0.5)",
            "depth: planar z-depth, 16-bit PNG, millimetres (of the scaled scene), 0 = background",
            f"frames: test/val = round(fraction * views) evenly spaced views "
            f"(val_fraction={val_fraction}, test_fraction={test_fraction})",
            "images: RGBA as rendered" if background is None else f"images: RGB over {background}",
            "scene_scale: export world = scene_scale * dataset world (per scene, about the origin)"
            + (f", fitting foreground depths into {list(depth_range)}" if depth_range else ""),
        ],
    }


def _json(doc: Any) -> bytes:
    return (json.dumps(doc, indent=2) + "\n").encode()
