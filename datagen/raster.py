"""A numpy z-buffer rasteriser: the one the project uses for previews, re-renders and baking.

Triangles in pixel coordinates (pixel (i, j) covers [i, i+1) x [j, j+1), sampled at its centre
(i + 0.5, j + 0.5), as :mod:`datagen.conventions`), with perspective-correct barycentrics and
planar depth from :func:`datagen.conventions.project`. No OpenGL: headless machines have none.
numpy only, so datagen's previews and core's bundles and texture baking share it.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from . import conventions as cv


@dataclass
class Raster:
    """Per-pixel result of :func:`rasterize`.

    face: (H, W) int64 index of the visible triangle, -1 where empty.
    bary: (H, W, 3) float64 barycentric weights of its vertices at the pixel centre
        (perspective-correct for camera rasters, so they interpolate 3D attributes exactly).
    depth: (H, W) float64 planar depth in the camera's units, 0 where empty (0 for UV rasters).
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0


def rasterize(
    tri_xy: np.ndarray,
    width: int,
    height: int,
    tri_z: np.ndarray | None = None,
    max_candidates: int = 1 << 22,
) -> Raster:
    """Rasterise triangles given in pixel coordinates.

    tri_xy: (F, 3, 2) vertex positions in pixels (x right, y down, pixel centres at i + 0.5).
    tri_z: (F, 3) positive planar depths of the vertices, or None (no depth test: overlapping
        triangles resolve arbitrarily, as for UV charts, which do not overlap).
    max_candidates: pixel-triangle pairs tested at once (memory bound, ~100 bytes each).

    A pixel belongs to a triangle when its centre lies inside or on an edge. Works on any winding.
    """
    tri_xy = np.asarray(tri_xy, dtype=np.float64).reshape(-1, 3, 2)
    F = len(tri_xy)
    zbuf = np.full(height * width, np.inf)
    face_buf = np.full(height * width, -1, dtype=np.int64)
    bary_buf = np.zeros((height * width, 3))
    if F == 0:
        return Raster(
            face_buf.reshape(height, width),
            bary_buf.reshape(height, width, 3),
            np.zeros((height, width)),
        )
    x, y = tri_xy[..., 0], tri_xy[..., 1]
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    # Pixel index range whose centres can fall inside the bounding box.
    i0 = np.clip(np.ceil(x.min(1) - 0.5), 0, width).astype(np.int64)
    i1 = np.clip(np.floor(x.max(1) - 0.5), -1, width - 1).astype(np.int64)
    j0 = np.clip(np.ceil(y.min(1) - 0.5), 0, height).astype(np.int64)
    j1 = np.clip(np.floor(y.max(1) - 0.5), -1, height - 1).astype(np.int64)
    nx = np.maximum(i1 - i0 + 1, 0)
    ny = np.maximum(j1 - j0 + 1, 0)
    ok = (nx > 0) & (ny > 0) & (np.abs(area) > 1e-12) & np.all(np.isfinite(tri_xy), axis=(1, 2))
    if tri_z is not None:
        tri_z = np.asarray(tri_z, dtype=np.float64).reshape(-1, 3)
        ok &= np.all(tri_z > 0, axis=1)  # no near-plane clipping: drop triangles behind the eye
    faces = np.flatnonzero(ok)
    counts = (nx * ny)[faces]
    # Chunks of faces whose candidate pixels fit in max_candidates.
    csum = np.cumsum(counts)
    bounds = [0]
    while bounds[-1] < len(faces):
        start_total = csum[bounds[-1] - 1] if bounds[-1] > 0 else 0
        nxt = int(np.searchsorted(csum, start_total + max_candidates, side="right"))
        bounds.append(max(nxt, bounds[-1] + 1))
    for a, b in itertools.pairwise(bounds):
        fs = faces[a:b]
        cnt = counts[a:b]
        rep = np.repeat(np.arange(len(fs)), cnt)
        local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        f = fs[rep]
        px = i0[f] + local % nx[f]
        py = j0[f] + local // nx[f]
        cx, cy = px + 0.5, py + 0.5
        xf, yf = x[f], y[f]
        inv = 1.0 / area[f]
        b0 = ((xf[:, 1] - cx) * (yf[:, 2] - cy) - (xf[:, 2] - cx) * (yf[:, 1] - cy)) * inv
        b1 = ((xf[:, 2] - cx) * (yf[:, 0] - cy) - (xf[:, 0] - cx) * (yf[:, 2] - cy)) * inv
        b2 = 1.0 - b0 - b1
        eps = -1e-9
        inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
        if not inside.any():
            continue
        f, px, py = f[inside], px[inside], py[inside]
        bary = np.stack([b0[inside], b1[inside], b2[inside]], axis=1)
        if tri_z is not None:
            zinv = (bary / tri_z[f]).sum(1)
            depth = 1.0 / zinv
            bary = bary / tri_z[f] / zinv[:, None]  # perspective-correct weights
        else:
            depth = np.zeros(len(f))
        pix = py * width + px
        order = np.lexsort((depth, pix))
        pix_o = pix[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = pix_o[1:] != pix_o[:-1]
        sel = order[first]
        p = pix[sel]
        better = depth[sel] < zbuf[p] if tri_z is not None else face_buf[p] < 0
        sel, p = sel[better], p[better]
        zbuf[p] = depth[sel]
        face_buf[p] = f[sel]
        bary_buf[p] = bary[sel]
    depth_img = (
        np.where(face_buf >= 0, zbuf, 0.0) if tri_z is not None else np.zeros(height * width)
    )
    return Raster(
        face_buf.reshape(height, width),
        bary_buf.reshape(height, width, 3),
        depth_img.reshape(height, width),
    )


def rasterize_mesh(
    vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, c2w: np.ndarray, width: int, height: int
) -> Raster:
    """Rasterise a world-frame mesh (V, 3), (F, 3) seen by an OpenCV camera (K, c2w)."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    uv, z = cv.project(vertices, K, c2w)
    return rasterize(uv[faces], width, height, tri_z=z[faces])
