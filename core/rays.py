"""Camera rays of a dataset view, in an instance's canonical object frame (numpy; no torch).

Every method that casts rays (SRN) takes them from here, and here only from
:mod:`datagen.conventions`: pixel centres at (i + 0.5, j + 0.5), OpenCV camera axes (+z forward),
``c2w`` camera-to-world, ``world = canonical * scale + loc``.

Shapes and units: for a view of W x H pixels, ``origins`` and ``directions`` are (H W, 3) in
row-major pixel order (row j, then column i), directions of unit length, and a point at ray
distance t (canonical units) is ``origins + t * directions``. A pixel's planar depth d (metres, as
in depth/*.exr) is the distance ``t = d * |K^-1 (u, v, 1)| / scale``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datagen import conventions as cv


def view_rays(
    K: np.ndarray, c2w: np.ndarray, width: int, height: int, loc: Any, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(origins (HW, 3), directions (HW, 3) unit, depth_to_t (HW,))`` of the view's pixel
    centres in the canonical frame; ``t = depth * depth_to_t`` for a planar depth in metres."""
    c2w = cv.check_c2w(c2w)
    rays = cv.camera_rays(K, width, height).reshape(-1, 3)  # camera frame, z = 1
    norm = np.linalg.norm(rays, axis=1)
    directions = (rays / norm[:, None]) @ c2w[:3, :3].T
    origin = cv.world_to_canonical(c2w[:3, 3][None], loc, scale)[0]
    origins = np.broadcast_to(origin, directions.shape).copy()
    return origins, directions, norm / float(scale)


def resample_view(rgb: np.ndarray, K: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """An image (H, W, C) averaged over ``factor`` x ``factor`` blocks and its intrinsics:
    ``(image (H / f, W / f, C), K')`` with the focal lengths and principal point divided by f,
    exact in the pixel-centre convention (a block's centre is where its pixels' mean centre is).
    ValueError when H or W is not a multiple of f."""
    h, w = rgb.shape[:2]
    if factor < 1 or h % factor or w % factor:
        raise ValueError(f"a {w} x {h} image cannot be reduced by {factor}")
    if factor == 1:
        return rgb, np.asarray(K, dtype=np.float64)
    small = rgb.reshape(h // factor, factor, w // factor, factor, -1).mean(axis=(1, 3))
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[:2] /= factor
    return small.reshape(h // factor, w // factor, *rgb.shape[2:]), K2
