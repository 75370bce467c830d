"""Textured export: decimate, UV-unwrap, bake colour from views; shading helpers.

Rasterisation is :mod:`datagen.raster` (re-exported here): it renders previews, re-renders baked
meshes, and rasterises UV charts for baking.

Texturing (:func:`texture_mesh`):

1. decimate with ``fast_simplification`` to at most ``max_faces`` faces (xatlas needs seconds at
   20k faces and minutes at 80k, so this comes first);
2. UV-unwrap with ``xatlas`` (vertices split along chart seams);
3. bake: every texel centre of every chart is a 3D point on the surface; project it into each
   view, keep the views where it is visible (its planar depth agrees with the view's depth map
   within a few pixel footprints, and the surface faces the camera), and average their colours
   weighted by cos^2 of the view angle (grazing views smear texture). Texels no view saw take
   the colour of the nearest seen texel in 3D; texels outside the charts take the nearest chart
   texel (a gutter, so bilinear filtering at chart borders does not pull in black);
4. write ``mesh.glb`` (glTF binary, texture embedded) and ``mesh.obj`` + ``mesh.mtl`` +
   ``texture.png``.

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
) -> tuple[np.ndarray, np.ndarray]:
    """Render a UV-mapped mesh (unlit): returns (H, W, 3) float image in [0, 1] and (H, W) mask.

    uv: (V, 2) per vertex (or (F, 3, 2) per corner); texture: (S, S, 3) float in [0, 1] or uint8.
    """
    tex = np.asarray(texture)
    if tex.dtype == np.uint8:
        tex = tex.astype(np.float64) / 255.0
    raster = rasterize_mesh(vertices, faces, K, c2w, width, height)
    img = np.empty((height, width, 3))
    img[:] = background
    mask = raster.mask
    if mask.any():
        img[mask] = sample_texture(tex[..., :3], interpolate(raster, faces, uv))
    return np.clip(img, 0.0, 1.0), mask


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


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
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


def unwrap(vertices: np.ndarray, faces: np.ndarray, resolution: int = 1024, padding: int = 2) -> UVMesh:
    """UV-unwrap with xatlas, packing charts for a ``resolution``^2 atlas with ``padding`` texels
    between charts."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, dtype=np.float32),
                   np.ascontiguousarray(faces, dtype=np.uint32))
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


def bake_texture(
    mesh: UVMesh,
    views: list[ViewImage],
    size: int = 1024,
    depth_tolerance_px: float = 1.0,
    slope_tolerance: float = 0.5,
    min_cos: float = 0.1,
    fallback: tuple[float, float, float] = (0.5, 0.5, 0.5),
    visibility: str = "dataset",
) -> BakeResult:
    """Bake colour from posed views into a ``size``^2 texture (see the module docstring).

    Visibility: a texel point at planar depth z is seen by a view when the view's depth map,
    interpolated where it projects (:func:`sample_depth`), is within
    ``(depth_tolerance_px + slope_tolerance * tan(view angle))`` pixel footprints (z / fx) of z,
    and the surface is within acos(min_cos) of facing the camera. Loose tolerances let texels
    hidden just behind a thin occluder (a table top over its apron) take the occluder's colour;
    tight ones reject visible texels of a reconstruction that misses the true surface. A view
    without a depth map is tested against this mesh's own depth, rasterised from that view.

    visibility: "dataset" (the views' depth maps, falling back to the mesh's own depth where a
    view has none) or "mesh" (always the mesh's own depth: for reconstructions that miss the
    true surface by more than the tolerance, so the dataset's depth would reject most texels).
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree

    if visibility not in ("dataset", "mesh"):
        raise ValueError(f"visibility must be 'dataset' or 'mesh', got {visibility!r}")
    S = int(size)
    uv = mesh.uv
    tri_xy = np.stack([uv[:, 0] * S, (1.0 - uv[:, 1]) * S], axis=1)[mesh.faces]
    raster = rasterize(tri_xy, S, S)
    chart = raster.mask
    points = interpolate(raster, mesh.faces, mesh.vertices)  # (M, 3) world
    normals = face_normals(mesh.vertices, mesh.faces)[raster.face[chart]]
    acc = np.zeros((len(points), 3))
    wsum = np.zeros(len(points))
    used = 0
    for view in views:
        depth_map = view.depth if visibility == "dataset" else None
        if depth_map is None:
            depth_map = rasterize_mesh(mesh.vertices, mesh.faces, view.K, view.c2w, view.width,
                                       view.height).depth
        pix, z = cv.project(points, view.K, view.c2w)
        centre = np.asarray(view.c2w, dtype=np.float64)[:3, 3]
        to_cam = centre - points
        to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
        cos = np.abs((normals * to_cam).sum(1))  # |.|: tolerate inward-wound reconstructions
        inb = (z > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < view.width) & (pix[:, 1] >= 0) & (pix[:, 1] < view.height)
        inb &= cos >= min_cos
        idx = np.flatnonzero(inb)
        if len(idx) == 0:
            continue
        d = sample_depth(depth_map, pix[idx, 0], pix[idx, 1])
        footprint = z[idx] / float(view.K[0, 0])
        # Interpolated depth follows a smooth surface to well within a pixel footprint; what is
        # left grows with the slant (tan of the view angle) where the surface curves or the
        # interpolation fell back to the nearest pixel.
        tan = np.sqrt(np.maximum(1.0 - cos[idx] ** 2, 0.0)) / np.maximum(cos[idx], 0.25)
        tol = footprint * (depth_tolerance_px + slope_tolerance * tan)
        vis = (d > 0) & (np.abs(z[idx] - d) <= tol)
        idx = idx[vis]
        if len(idx) == 0:
            continue
        rgba = view.rgba
        premult = np.concatenate([rgba[..., :3] * rgba[..., 3:4], rgba[..., 3:4]], axis=-1)
        s = bilinear(premult, pix[idx, 0], pix[idx, 1])
        w = cos[idx] ** 2
        # Straight colour is s_rgb / s_a; weighting it by w * s_a discounts silhouette pixels that
        # are part background, and needs no division.
        acc[idx] += w[:, None] * s[:, :3]
        wsum[idx] += w * s[:, 3]
        used += 1
    seen = wsum > 1e-8
    colour = np.empty((len(points), 3))
    colour[seen] = acc[seen] / wsum[seen, None]
    if seen.any() and not seen.all():
        _, nearest = cKDTree(points[seen]).query(points[~seen], k=1)
        colour[~seen] = colour[seen][nearest]
    elif not seen.any():
        colour[:] = fallback
    tex = np.zeros((S, S, 3))
    tex[chart] = colour
    if chart.any() and not chart.all():
        # Gutter: every texel outside the charts copies its nearest chart texel.
        _, (iy, ix) = ndimage.distance_transform_edt(~chart, return_indices=True)
        tex = tex[iy, ix]
    texture = np.clip(np.round(tex * 255.0), 0, 255).astype(np.uint8)
    return BakeResult(texture, int(chart.sum()), int(seen.sum()), used,
                      {"coverage": float(seen.mean()) if len(seen) else 0.0})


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
    return (
        f"newmtl {material}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {texture_name}\n"
    )


def write_textured(mesh: UVMesh, texture: np.ndarray, directory: str | os.PathLike[str]) -> dict[str, str]:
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
    return {"mesh_glb": "mesh.glb", "mesh_obj": "mesh.obj", "mesh_mtl": "mesh.mtl",
            "texture": "texture.png"}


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
) -> TexturedMesh:
    """Decimate, unwrap and bake a world-frame mesh from ``views`` (see :func:`bake_texture`)."""
    t0 = time.perf_counter()
    v, f = decimate(vertices, faces, max_faces)
    t1 = time.perf_counter()
    uvmesh = unwrap(v, f, resolution=size)
    t2 = time.perf_counter()
    bake = bake_texture(uvmesh, views, size=size, depth_tolerance_px=depth_tolerance_px,
                        visibility=visibility)
    t3 = time.perf_counter()
    return TexturedMesh(
        uvmesh, bake, {"decimate": t1 - t0, "unwrap": t2 - t1, "bake": t3 - t2, "total": t3 - t0},
        faces_in=len(faces),
    )
