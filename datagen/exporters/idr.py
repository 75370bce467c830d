"""IDR / DTU layout (lioryariv/idr ``DATA_CONVENTION.md``, ``code/datasets/scene_dataset.py``,
``code/utils/rend_util.py``), also read by NeuS and its descendants::

    <out>/<class>/<instance>/
        image/000000.png ...   8-bit sRGB RGB (composited; the loader reshapes to 3 channels)
        mask/000000.png ...    8-bit grey, 255 = object (alpha >= 128; IDR thresholds at 127.5)
        cameras.npz            world_mat_i, scale_mat_i for every image i (sorted file order)
        cameras_sphere.npz     the same arrays under NeuS's default file name

Conversions:

- ``world_mat_i`` = ``[[K [R | t]], [0, 0, 0, 1]]`` (4x4) with ``R, t`` the world-to-camera
  rotation and translation of the OpenCV camera, so ``d (x, y, 1) = P (X, Y, Z, 1)``.
- IDR (like SRN) casts rays through integer pixel coordinates (``uv = np.mgrid``, no +0.5), so the
  K inside P uses integer pixel centres: ``conventions.K_to_integer_centres`` (cx, cy minus 0.5).
- ``scale_mat_i`` (the same for all i) maps the unit sphere onto the object's bounding sphere in
  world coordinates: ``diag(r, r, r, 1)`` with the centre in the last column; the loaders use
  ``P = world_mat @ scale_mat`` so the object lies inside the unit sphere, as IDR's ray tracer
  needs. The sphere is the ground-truth mesh's (``world = canonical * scale + loc``): centre of
  its world bounding box, radius the farthest vertex times ``sphere_margin``.
- A reader recovers K and the pose with an RQ decomposition of ``P[:3, :3]``
  (``cv2.decomposeProjectionMatrix`` in ``load_K_Rt_from_P``).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from .. import conventions as cv
from ..dataset import Dataset
from ._common import (
    ExportError,
    check_background,
    composited_rgb,
    png_bytes,
    rotated_c2w,
    selected_instances,
    write_file,
)

MASK_THRESHOLD = 128  # alpha >= 128 is object; IDR's load_mask keeps values > 127.5


def world_mat(K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """4x4 ``[K_int [R | t]; 0 0 0 1]`` of a view (K in our convention, c2w OpenCV)."""
    P = np.eye(4)
    P[:3, :4] = cv.K_to_integer_centres(K) @ cv.w2c_from_c2w(c2w)[:3, :4]
    return P


def scale_mat(centre: np.ndarray, radius: float) -> np.ndarray:
    """4x4 similarity mapping the unit sphere onto the sphere (``centre``, ``radius``)."""
    S = np.diag([radius, radius, radius, 1.0])
    S[:3, 3] = centre
    return S


def write(
    ds: Dataset,
    dest: Path,
    *,
    split: str | None,
    rotation: np.ndarray,
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    sphere_margin: float = 1.1,
) -> dict[str, Any]:
    """Write the IDR layout of the selected instances into ``dest``.

    ``background``: sRGB colour the RGB images are composited onto (IDR's loss only looks inside
    the mask; NeuS-style white-background training wants white). ``sphere_margin``: factor > 1 on
    the bounding-sphere radius so the surface stays strictly inside the unit sphere.
    """
    background = check_background(background)
    if sphere_margin < 1.0:
        raise ValueError(f"sphere_margin must be >= 1, got {sphere_margin}")
    R = np.asarray(rotation, dtype=np.float64)
    exported = []
    for inst in selected_instances(ds, split):
        views = inst.views()
        if not views:
            raise ExportError(f"{inst.id}: has no views")
        if len({(v.width, v.height) for v in views}) != 1:
            raise ExportError(f"{inst.id}: IDR needs every image at one resolution (img_res)")
        loc, scale = inst.frame()
        verts = cv.canonical_to_world(inst.load_mesh().vertices, loc, scale)
        verts = verts @ R[:3, :3].T + R[:3, 3]
        centre = 0.5 * (verts.min(axis=0) + verts.max(axis=0))
        radius = float(np.linalg.norm(verts - centre, axis=1).max()) * sphere_margin
        S = scale_mat(centre, radius)
        root = dest / inst.class_name / inst.name
        arrays: dict[str, np.ndarray] = {}
        for i, v in enumerate(views):
            arrays[f"world_mat_{i}"] = world_mat(v.K, rotated_c2w(v, R))
            arrays[f"scale_mat_{i}"] = S
            rgba = inst.load_rgba(i)
            write_file(root / "image" / f"{i:06d}.png", png_bytes(composited_rgb(rgba, background)))
            alpha = rgba[..., 3]
            write_file(
                root / "mask" / f"{i:06d}.png",
                png_bytes(np.where(alpha >= MASK_THRESHOLD, 255, 0).astype(np.uint8)),
            )
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        write_file(root / "cameras.npz", buf.getvalue())
        write_file(root / "cameras_sphere.npz", buf.getvalue())
        exported.append(inst.id)
    return {
        "instances": exported,
        "layout": "<class>/<instance>/{image/, mask/, cameras.npz, cameras_sphere.npz}",
        "notes": [
            "world_mat_i = [K [R|t]; 0 0 0 1], R, t world-to-camera (OpenCV), K with integer pixel centres",
            f"scale_mat_i: unit sphere -> mesh bounding sphere (radius x {sphere_margin}), world coordinates",
            f"image: RGB over {background}; mask: alpha >= {MASK_THRESHOLD} -> 255",
        ],
    }
