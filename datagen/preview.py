"""Preview pictures of a dataset, to look at before training on it (no Blender, no matplotlib).

:func:`write_preview` writes into ``<dataset>/preview/`` (or ``out_dir``):

``contact_sheet.png``
    One row per instance (round-robin over the classes, at most ``max_instances``), for each of up
    to ``max_views`` views (evenly spaced over the instance's views) three tiles: RGB composited on
    a checkerboard, planar depth colour-mapped (near = yellow, far = purple, background black) and
    normals as a standard normal map (``0.5 n + 0.5`` in the OpenGL camera frame: x right, y up, z
    towards the viewer, so surfaces facing the camera are blue; background black). Each row is
    labelled with the instance id and the view indices.
``turntable-<class>-<instance>.png``
    The ground-truth ``mesh.ply`` (canonical frame) from ``turntable_views`` directions around +Z,
    rasterised with a small numpy z-buffer (:func:`rasterize`) and flat Lambert shading.
``occupancy.png``
    Per instance, the ``points.npz`` samples within a thin slab around z = 0 (canonical frame, seen
    from +Z: x right, y up), red inside and blue outside, with the ``pointcloud.npz`` surface points
    of the slab in black: inside/outside labels and the surface should agree at a glance.

Imports numpy and the standard library; Pillow and trimesh lazily (through :mod:`.dataset`).
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import conventions as cv
from .dataset import Dataset, Instance, atomic_write_bytes, composite
from .raster import rasterize_mesh

PAD = 2  # pixels between tiles and around the sheet
LABEL_H = 14  # label band above each row
KINDS = ("rgb", "depth", "normal")
SHEET_BG = (48, 48, 48)
TURNTABLE_BG = (245, 245, 245)

# Viridis sampled at t = 0, 1/16, ..., 1 (the published colour map's values, 4 decimals);
# piecewise-linear interpolation between them stays within 0.025 (about 6/255) of the original.
_VIRIDIS = np.array(
    [
        [0.2670, 0.0049, 0.3294],
        [0.2823, 0.0950, 0.4173],
        [0.2788, 0.1755, 0.4834],
        [0.2590, 0.2515, 0.5247],
        [0.2297, 0.3224, 0.5457],
        [0.1994, 0.3876, 0.5546],
        [0.1727, 0.4488, 0.5579],
        [0.1490, 0.5081, 0.5572],
        [0.1276, 0.5669, 0.5506],
        [0.1206, 0.6258, 0.5335],
        [0.1579, 0.6838, 0.5017],
        [0.2461, 0.7389, 0.4520],
        [0.3692, 0.7889, 0.3829],
        [0.5160, 0.8312, 0.2943],
        [0.6785, 0.8637, 0.1895],
        [0.8456, 0.8873, 0.0997],
        [0.9932, 0.9062, 0.1439],
    ]
)


def colormap(t: np.ndarray) -> np.ndarray:
    """Viridis approximation: values in [0, 1] (clipped) of any shape -> (..., 3) float in [0, 1]."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    x = np.linspace(0.0, 1.0, len(_VIRIDIS))
    return np.stack([np.interp(t, x, _VIRIDIS[:, c]) for c in range(3)], axis=-1)


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)


def depth_to_rgb(depth: np.ndarray) -> np.ndarray:
    """Planar depth (H, W), 0 = background -> (H, W, 3) uint8: colour-mapped over the view's own
    foreground range, near bright (yellow), far dark (purple), background exactly black."""
    depth = np.asarray(depth, dtype=np.float64)
    fg = depth > 0
    out = np.zeros((*depth.shape, 3), np.uint8)
    if fg.any():
        lo, hi = depth[fg].min(), depth[fg].max()
        t = (depth[fg] - lo) / (hi - lo) if hi > lo else np.zeros(fg.sum())
        out[fg] = _u8(colormap(1.0 - t))
    return out


def normals_to_rgb(normal_world: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """World-frame normals (H, W, 3), 0 = background -> (H, W, 3) uint8 normal map in the OpenGL
    camera frame (x right, y up, z towards the viewer), the way normal maps are usually shown."""
    n_cv = cv.normals_world_to_camera(normal_world, c2w)  # OpenCV camera frame
    n_gl = n_cv @ cv.OPENCV_TO_BLENDER[:3, :3]  # flip y and z (diagonal, so its own transpose)
    fg = np.any(normal_world != 0, axis=-1)
    out = np.zeros((*fg.shape, 3), np.uint8)
    out[fg] = _u8(0.5 * n_gl[fg] + 0.5)
    return out


def checkerboard(height: int, width: int, square: int = 8) -> np.ndarray:
    """(H, W, 3) float light/dark grey checkerboard, to see transparency against."""
    yy, xx = np.mgrid[0:height, 0:width]
    light = ((yy // square + xx // square) % 2).astype(bool)
    return np.where(light[..., None], 0.8, 0.6) * np.ones(3)


# ----------------------------------------------------------------------------------------------
# Rasterisation: datagen.raster


def rasterize(
    vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, c2w: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer rasterisation of a triangle mesh (vertices (V, 3) world, faces (F, 3)) through an
    OpenCV camera. Returns ``(depth, face)``: (H, W) planar depth (0 = background) and (H, W)
    int64 index of the visible face (-1 = background). A view of :func:`datagen.raster.rasterize_mesh`.
    """
    r = rasterize_mesh(vertices, faces, K, c2w, width, height)
    return r.depth, r.face


def _bounding_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    v = np.asarray(vertices, dtype=np.float64)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    return centre, float(np.linalg.norm(v - centre, axis=1).max())


def turntable_cameras(
    vertices: np.ndarray,
    n_views: int = 8,
    size: int = 128,
    elevation: float = 20.0,
    fov: float = 30.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(K, c2w)`` of ``n_views`` cameras on a circle around +Z at ``elevation`` degrees, looking
    at the mesh's bounding-box centre from far enough that its bounding sphere fits the square
    image of ``size`` pixels with ``fov`` degrees of field of view."""
    centre, radius = _bounding_sphere(vertices)
    distance = 1.05 * max(radius, 1e-6) / np.sin(np.deg2rad(fov) / 2.0)
    K = cv.K_from_fov(fov, size, size)
    el = np.deg2rad(elevation)
    cams = []
    for k in range(n_views):
        az = 2.0 * np.pi * k / n_views - np.pi / 2.0  # view 0 looks from -Y: the shape's front
        eye = centre + distance * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
        )
        cams.append((K, cv.look_at(eye, centre)))
    return cams


def shade(
    vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, c2w: np.ndarray, size: int
) -> np.ndarray:
    """(size, size, 3) uint8 flat-Lambert rendering: a head light a little above the camera."""
    _, face = rasterize(vertices, faces, K, c2w, size, size)
    v = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    # towards the camera (-forward) and up the image (-y of the OpenCV camera)
    light = -c2w[:3, 2] - 0.5 * c2w[:3, 1]
    light /= np.linalg.norm(light)
    lambert = np.clip(n @ light, 0.0, 1.0)
    base = np.array([0.70, 0.76, 0.88])
    img = np.empty((size, size, 3))
    img[:] = np.asarray(TURNTABLE_BG) / 255.0
    fg = face >= 0
    img[fg] = base * (0.25 + 0.75 * lambert[face[fg]])[:, None]
    return _u8(img)


def turntable(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    n_views: int = 8,
    size: int = 128,
    elevation: float = 20.0,
) -> np.ndarray:
    """(size, n_views * size, 3) uint8 strip of :func:`shade` views around the mesh."""
    tiles = [
        shade(vertices, faces, K, c2w, size)
        for K, c2w in turntable_cameras(vertices, n_views, size, elevation)
    ]
    return np.concatenate(tiles, axis=1)


def occupancy_slice(
    points: np.ndarray,
    occupancies: np.ndarray,
    surface: np.ndarray,
    size: int = 128,
    slab: float | None = None,
) -> np.ndarray:
    """(size, size, 3) uint8: samples with |z| < slab (canonical frame) seen from +Z, x right, y up;
    inside red, outside blue, surface points of the slab black, empty white; 2x2-pixel dots.

    ``slab=None`` picks the half-thickness that holds about size^2 / 8 of the uniform samples
    (0.02 for the default 100k points at 128 px), so sparse files still show a section.
    """
    pts = np.asarray(points, dtype=np.float64)
    ext = max(float(np.abs(pts).max(initial=0.5)), 1e-6)
    if slab is None:
        slab = ext * min(1.0, size * size / 8 / max(len(pts), 1))
    img = np.full((size, size, 3), 255, np.uint8)

    def plot(p: np.ndarray, colour: tuple[int, int, int]) -> None:
        p = p[np.abs(p[:, 2]) < slab]
        u = ((p[:, 0] + ext) / (2 * ext) * (size - 1)).astype(np.int64)
        v = ((ext - p[:, 1]) / (2 * ext) * (size - 1)).astype(np.int64)
        for du in (0, 1):
            for dv in (0, 1):
                img[np.clip(v + dv, 0, size - 1), np.clip(u + du, 0, size - 1)] = colour

    occ = np.asarray(occupancies, dtype=bool)
    plot(pts[~occ], (120, 160, 230))
    plot(pts[occ], (220, 50, 50))
    plot(np.asarray(surface, dtype=np.float64), (0, 0, 0))
    return img


# ----------------------------------------------------------------------------------------------
# Contact sheet


@dataclass(frozen=True)
class SheetLayout:
    """Geometry of the contact sheet: ``rows`` instances x ``views`` x (rgb, depth, normal) tiles
    of ``tile_w`` x ``tile_h`` pixels, :data:`PAD` apart, each row under a :data:`LABEL_H` band."""

    rows: int
    views: int
    tile_w: int
    tile_h: int

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the sheet in pixels."""
        cols = self.views * len(KINDS)
        return PAD + cols * (self.tile_w + PAD), PAD + self.rows * (LABEL_H + self.tile_h + PAD)

    def tile_box(self, row: int, view: int, kind: str) -> tuple[int, int, int, int]:
        """(left, top, right, bottom) of a tile, right/bottom exclusive."""
        col = view * len(KINDS) + KINDS.index(kind)
        x = PAD + col * (self.tile_w + PAD)
        y = PAD + row * (LABEL_H + self.tile_h + PAD) + LABEL_H
        return x, y, x + self.tile_w, y + self.tile_h


def _evenly_spaced(n: int, k: int) -> list[int]:
    k = min(n, k)
    return [int((j + 0.5) * n / k) for j in range(k)]


def pick_instances(ds: Dataset, max_instances: int) -> list[str]:
    """Up to ``max_instances`` complete instance ids, round-robin over the classes (sorted)."""
    by_class: dict[str, list[str]] = {}
    for iid in ds.instance_ids():
        by_class.setdefault(iid.split("/")[0], []).append(iid)
    picked: list[str] = []
    queues = [list(v) for _, v in sorted(by_class.items())]
    while len(picked) < max_instances and any(queues):
        for q in queues:
            if q and len(picked) < max_instances:
                picked.append(q.pop(0))
    return picked


def _fit(img: np.ndarray, w: int, h: int, nearest: bool) -> Any:
    """``img`` scaled to fit (w, h) keeping its aspect ratio, as a PIL image."""
    from PIL import Image

    im = Image.fromarray(img)
    H, W = img.shape[:2]
    s = min(w / W, h / H)
    size = (max(1, round(W * s)), max(1, round(H * s)))
    if size != (W, H):
        im = im.resize(size, Image.Resampling.NEAREST if nearest else Image.Resampling.BILINEAR)
    return im


def contact_sheet(
    ds: Dataset, instance_ids: list[str], *, max_views: int = 6, tile: int | None = 96
) -> tuple[Any, SheetLayout]:
    """The contact sheet as a PIL RGB image and its layout.

    ``tile``: longer side of a tile in pixels (aspect from the first instance's first view);
    None keeps the first view's native size. Depth and normal tiles are scaled with nearest
    neighbour, so background pixels stay exactly black.
    """
    from PIL import Image, ImageDraw, ImageFont

    insts: list[Instance] = [ds.instance(i) for i in instance_ids]
    views0 = insts[0].views() if insts else []
    W0, H0 = (views0[0].width, views0[0].height) if views0 else (1, 1)
    if tile is None:
        tw, th = W0, H0
    elif W0 >= H0:
        tw, th = tile, max(1, round(tile * H0 / W0))
    else:
        tw, th = max(1, round(tile * W0 / H0)), tile
    n_views = max([min(len(i.views()), max_views) for i in insts], default=0)
    layout = SheetLayout(rows=len(insts), views=max(n_views, 1), tile_w=tw, tile_h=th)
    sheet = Image.new("RGB", layout.size, SHEET_BG)
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default()
    for row, inst in enumerate(insts):
        views = inst.views()
        chosen = _evenly_spaced(len(views), max_views)
        label = f"{inst.id}   views {' '.join(map(str, chosen))}   (rgb | depth | normal)"
        x, y, _, _ = layout.tile_box(row, 0, "rgb")
        draw.text((x, y - LABEL_H + 1), label, fill=(235, 235, 235), font=font)
        for col, i in enumerate(chosen):
            v = views[i]
            rgba = inst.load_rgba(i)
            # composite() broadcasts its background, so a per-pixel checkerboard works as well
            tiles = {"rgb": (_u8(composite(rgba, checkerboard(*rgba.shape[:2]))), False)}
            if v.depth is not None:
                tiles["depth"] = (depth_to_rgb(inst.load_depth(i)), True)
            if v.normal is not None:
                tiles["normal"] = (normals_to_rgb(inst.load_normal(i), v.c2w), True)
            for kind, (img, nearest) in tiles.items():
                left, top, right, bottom = layout.tile_box(row, col, kind)
                im = _fit(img, right - left, bottom - top, nearest)
                sheet.paste(
                    im,
                    (left + (right - left - im.width) // 2, top + (bottom - top - im.height) // 2),
                )
    return sheet, layout


def _png(img: Any) -> bytes:
    from PIL import Image

    if isinstance(img, np.ndarray):
        img = Image.fromarray(img)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def _labelled_strip(tiles: list[np.ndarray], labels: list[str]) -> Any:
    """Tiles side by side, each under its label."""
    from PIL import Image, ImageDraw, ImageFont

    h = max(t.shape[0] for t in tiles)
    w = sum(t.shape[1] for t in tiles) + PAD * (len(tiles) + 1)
    strip = Image.new("RGB", (w, h + LABEL_H + 2 * PAD), SHEET_BG)
    draw = ImageDraw.Draw(strip)
    font = ImageFont.load_default()
    x = PAD
    for t, label in zip(tiles, labels, strict=True):
        draw.text((x, PAD), label, fill=(235, 235, 235), font=font)
        strip.paste(Image.fromarray(t), (x, PAD + LABEL_H))
        x += t.shape[1] + PAD
    return strip


def write_preview(
    dataset_root: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    *,
    max_instances: int = 8,
    max_views: int = 6,
    tile: int | None = 96,
    turntable_views: int = 8,
    turntable_size: int = 128,
    occupancy: bool = True,
) -> list[Path]:
    """Write the preview PNGs (see the module docstring); returns their paths, contact sheet first.

    ``out_dir`` defaults to ``<dataset>/preview/``. Every picture is made before the first is
    written, so bad input (an empty mesh, a corrupt file) leaves no PNG behind; each PNG is
    written atomically. Output is deterministic: the same dataset gives the same bytes.
    """
    ds = Dataset(dataset_root)
    out = Path(out_dir) if out_dir is not None else ds.root / "preview"
    ids = pick_instances(ds, max_instances)
    pictures: dict[Path, bytes] = {}
    sheet, _ = contact_sheet(ds, ids, max_views=max_views, tile=tile)
    pictures[out / "contact_sheet.png"] = _png(sheet)
    for iid in ids:
        mesh = ds.instance(iid).load_mesh()
        strip = turntable(mesh.vertices, mesh.faces, n_views=turntable_views, size=turntable_size)
        pictures[out / f"turntable-{iid.replace('/', '-')}.png"] = _png(strip)
    if occupancy and ids:
        tiles = []
        for iid in ids:
            inst = ds.instance(iid)
            p, pc = inst.load_points(), inst.load_pointcloud()
            tiles.append(occupancy_slice(p.points, p.occupancies, pc.points, size=turntable_size))
        pictures[out / "occupancy.png"] = _png(_labelled_strip(tiles, ids))
    for path, data in pictures.items():
        atomic_write_bytes(path, data)
    return list(pictures)
