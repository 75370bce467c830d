"""Textured export: decimate, UV-unwrap, bake colour from views; re-rendering; shading helpers.

Rasterisation is :mod:`datagen.raster` (re-exported here): it renders previews, re-renders baked
meshes, and rasterises UV charts for baking.

Texturing (:func:`texture_mesh`):

1. decimate with ``fast_simplification`` to at most ``max_faces`` faces, and only meshes above
   that (xatlas needs seconds at 20k faces and minutes at 80k, so this comes first);
2. UV-unwrap with ``xatlas`` (vertices split along chart seams);
3. bake (:func:`bake_texture`, :func:`bake_points`): every texel centre of every chart is a 3D
   point on the surface; project it into each view, keep the views where it is visible (its
   planar depth agrees with the view's depth map within a few pixel footprints, and the surface
   faces the camera), and average their colours weighted by cos^2 of the view angle (grazing
   views smear texture), then once more with samples far from that mean down-weighted (a
   glossy highlight one view saw). Texels no view saw take the colour of the nearest seen
   texel in 3D; texels outside the charts take the nearest chart texel (a gutter, so bilinear
   filtering at chart borders does not pull in black);
4. write ``mesh.glb`` (glTF binary, texture embedded) and ``mesh.obj`` + ``mesh.mtl`` +
   ``texture.png``.

Re-rendering (:func:`render_textured`): unlit, optionally supersampled with Cycles' pixel filter
on the coverage, so silhouettes are anti-aliased like the dataset's images, and composited over
a background the way :func:`datagen.dataset.composite` composites them.

Frames: vertices and cameras in the world frame (metres); UVs in [0, 1] with v up (OBJ/trimesh
convention: texture row = (1 - v) * height).
"""

from __future__ import annotations

import io
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datagen import conventions as cv
from datagen.raster import Raster, rasterize, rasterize_mesh

# ----------------------------------------------------------------------------------------------
# Rasterisation: datagen.raster (one implementation for previews, bundles and baking)

__all__ = ["Raster", "rasterize", "rasterize_mesh"]


def interpolate(raster: Raster, faces: np.ndarray, attribute: np.ndarray) -> np.ndarray:
    """Per-vertex (V, C) or per-face-corner (F, 3, C) attribute at the covered pixels, (M, C) in
    row-major pixel order (the order of ``raster.mask``)."""
    mask = raster.mask
    f = raster.face[mask]
    bary = raster.bary[mask]
    attribute = np.asarray(attribute, dtype=np.float64)
    corners = attribute[np.asarray(faces)[f]] if attribute.ndim == 2 else attribute[f]
    return (corners * bary[..., None]).sum(1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals by the right-hand rule (zero for degenerate faces)."""
    v = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def shade_flat(
    vertices: np.ndarray,
    faces: np.ndarray,
    raster: Raster,
    c2w: np.ndarray,
    colour: tuple[float, float, float] = (0.72, 0.74, 0.8),
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
) -> np.ndarray:
    """Flat shading with a headlight: (H, W, 3) float in [0, 1], ``background`` where empty.

    Intensity 0.25 + 0.75 |n . view direction| (two-sided, so inconsistently wound meshes still
    read as surfaces).
    """
    H, W = raster.face.shape
    img = np.empty((H, W, 3))
    img[:] = background
    mask = raster.mask
    if mask.any():
        n = face_normals(vertices, faces)[raster.face[mask]]
        c2w = np.asarray(c2w, dtype=np.float64)
        points = interpolate(raster, faces, vertices)
        to_cam = c2w[:3, 3] - points
        to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
        lam = 0.25 + 0.75 * np.abs((n * to_cam).sum(1))
        img[mask] = lam[:, None] * np.asarray(colour)
    return img


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W, C) ``image`` at continuous pixel coordinates (x, y) (pixel centres at
    i + 0.5), clamping at the borders. Returns (M, C)."""
    H, W = image.shape[:2]
    fx = np.clip(np.asarray(x, dtype=np.float64) - 0.5, 0, W - 1)
    fy = np.clip(np.asarray(y, dtype=np.float64) - 0.5, 0, H - 1)
    x0 = np.minimum(np.floor(fx).astype(np.int64), W - 2 if W > 1 else 0)
    y0 = np.minimum(np.floor(fy).astype(np.int64), H - 2 if H > 1 else 0)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    ax = (fx - x0)[:, None]
    ay = (fy - y0)[:, None]
    img = image.reshape(H, W, -1)
    top = img[y0, x0] * (1 - ax) + img[y0, x1] * ax
    bottom = img[y1, x0] * (1 - ax) + img[y1, x1] * ax
    return top * (1 - ay) + bottom * ay


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (S_h, S_w, C) ``texture`` at (M, 2) UVs (v up) -> (M, C)."""
    Hs, Ws = texture.shape[:2]
    uv = np.asarray(uv, dtype=np.float64)
    return bilinear(texture, uv[:, 0] * Ws, (1.0 - uv[:, 1]) * Hs)


def blackman_harris_weights(width: float, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """1D pixel-filter taps for :func:`downsample`: Cycles' Blackman-Harris filter of setting
    ``width`` pixels, sampled at the centres of ``supersample`` sub-pixels per pixel.

    Cycles makes its Blackman-Harris filter twice as wide as the setting (so that width 1.5
    blurs about as much as a 1.5 px Gaussian): the taps span ``2 * width`` pixels. (Measured on
    datagen's renders at 96-128 px, 4x4 sub-pixels: the alpha of a re-render filtered this way
    matches Cycles' at 37-38 dB on average, against 33-34 dB for a 1-pixel box, 30-31 dB for a
    window only ``width`` wide, and 24-25 dB for one sample per pixel.)

    Returns (offsets, weights): integer sub-pixel offsets j from the sub-pixel just right of / below
    the pixel centre (sub-pixel ``s * i + s // 2``), and weights summing to 1.
    """
    s = int(supersample)
    support = 2.0 * float(width)
    n = int(np.ceil(support / 2 * s)) + 1
    j = np.arange(-n, n + 1)
    # Sub-pixel s i + s // 2 + j has its centre this far from pixel i's centre, in pixels.
    x = (j + 0.5) / s if s % 2 == 0 else j / s
    phase = 2.0 * np.pi * (x / support + 0.5)
    w = (
        0.35875
        - 0.48829 * np.cos(phase)
        + 0.14128 * np.cos(2 * phase)
        - 0.01168 * np.cos(3 * phase)
    )
    w[np.abs(x) >= support / 2] = 0.0
    keep = w > 0
    return j[keep], w[keep] / w[keep].sum()


def downsample(
    image: np.ndarray, supersample: int, filter_width: float | None = None
) -> np.ndarray:
    """(s H, s W, C) -> (H, W, C): the box mean over each pixel's s x s sub-pixels, or with
    ``filter_width`` Cycles' Blackman-Harris pixel filter (:func:`blackman_harris_weights`;
    zero outside the image)."""
    s = int(supersample)
    Hs, Ws = image.shape[:2]
    H, W = Hs // s, Ws // s
    img = np.asarray(image, dtype=np.float64).reshape(Hs, Ws, -1)
    if filter_width is None:
        return img.reshape(H, s, W, s, -1).mean((1, 3))
    j, w = blackman_harris_weights(filter_width, s)
    n = int(np.abs(j).max()) + 1
    pad = np.pad(img, ((n, n), (n, n), (0, 0)))
    rows = s * np.arange(H) + s // 2 + n
    tmp = sum(wk * pad[rows + jk] for jk, wk in zip(j, w, strict=True))
    cols = s * np.arange(W) + s // 2 + n
    return sum(wk * tmp[:, cols + jk] for jk, wk in zip(j, w, strict=True))


def _render_rgba(
    vertices, faces, K, c2w, width, height, supersample, filter_width, shade
) -> np.ndarray:
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    Ks = np.asarray(K, dtype=np.float64).copy()
    Ks[:2] *= s  # s x s sub-pixels per pixel: pixel coordinates scale by s
    raster = rasterize_mesh(vertices, faces, Ks, c2w, width * s, height * s)
    mask = raster.mask
    pre = np.zeros((height * s, width * s, 4))
    if mask.any():
        pre[mask, :3] = shade(raster)
        pre[mask, 3] = 1.0
    box = downsample(pre, s)
    if filter_width is None:
        out = box
    else:
        wide = downsample(pre, s, filter_width)
        inside = box[..., 3:] > 1e-9
        colour = np.where(inside, box[..., :3], wide[..., :3]) / np.maximum(
            np.where(inside, box[..., 3:], wide[..., 3:]), 1e-12
        )
        out = np.concatenate([colour * wide[..., 3:], wide[..., 3:]], axis=-1)
    a = out[..., 3:]
    straight = np.divide(out[..., :3], a, out=np.zeros_like(out[..., :3]), where=a > 1e-12)
    return np.clip(np.concatenate([straight, a], axis=-1), 0.0, 1.0)


def render_textured_rgba(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    texture: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    width: int,
    height: int,
    supersample: int = 1,
    filter_width: float | None = None,
) -> np.ndarray:
    """Render a UV-mapped mesh (unlit) as (H, W, 4) float straight-alpha RGBA in [0, 1].

    uv: (V, 2) per vertex (or (F, 3, 2) per corner); texture: (S, S, 3) float in [0, 1] or uint8.

    ``supersample`` s: rasterise at s x s sub-pixels per pixel. Alpha is the sub-pixel coverage,
    box-filtered over the pixel, or with ``filter_width`` (the dataset's Cycles pixel-filter
    setting, :func:`view_filter_width`) filtered as Cycles filters its film
    (:func:`blackman_harris_weights`), so that silhouettes are anti-aliased like the dataset's
    images. Colour is the mean of the covered sub-pixels inside the pixel (where only the wider
    filter reaches the surface, its weighted mean): the baked texture already carries the blur of
    the images it came from, and filtering it again would blur twice. With s = 1 and no filter,
    alpha is 0 or 1 (pixel centres).
    """
    tex = np.asarray(texture)
    if tex.dtype == np.uint8:
        tex = tex.astype(np.float64) / 255.0
    tex = tex[..., :3]
    return _render_rgba(
        vertices,
        faces,
        K,
        c2w,
        width,
        height,
        supersample,
        filter_width,
        lambda raster: sample_texture(tex, interpolate(raster, faces, uv)),
    )


def render_textured(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    texture: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    width: int,
    height: int,
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    supersample: int = 1,
    filter_width: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render a UV-mapped mesh (unlit): (H, W, 3) float image in [0, 1] and (H, W) bool mask.

    :func:`render_textured_rgba` composited over ``background`` with its alpha (in sRGB, as
    :func:`datagen.dataset.composite` composites the dataset's images); mask: alpha >= 0.5 (the
    pixel centres the mesh covers, without supersampling). For comparisons with the dataset's
    Cycles renders use ``supersample=4`` and the dataset's ``filter_width`` (:func:`view_filter_width`).
    """
    rgba = render_textured_rgba(
        vertices,
        faces,
        uv,
        texture,
        K,
        c2w,
        width,
        height,
        supersample=supersample,
        filter_width=filter_width,
    )
    return over_background(rgba, background), rgba[..., 3] >= 0.5


def over_background(
    rgba: np.ndarray, background: tuple[float, float, float] = (1.0, 1.0, 1.0)
) -> np.ndarray:
    """(H, W, 4) float straight-alpha RGBA -> (H, W, 3) over ``background``, blended in sRGB
    like :func:`datagen.dataset.composite`."""
    a = rgba[..., 3:]
    img = rgba[..., :3] * a + np.asarray(background, dtype=np.float64) * (1.0 - a)
    return np.clip(img, 0.0, 1.0)


def view_filter_width(instance: Any) -> float | None:
    """The Cycles pixel-filter width of an instance's images (``params.json``), or None."""
    try:
        return float(instance.params()["render"]["image_pass"]["filter_width"])
    except (KeyError, TypeError, ValueError):
        return None


# ----------------------------------------------------------------------------------------------
# Views


@dataclass
class ViewImage:
    """One posed image for baking: K (3, 3) px, c2w (4, 4) OpenCV world frame, rgba (H, W, 4)
    float in [0, 1] (straight alpha, sRGB), depth (H, W) planar metres (0 background) or None."""

    K: np.ndarray
    c2w: np.ndarray
    width: int
    height: int
    rgba: np.ndarray
    depth: np.ndarray | None = None


def load_view_images(instance: Any, indices: list[int] | None = None) -> list[ViewImage]:
    """The views of a ``datagen.dataset.Instance`` that have an rgb image (depth when present)."""
    out = []
    views = instance.views()
    for i in range(len(views)) if indices is None else indices:
        v = views[i]
        if v.rgb is None:
            continue
        rgba = instance.load_rgba(i).astype(np.float64) / 255.0
        depth = instance.load_depth(i).astype(np.float64) if v.depth is not None else None
        out.append(ViewImage(np.asarray(v.K), np.asarray(v.c2w), v.width, v.height, rgba, depth))
    return out


# ----------------------------------------------------------------------------------------------
# Decimation, unwrapping, baking


def decimate(
    vertices: np.ndarray, faces: np.ndarray, max_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (fast_simplification) to at most about ``max_faces`` faces; meshes
    already that small come back unchanged."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) <= max_faces:
        return vertices, faces
    import fast_simplification

    v, f = fast_simplification.simplify(
        vertices.astype(np.float32), faces.astype(np.int32), target_count=int(max_faces)
    )
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


@dataclass
class UVMesh:
    """A mesh with one UV per vertex: vertices (V, 3) world frame, faces (F, 3), uv (V, 2) in
    [0, 1] (v up), source (V,) index of each vertex in the mesh before seams were cut."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    source: np.ndarray


def unwrap(
    vertices: np.ndarray, faces: np.ndarray, resolution: int = 1024, padding: int = 2
) -> UVMesh:
    """UV-unwrap with xatlas, packing charts for a ``resolution``^2 atlas with ``padding`` texels
    between charts."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(
        np.ascontiguousarray(vertices, dtype=np.float32),
        np.ascontiguousarray(faces, dtype=np.uint32),
    )
    pack = xatlas.PackOptions()
    pack.resolution = int(resolution)
    pack.padding = int(padding)
    pack.bilinear = True
    atlas.generate(pack_options=pack)
    vmapping, indices, uvs = atlas[0]
    return UVMesh(
        vertices=np.asarray(vertices, dtype=np.float64)[vmapping],
        faces=np.asarray(indices, dtype=np.int64),
        uv=np.asarray(uvs, dtype=np.float64),
        source=np.asarray(vmapping, dtype=np.int64),
    )


@dataclass
class BakeResult:
    """texture: (S, S, 3) uint8 sRGB. chart_texels: texels inside charts; seen: of those, how
    many at least one view saw; views_used: views that contributed."""

    texture: np.ndarray
    chart_texels: int
    seen: int
    views_used: int
    stats: dict[str, Any] = field(default_factory=dict)


def sample_depth(depth: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Planar depth at continuous pixel coordinates (M,): bilinear where the four surrounding
    pixel centres all hold foreground depth, else the depth of the pixel containing (x, y)
    (so a silhouette never blends foreground with the background's 0)."""
    H, W = depth.shape
    fx = np.clip(x - 0.5, 0, W - 1)
    fy = np.clip(y - 0.5, 0, H - 1)
    x0 = np.minimum(np.floor(fx).astype(np.int64), max(W - 2, 0))
    y0 = np.minimum(np.floor(fy).astype(np.int64), max(H - 2, 0))
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    ax, ay = fx - x0, fy - y0
    d00, d01, d10, d11 = depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]
    bil = (d00 * (1 - ax) + d01 * ax) * (1 - ay) + (d10 * (1 - ax) + d11 * ax) * ay
    near = depth[np.clip(y.astype(np.int64), 0, H - 1), np.clip(x.astype(np.int64), 0, W - 1)]
    full = (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    return np.where(full, bil, near)


@dataclass
class BakeOptions:
    """How :func:`bake_points` decides visibility and weighs views.

    Visibility: a surface point at planar depth z is seen by a view when the view's depth map,
    interpolated where it projects (:func:`sample_depth`), is within
    ``(depth_tolerance_px + slope_tolerance * tan(view angle))`` pixel footprints (z / fx) of z,
    and the surface is within acos(min_cos) of facing the camera. Loose tolerances let points
    hidden just behind a thin occluder (a table top over its apron) take the occluder's colour;
    tight ones reject visible points of a reconstruction that misses the true surface. A view
    without a depth map is tested against the mesh's own depth, rasterised from that view.

    visibility: "dataset" (the views' depth maps, falling back to the mesh's own depth where a
    view has none) or "mesh" (always the mesh's own depth: for reconstructions that miss the
    true surface by more than the tolerance, so the dataset's depth would reject most points).

    Weights: cos^2 of the view angle (grazing views smear texture) times the sample's alpha
    (premultiplied: silhouette pixels that are part background count less). Lit renders carry
    view-dependent light (a glossy highlight in one view): each of ``reweight`` further passes
    down-weights every sample by 1 / (1 + (d / outlier_scale)^2), d the L1 distance of its colour
    from the previous pass's mean, so that a highlight one view of several saw does not brighten
    the point for all. The first pass keeps its samples for the others while they fit in
    ``cache_bytes`` (the rest are recomputed).
    """

    depth_tolerance_px: float = 1.0
    slope_tolerance: float = 0.5
    min_cos: float = 0.1
    visibility: str = "dataset"
    reweight: int = 1
    outlier_scale: float = 0.1
    cache_bytes: int = 512 << 20

    def __post_init__(self) -> None:
        if self.visibility not in ("dataset", "mesh"):
            raise ValueError(f"visibility must be 'dataset' or 'mesh', got {self.visibility!r}")


def bake_points(
    points: np.ndarray,
    normals: np.ndarray,
    views: list[ViewImage],
    vertices: np.ndarray,
    faces: np.ndarray,
    options: BakeOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Colour of surface ``points`` (M, 3) with unit ``normals`` (M, 3) from posed ``views``
    (:class:`BakeOptions`); ``vertices``/``faces``: the mesh they lie on (for its own depth where
    a view has no depth map). Returns (M, 3) colour in [0, 1] (sRGB, as the images; 0 where
    unseen), (M,) bool seen, and the number of views that saw any point."""
    opt = options or BakeOptions()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    own_depth: dict[int, np.ndarray] = {}

    def samples(k: int, view: ViewImage) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points view k sees, their weights, and the premultiplied RGBA samples there."""
        depth_map = view.depth if opt.visibility == "dataset" else None
        if depth_map is None:
            if k not in own_depth:
                own_depth[k] = rasterize_mesh(
                    vertices, faces, view.K, view.c2w, view.width, view.height
                ).depth
            depth_map = own_depth[k]
        pix, z = cv.project(points, view.K, view.c2w)
        centre = np.asarray(view.c2w, dtype=np.float64)[:3, 3]
        to_cam = centre - points
        to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
        cos = np.abs((normals * to_cam).sum(1))  # |.|: tolerate inward-wound reconstructions
        inb = (
            (z > 0)
            & (pix[:, 0] >= 0)
            & (pix[:, 0] < view.width)
            & (pix[:, 1] >= 0)
            & (pix[:, 1] < view.height)
        )
        inb &= cos >= opt.min_cos
        idx = np.flatnonzero(inb)
        if len(idx) == 0:
            return idx, np.zeros(0), np.zeros((0, 4))
        d = sample_depth(depth_map, pix[idx, 0], pix[idx, 1])
        footprint = z[idx] / float(view.K[0, 0])
        # Interpolated depth follows a smooth surface to well within a pixel footprint; what is
        # left grows with the slant (tan of the view angle) where the surface curves or the
        # interpolation fell back to the nearest pixel.
        tan = np.sqrt(np.maximum(1.0 - cos[idx] ** 2, 0.0)) / np.maximum(cos[idx], 0.25)
        tol = footprint * (opt.depth_tolerance_px + opt.slope_tolerance * tan)
        vis = (d > 0) & (np.abs(z[idx] - d) <= tol)
        idx = idx[vis]
        rgba = view.rgba
        premult = np.concatenate([rgba[..., :3] * rgba[..., 3:4], rgba[..., 3:4]], axis=-1)
        return idx, cos[idx] ** 2, bilinear(premult, pix[idx, 0], pix[idx, 1])

    cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    budget = int(opt.cache_bytes) if opt.reweight > 0 else 0

    def view_samples(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`samples`, kept (compactly) for the re-weighting passes while the budget lasts."""
        nonlocal budget
        if k in cache:
            return cache[k]
        idx, w, s = samples(k, views[k])
        compact = (idx.astype(np.int32), w.astype(np.float32), s.astype(np.float32))
        size = sum(a.nbytes for a in compact)
        if size <= budget:
            cache[k] = compact
            budget -= size
        return idx, w, s

    def average(previous: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
        acc = np.zeros((len(points), 3))
        wsum = np.zeros(len(points))
        used = 0
        for k in range(len(views)):
            idx, w, s = view_samples(k)
            if len(idx) == 0:
                continue
            if previous is not None:
                straight = s[:, :3] / np.maximum(s[:, 3:4], 1e-6)
                w = w / (1.0 + (np.abs(straight - previous[idx]).sum(1) / opt.outlier_scale) ** 2)
            # Straight colour is s_rgb / s_a; weighting it by w * s_a discounts silhouette
            # pixels that are part background, and needs no division.
            acc[idx] += w[:, None] * s[:, :3]
            wsum[idx] += w * s[:, 3]
            used += 1
        seen = wsum > 1e-8
        colour = np.zeros((len(points), 3))
        colour[seen] = acc[seen] / wsum[seen, None]
        return colour, seen, used

    colour, seen, used = average(None)
    for _ in range(max(int(opt.reweight), 0)):
        robust, robust_seen, _ = average(colour)
        colour[robust_seen] = robust[robust_seen]
    return np.clip(colour, 0.0, 1.0), seen, used


def fill_unseen(
    points: np.ndarray,
    colour: np.ndarray,
    seen: np.ndarray,
    fallback: tuple[float, float, float] = (0.5, 0.5, 0.5),
) -> np.ndarray:
    """Points no view saw take the colour of the nearest seen point in 3D (``fallback`` when
    none was seen)."""
    from scipy.spatial import cKDTree

    colour = np.array(colour, dtype=np.float64)
    if seen.any() and not seen.all():
        _, nearest = cKDTree(points[seen]).query(points[~seen], k=1)
        colour[~seen] = colour[seen][nearest]
    elif not seen.any():
        colour[:] = fallback
    return colour


def bake_texture(
    mesh: UVMesh,
    views: list[ViewImage],
    size: int = 1024,
    depth_tolerance_px: float = 1.0,
    slope_tolerance: float = 0.5,
    min_cos: float = 0.1,
    fallback: tuple[float, float, float] = (0.5, 0.5, 0.5),
    visibility: str = "dataset",
    reweight: int = 1,
    outlier_scale: float = 0.1,
) -> BakeResult:
    """Bake colour from posed views into a ``size``^2 texture: every texel centre inside a chart
    is a surface point, coloured by :func:`bake_points` (options: :class:`BakeOptions`), unseen
    texels by their nearest seen texel in 3D, texels outside the charts by the nearest chart
    texel (a gutter, so bilinear filtering at chart borders does not pull in black)."""
    from scipy import ndimage

    options = BakeOptions(
        depth_tolerance_px, slope_tolerance, min_cos, visibility, reweight, outlier_scale
    )
    S = int(size)
    uv = mesh.uv
    tri_xy = np.stack([uv[:, 0] * S, (1.0 - uv[:, 1]) * S], axis=1)[mesh.faces]
    raster = rasterize(tri_xy, S, S)
    chart = raster.mask
    points = interpolate(raster, mesh.faces, mesh.vertices)  # (M, 3) world
    normals = face_normals(mesh.vertices, mesh.faces)[raster.face[chart]]
    colour, seen, used = bake_points(points, normals, views, mesh.vertices, mesh.faces, options)
    colour = fill_unseen(points, colour, seen, fallback)
    tex = np.zeros((S, S, 3))
    tex[chart] = colour
    if chart.any() and not chart.all():
        # Gutter: every texel outside the charts copies its nearest chart texel.
        _, (iy, ix) = ndimage.distance_transform_edt(~chart, return_indices=True)
        tex = tex[iy, ix]
    texture = np.clip(np.round(tex * 255.0), 0, 255).astype(np.uint8)
    return BakeResult(
        texture,
        int(chart.sum()),
        int(seen.sum()),
        used,
        {"coverage": float(seen.mean()) if len(seen) else 0.0},
    )


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals (zero for isolated vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length: twice the area
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


def bake_vertex_colours(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: list[ViewImage],
    options: BakeOptions | None = None,
) -> np.ndarray:
    """Per-vertex colours (V, 3) in [0, 1] by :func:`bake_points` at the vertices: no UVs, so
    detail finer than the mesh's edges is lost (the bench's baseline for the texture)."""
    v = np.asarray(vertices, dtype=np.float64)
    colour, seen, _ = bake_points(v, vertex_normals(v, faces), views, v, faces, options)
    return fill_unseen(v, colour, seen)


def render_vertex_colours_rgba(
    vertices: np.ndarray,
    faces: np.ndarray,
    colours: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    width: int,
    height: int,
    supersample: int = 1,
    filter_width: float | None = None,
) -> np.ndarray:
    """:func:`render_textured_rgba` for per-vertex colours (V, 3) instead of a texture."""
    return _render_rgba(
        vertices,
        faces,
        K,
        c2w,
        width,
        height,
        supersample,
        filter_width,
        lambda raster: interpolate(raster, faces, colours),
    )


# ----------------------------------------------------------------------------------------------
# Export


def textured_trimesh(mesh: UVMesh, texture: np.ndarray) -> Any:
    """A ``trimesh.Trimesh`` with TextureVisuals (the atlas as a PIL image)."""
    import trimesh
    from PIL import Image

    visual = trimesh.visual.TextureVisuals(uv=mesh.uv, image=Image.fromarray(texture))
    return trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, visual=visual, process=False)


def obj_text(mesh: UVMesh, mtl_name: str = "mesh.mtl", material: str = "baked") -> str:
    """Wavefront OBJ with one UV per vertex (``f v/vt``), referencing ``mtl_name``."""
    buf = io.StringIO()
    buf.write(f"# neural-scenes textured export\nmtllib {mtl_name}\n")
    np.savetxt(buf, mesh.vertices, fmt="v %.7g %.7g %.7g")
    np.savetxt(buf, mesh.uv, fmt="vt %.7g %.7g")
    buf.write(f"usemtl {material}\n")
    f = mesh.faces + 1
    np.savetxt(buf, np.repeat(f, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    return buf.getvalue()


def mtl_text(texture_name: str = "texture.png", material: str = "baked") -> str:
    return f"newmtl {material}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {texture_name}\n"


def write_textured(
    mesh: UVMesh, texture: np.ndarray, directory: str | os.PathLike[str]
) -> dict[str, str]:
    """Write mesh.glb, mesh.obj, mesh.mtl and texture.png into ``directory`` (each atomically).

    Returns the bundle ``files`` entries: {"mesh_glb", "mesh_obj", "mesh_mtl", "texture"}.
    """
    from PIL import Image

    from datagen.dataset import atomic_write_bytes

    directory = Path(directory)
    png = io.BytesIO()
    Image.fromarray(texture).save(png, format="PNG")
    atomic_write_bytes(directory / "texture.png", png.getvalue())
    atomic_write_bytes(directory / "mesh.obj", obj_text(mesh).encode())
    atomic_write_bytes(directory / "mesh.mtl", mtl_text().encode())
    glb = textured_trimesh(mesh, texture).export(file_type="glb")
    atomic_write_bytes(directory / "mesh.glb", glb)
    return {
        "mesh_glb": "mesh.glb",
        "mesh_obj": "mesh.obj",
        "mesh_mtl": "mesh.mtl",
        "texture": "texture.png",
    }


@dataclass
class TexturedMesh:
    """What :func:`texture_mesh` produces: the UV mesh, its baked atlas and timings (seconds)."""

    mesh: UVMesh
    bake: BakeResult
    seconds: dict[str, float]
    faces_in: int


def texture_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    views: list[ViewImage],
    max_faces: int = 20_000,
    size: int = 1024,
    depth_tolerance_px: float = 1.0,
    visibility: str = "dataset",
    reweight: int = 1,
) -> TexturedMesh:
    """Decimate (only above ``max_faces``), unwrap and bake a world-frame mesh from ``views``
    (see :func:`bake_texture`)."""
    t0 = time.perf_counter()
    v, f = decimate(vertices, faces, max_faces)
    t1 = time.perf_counter()
    uvmesh = unwrap(v, f, resolution=size)
    t2 = time.perf_counter()
    bake = bake_texture(
        uvmesh,
        views,
        size=size,
        depth_tolerance_px=depth_tolerance_px,
        visibility=visibility,
        reweight=reweight,
    )
    t3 = time.perf_counter()
    return TexturedMesh(
        uvmesh,
        bake,
        {"decimate": t1 - t0, "unwrap": t2 - t1, "bake": t3 - t2, "total": t3 - t0},
        faces_in=len(faces),
    )
