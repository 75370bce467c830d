"""Headless scene export: reconstruction bundles -> a fresh scene -> a .blend file and an overview
PNG showing the meshes, their ground truth and the camera frusta.

Every bundle is one object in its own frame with its source cameras around it, so importing
several puts them on top of each other. The ``row`` layout (the default) parents everything a
bundle created to one Empty per bundle (``"<collection> place"``) and moves that Empty along +X:
bundles stand side by side, and every camera keeps its exact pose relative to its mesh (the Empty
only adds a translation; camera data, hence K, is untouched). With ``ground_truth`` the bundle's
source mesh (``bundle.json`` ``source`` -> ``<dataset>/<instance>/mesh.ply``, placed with the
instance's loc/scale exactly as ``importers.import_dataset_instance`` places it) goes into a
collection ``"ground truth <instance>"`` under a child Empty one row above the reconstruction, in
another colour: columns are bundles, the bottom row is the reconstructions, the top row the ground
truth. ``stack`` leaves every bundle where its file puts it (the ground truth still goes above).

Camera rigs are ~4x wider than their object, so at a spacing that keeps the meshes large, the
rigs of neighbours would overlap (or, spaced by the rig, the meshes would be a few pixels wide).
Camera objects never show up in renders; what renders is one wireframe mesh of frusta per bundle
(``"<collection> frusta"``), and in the row layout that *drawing* is the rig shrunk about the
object's centre to ``RIG_RADIUS`` x the largest object's bounding radius: every view is there with
its exact orientation and K, only its distance to the object is scaled (by the object's
``ns_rig_scale``, also in its name, ``"... frusta (rig drawn at 0.47x)"``). So each object sits in
a ring of small frusta pointing at it, inside its own column. The Camera objects themselves are
exact (look through them in the .blend); the stack layout draws the frusta where they are.

The overview camera looks at the row from the front and slightly above and is placed as close as
the framed geometry allows; Workbench renders solid shading with object colours and cavity.

Command line (documented in docs/ADDON.md), with a Python that has the ``bpy`` module::

    .venv/bin/python blender_addon/cli.py export-scene BUNDLE [BUNDLE ...] \\
        --blend out/scene.blend --png out/scene.png [--layout row|stack] [--no-ground-truth] \\
        [--zip build/neural_scenes-0.1.0-linux_x64.zip]

or, in a script that already installed/enabled the extension::

    from bl_ext.user_default.neural_scenes.blender_addon import scene_export
    scene_export.export_scene(["out/bundle"], blend_path="out/scene.blend", png_path="out/scene.png")
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from ..datagen import conventions as cv
from ..datagen.blender.camera import set_camera_K_c2w
from ..datagen.bundle import read_bundle
from ..datagen.dataset import DatasetError
from . import formats, frusta
from .formats import InputError, SceneSpec
from .importers import ImportOptions, ImportResult, import_scene_spec
from .transaction import all_or_nothing

ENGINES = {"WORKBENCH": "BLENDER_WORKBENCH", "CYCLES": "CYCLES"}
LAYOUTS = ("row", "stack")
MESH_COLOR = (0.30, 0.56, 0.95, 1.0)  # reconstructions: blue
GT_COLOR = (0.80, 0.78, 0.74, 1.0)  # ground truth: warm grey
FRUSTUM_COLOR = (1.0, 0.45, 0.05, 1.0)
LABEL_COLOR = (0.85, 0.85, 0.85, 1.0)
BACKGROUND = (0.02, 0.02, 0.025)  # linear; dark, so the meshes and orange frusta stand out
#: Frustum edges at least this many pixels thick in the overview picture.
MIN_EDGE_PX = 1.5
#: Row layout: column pitch = this x the widest object (X), at least the drawn rigs' width;
#: row pitch = this x the tallest object (Z), at least enough to clear the rig and a label.
COLUMN_SPACING = 1.6
ROW_SPACING = 1.7
#: Row layout: each drawn rig is shrunk to this x the largest object's bounding radius (see the top).
RIG_RADIUS = 1.15
#: Row layout overview: from the front (-Y), about 21 degrees above (rows stay level in the picture).
ROW_VIEW = (0.0, -1.0, 0.38)
STACK_VIEW = (1.0, -1.2, 0.8)
FOV_DEG = 50.0
ROW_FOV_DEG = 35.0  # from farther away: less perspective, the rows stay level


def overview_c2w(
    bounds: np.ndarray, fov_deg: float, aspect: float
) -> tuple[np.ndarray, float, float]:
    """An OpenCV c2w looking at the bounds' centre from above/aside, far enough that the bounding
    sphere fits the narrower field of view. Returns (c2w, distance, radius)."""
    lo, hi = np.asarray(bounds, dtype=np.float64)
    centre = (lo + hi) / 2
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
    fov_x = np.deg2rad(fov_deg)
    fov_min = min(fov_x, 2 * np.arctan(np.tan(fov_x / 2) / aspect))
    dist = 1.1 * radius / np.sin(fov_min / 2)
    direction = np.asarray(STACK_VIEW, dtype=np.float64)
    direction /= np.linalg.norm(direction)
    return cv.look_at(centre + dist * direction, centre, up=(0.0, 0.0, 1.0)), dist, radius


def fit_view(
    points: np.ndarray,
    direction: Sequence[float],
    fov_deg: float,
    aspect: float,
    margin: float = 1.06,
) -> tuple[np.ndarray, float, tuple[float, float]]:
    """The closest OpenCV c2w looking along ``-direction`` whose view holds every point, with the
    points' image centred (the camera slides sideways rather than turning). Horizontal field of
    view ``fov_deg``, width/height ``aspect``; ``margin`` > 1 leaves a border. Returns
    (c2w, depth of the points' centre, (depth of the nearest point, of the farthest))."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(direction, dtype=np.float64)
    d /= np.linalg.norm(d)
    lo, hi = p.min(axis=0), p.max(axis=0)
    centre = (lo + hi) / 2
    R = cv.look_at(centre + d, centre, up=(0.0, 0.0, 1.0))[:3, :3]  # columns: right, down, forward
    q = (p - centre) @ R  # (a, b, c): right, down, forward of the centre
    tx = math.tan(math.radians(fov_deg) / 2) / margin
    ty = tx / aspect

    def span(dist: float) -> tuple[float, float, float, float]:
        z = q[:, 2] + dist
        return (
            float(np.max(q[:, 0] - tx * z)),
            float(np.min(q[:, 0] + tx * z)),
            float(np.max(q[:, 1] - ty * z)),
            float(np.min(q[:, 1] + ty * z)),
        )

    def fits(dist: float) -> bool:
        x0, x1, y0, y1 = span(dist)
        return x0 <= x1 and y0 <= y1

    near = max(float(-q[:, 2].min()), 0.0) + 1e-3  # the camera stays in front of every point
    far = max(2 * near, 1.0)
    while not fits(far):
        far *= 2
    for _ in range(60):
        mid = (near + far) / 2
        near, far = (near, mid) if fits(mid) else (mid, far)
    dist = far
    x0, x1, y0, y1 = span(dist)
    shift = np.array([(x0 + x1) / 2, (y0 + y1) / 2, -dist])
    c2w = np.eye(4)
    c2w[:3, :3] = R
    c2w[:3, 3] = centre + R @ shift
    depth = q[:, 2] + dist
    return c2w, dist, (float(depth.min()), float(depth.max()))


def _configure_render(scene: Any, engine: str, samples: int, png: Path) -> None:
    r = scene.render
    r.engine = ENGINES[engine]
    if engine == "CYCLES":
        scene.cycles.samples = samples
        scene.cycles.device = "CPU"
        scene.cycles.use_denoising = False
    else:
        shading = scene.display.shading
        shading.light = "STUDIO"
        shading.color_type = "OBJECT"  # per-object colours: reconstruction, ground truth, frusta
        shading.show_cavity = True  # ridges and creases read at a glance
        shading.cavity_type = "SCREEN"
        shading.curvature_ridge_factor = 1.0
        shading.curvature_valley_factor = 1.0
    try:  # object colours as given (Filmic/AgX wash out the blue/grey/orange distinction)
        scene.view_settings.view_transform = "Standard"
    except TypeError:
        pass
    img = r.image_settings
    if hasattr(img, "media_type"):
        img.media_type = "IMAGE"
    img.file_format = "PNG"
    img.color_mode = "RGBA"
    r.film_transparent = False
    r.filepath = str(png)


def _add_lighting(scene: Any, collection: Any) -> None:
    """A sun for Cycles and a dark world (the background of both engines)."""
    sun_data = bpy.data.lights.new("ns overview sun", "SUN")
    sun_data.energy = 3.0
    sun = bpy.data.objects.new("ns overview sun", sun_data)
    sun.rotation_euler = (0.6, 0.2, 0.8)
    collection.objects.link(sun)
    if scene.world is None:
        scene.world = bpy.data.worlds.new("ns overview world")
    scene.world.color = BACKGROUND  # Workbench's film background
    if scene.world.node_tree is not None:
        bg = next((n for n in scene.world.node_tree.nodes if n.type == "BACKGROUND"), None)
        if bg is not None:
            bg.inputs["Color"].default_value = (*BACKGROUND, 1.0)


# ----------------------------------------------------------------------------------------------
# Reading (everything is read and checked before the scene is touched)


@dataclasses.dataclass
class _Source:
    """One bundle as read: its spec, the label parts and its ground-truth spec (if found)."""

    path: Path
    spec: SceneSpec
    method: str
    instance: str
    gt: SceneSpec | None = None
    warnings: list[str] = dataclasses.field(default_factory=list)


def ground_truth_root(bundle_root: Path, source: dict[str, Any]) -> Path | None:
    """``<dataset>/<instance>`` of a bundle's ``source`` (a relative dataset path is tried from the
    working directory, then from the bundle's folder); None when ``source`` does not name one."""
    dataset, instance = source.get("dataset"), source.get("instance")
    if not (isinstance(dataset, str) and dataset and isinstance(instance, str) and instance):
        return None
    root = Path(dataset) / instance
    if not root.is_absolute() and not root.is_dir() and (bundle_root / root).is_dir():
        root = bundle_root / root
    return root


def read_ground_truth_spec(
    bundle_root: Path, source: dict[str, Any]
) -> tuple[SceneSpec | None, str | None]:
    """The source instance's mesh, placed with its loc/scale (``formats.read_instance_spec``, the
    dataset-instance importer's reader), without its cameras (the bundle brings those). Returns
    (spec, None) or (None, why it is skipped)."""
    root = ground_truth_root(bundle_root, source)
    where = bundle_root / "bundle.json"
    if root is None:
        return None, f"{where}: no source dataset/instance recorded, no ground truth shown"
    if not (root / "mesh.ply").is_file():
        return (
            None,
            f"{root / 'mesh.ply'}: ground truth not found (dataset moved or deleted?), not shown",
        )
    try:
        spec = formats.read_instance_spec(root)
    except (DatasetError, OSError) as e:
        return None, f"ground truth skipped: {e}"
    if not spec.meshes:
        return None, f"{root / 'mesh.ply'}: the ground-truth mesh is empty, not shown"
    spec.views, spec.groups = [], {}
    spec.name = f"ground truth {source['instance']}"
    return spec, None


def _read_sources(
    bundles: Sequence[str | os.PathLike[str]], options: ImportOptions, ground_truth: bool
) -> list[_Source]:
    out = []
    for b in bundles:
        spec = formats.read_bundle_spec(
            b, want_images=options.want_images, textured=options.textured
        )
        bundle = read_bundle(b)
        src = bundle.source or {}
        instance = src.get("instance") if isinstance(src.get("instance"), str) else bundle.root.name
        s = _Source(path=bundle.root, spec=spec, method=str(bundle.method), instance=str(instance))
        if ground_truth:
            s.gt, why = read_ground_truth_spec(bundle.root, src)
            if why:
                s.warnings.append(why)
        out.append(s)
    return out


# ----------------------------------------------------------------------------------------------
# Building


@dataclasses.dataclass
class _Placed:
    source: _Source
    result: ImportResult
    gt: ImportResult | None = None
    bounds: np.ndarray | None = None  # world bounds of mesh + ground truth before moving
    place: Any = None  # the bundle's Empty
    gt_place: Any = None  # the ground truth's Empty (a child of ``place``)
    frusta: Any = None
    labels: list[Any] = dataclasses.field(default_factory=list)
    offset: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    gt_offset: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))


def _camera_views(cams: Sequence[Any]) -> list[tuple[np.ndarray, np.ndarray, int, int]]:
    """(K, c2w, W, H) of imported cameras, from the exact K they were built from (``ns_K``)."""
    out = []
    for c in cams:
        K = np.asarray(c["ns_K"], dtype=np.float64).reshape(3, 3)
        out.append(
            (
                K,
                cv.matrix_world_to_c2w(np.array(c.matrix_world)),
                int(c["ns_width"]),
                int(c["ns_height"]),
            )
        )
    return out


def _fallback_bounds(result: ImportResult) -> np.ndarray:
    """An object-sized box at the rig's centre, for a bundle with no mesh to measure."""
    c = np.array([np.array(o.matrix_world)[:3, 3] for o in result.cameras]).reshape(-1, 3)
    centre = c.mean(axis=0) if len(c) else np.zeros(3)
    r = 0.3 * float(np.median(np.linalg.norm(c - centre, axis=1))) if len(c) >= 2 else 0.5
    r = r if r > 0 else 0.5
    return np.stack([centre - r, centre + r])


def _rig_scale(p: _Placed, views: Sequence[Any], radius: float) -> float:
    """Row layout: the factor that brings the drawn rig's farthest camera to ``radius`` from the
    object's centre (1 when the rig is already that close)."""
    centre = (p.bounds[0] + p.bounds[1]) / 2
    d = max((float(np.linalg.norm(v[1][:3, 3] - centre)) for v in views), default=0.0)
    return min(1.0, radius / d) if d > 0 else 1.0


def _scaled_rig(views: Sequence[Any], centre: np.ndarray, s: float) -> list[Any]:
    """The views with their centres pulled towards ``centre`` by ``s`` (orientation, K kept)."""
    out = []
    for K, c2w, W, H in views:
        m = np.array(c2w, dtype=np.float64)
        m[:3, 3] = centre + s * (m[:3, 3] - centre)
        out.append((K, m, W, H))
    return out


def _add_frusta(p: _Placed, views: list[Any], size: float, scale: float) -> None:
    """The renderable wireframe of the bundle's frusta (``views`` already scaled by ``scale``)."""
    if not views:
        return
    depths = [frusta.frame_depth(size, K, W) for K, _, W, _ in views]
    coll = p.result.collection
    name = f"{coll.name} frusta" + ("" if scale == 1.0 else f" (rig drawn at {scale:.2f}x)")
    p.frusta = frusta.create_frusta_object(name, views, depths, coll, 0.04 * size, FRUSTUM_COLOR)
    p.frusta.color = FRUSTUM_COLOR
    p.frusta["ns_rig_scale"] = float(scale)


def _add_label(
    name: str, text: str, collection: Any, location: np.ndarray, size: float, max_width: float
) -> Any:
    """An upright Text object facing -Y, centred at ``location`` (top edge), at most ``max_width``."""
    curve = bpy.data.curves.new(name, "FONT")
    curve.body = text
    curve.size = size
    curve.align_x = "CENTER"
    curve.align_y = "TOP"
    obj = bpy.data.objects.new(name, curve)
    collection.objects.link(obj)
    obj.location = tuple(float(x) for x in location)
    obj.rotation_euler = (math.pi / 2, 0.0, 0.0)
    obj.color = LABEL_COLOR
    bpy.context.view_layer.update()
    width = float(obj.dimensions.x)
    if width > max_width > 0:
        curve.size = size * max_width / width
    return obj


def _tint(obj: Any, material: str, color: tuple[float, float, float, float]) -> None:
    """Object colour (what Workbench shows) and, for a mesh without materials (an untextured
    one), a plain material of that colour so that Cycles tells the rows apart too."""
    obj.color = color
    if obj.type != "MESH" or len(obj.data.materials):
        return
    mat = bpy.data.materials.get(material)
    if mat is None:
        mat = bpy.data.materials.new(material)
        mat.diffuse_color = color
        if mat.node_tree is None:  # 4.x: node trees are opt-in (5.0 always has one)
            mat.use_nodes = True
        bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = color
    obj.data.materials.append(mat)


def _place_under(obj: Any, parent: Any) -> None:
    """Parent keeping the world matrix while ``parent`` is at the identity (as it is here)."""
    obj.parent = parent
    obj.matrix_parent_inverse = Matrix.Identity(4)


def _top_level(objs: Sequence[Any]) -> list[Any]:
    return [o for o in objs if o.parent is None]


def _build(
    sources: list[_Source], context: Any, options: ImportOptions, layout: str
) -> list[_Placed]:
    gt_options = dataclasses.replace(options, renderable_frusta=False, set_resolution=False)
    placed = []
    for s in sources:
        p = _Placed(source=s, result=import_scene_spec(context, s.spec, options))
        if s.gt is not None:
            try:  # the ground truth is an extra: a mesh Blender cannot read skips it
                p.gt = import_scene_spec(context, s.gt, gt_options)
            except InputError as e:  # (that import rolled itself back)
                s.warnings.append(f"ground truth skipped: {e}")
        placed.append(p)
    context.view_layer.update()
    for p in placed:
        for obj in p.result.meshes:
            _tint(obj, "ns reconstruction", MESH_COLOR)
        for obj in p.gt.meshes if p.gt else []:
            _tint(obj, "ns ground truth", GT_COLOR)
        b = frusta.object_world_bounds(p.result.meshes + (p.gt.meshes if p.gt else []))
        p.bounds = b if b is not None else _fallback_bounds(p.result)

    row = layout == "row"
    extent = np.maximum(np.max([p.bounds[1] - p.bounds[0] for p in placed], axis=0), 1e-3)
    # The drawn rigs: exact in the stack layout; in the row layout shrunk about each object's
    # centre so that they fit its column (the camera objects themselves stay exact).
    rigs, reach, below = [], 0.0, -0.5 * float(extent[2])
    radius = RIG_RADIUS * max(
        0.5 * float(np.linalg.norm(p.bounds[1] - p.bounds[0])) for p in placed
    )
    for p in placed:
        views = _camera_views(p.result.cameras)
        s = _rig_scale(p, views, radius) if row else 1.0
        centre = (p.bounds[0] + p.bounds[1]) / 2
        views = _scaled_rig(views, centre, s)
        size = p.result.display_size
        if row and views:  # sized for the drawn rig and the whole column (mesh and ground truth)
            size = frusta.frustum_display_size(
                np.array([v[1][:3, 3] for v in views]), p.bounds, 0.8
            )
        rigs.append((views, size, s))
        for v in views:
            rel = v[1][:3, 3] - centre
            reach = max(reach, float(np.linalg.norm(rel)) + 0.5 * size)
            below = min(below, float(rel[2]) - 0.5 * size)
    pitch_x = max(COLUMN_SPACING * max(float(extent[0]), 0.5 * float(extent[1])), 2.0 * reach)
    label_size = 0.08 * pitch_x
    gap = 0.3 * label_size
    pitch_z = max(
        ROW_SPACING * float(extent[2]), reach + 0.5 * float(extent[2]) + 1.5 * label_size + 2 * gap
    )
    front = -0.5 * float(extent[1])
    for i, p in enumerate(placed):
        lo, hi = p.bounds
        centre = (lo + hi) / 2
        coll = p.result.collection
        _add_frusta(p, *rigs[i])
        if row:
            p.offset = np.array([i * pitch_x, 0.0, 0.0]) - centre
            text = f"{p.source.method} {p.source.instance}" + (
                "" if p.result.meshes else " (empty)"
            )
            at = centre + np.array([0.0, front, below - gap])
            p.labels.append(
                _add_label(f"{coll.name} label", text, coll, at, label_size, 0.95 * pitch_x)
            )
        # everything the bundle created moves as one: top-level objects under one Empty
        movers = _top_level(p.result.objects + ([p.frusta] if p.frusta else []) + p.labels)
        p.place = bpy.data.objects.new(f"{coll.name} place", None)
        p.place.empty_display_type = "PLAIN_AXES"
        p.place.empty_display_size = 0.2 * pitch_x
        coll.objects.link(p.place)
        for obj in movers:
            _place_under(obj, p.place)
        if p.gt is not None:
            gcoll = p.gt.collection
            p.gt_place = bpy.data.objects.new(f"{gcoll.name} place", None)
            p.gt_place.empty_display_size = 0.2 * pitch_x
            gcoll.objects.link(p.gt_place)
            gt_objs = list(p.gt.objects)
            if row:
                at = centre + np.array([0.0, front, -0.5 * float(extent[2]) - gap])
                label = _add_label(
                    f"{gcoll.name} label",
                    "ground truth",
                    gcoll,
                    at,
                    0.8 * label_size,
                    0.95 * pitch_x,
                )
                gt_objs.append(label)
                p.labels.append(label)
            for obj in _top_level(gt_objs):
                _place_under(obj, p.gt_place)
            _place_under(p.gt_place, p.place)
            p.gt_offset = np.array([0.0, 0.0, pitch_z])
            p.gt_place.location = tuple(p.gt_offset)
        p.place.location = tuple(float(x) for x in p.offset)
    context.view_layer.update()
    return placed


def _framed_points(placed: list[_Placed], layout: str) -> np.ndarray:
    """What the overview must show: meshes and labels (bounding boxes), the drawn frusta
    (vertices) and, in the stack layout, every camera centre."""
    pts = []
    for p in placed:
        solid = p.result.meshes + (p.gt.meshes if p.gt else []) + p.labels
        for obj in solid:
            M = np.array(obj.matrix_world)
            bb = np.array([tuple(c) for c in obj.bound_box], dtype=np.float64)
            pts.append(bb @ M[:3, :3].T + M[:3, 3])
        if p.frusta is not None:
            M = np.array(p.frusta.matrix_world)
            v = np.array([tuple(x.co) for x in p.frusta.data.vertices], dtype=np.float64).reshape(
                -1, 3
            )
            pts.append(v @ M[:3, :3].T + M[:3, 3])
        if layout == "stack" or not pts:
            pts.append(
                np.array([np.array(c.matrix_world)[:3, 3] for c in p.result.cameras]).reshape(-1, 3)
            )
    return np.vstack(pts) if pts else np.zeros((0, 3))


def export_scene(
    bundles: Sequence[str | os.PathLike[str]],
    *,
    blend_path: str | os.PathLike[str] | None = None,
    png_path: str | os.PathLike[str] | None = None,
    engine: str = "WORKBENCH",
    resolution: tuple[int, int] = (960, 540),
    samples: int = 8,
    options: ImportOptions | None = None,
    fresh: bool = True,
    layout: str = "row",
    ground_truth: bool = True,
) -> dict[str, Any]:
    """Import ``bundles`` (each: mesh + source cameras) into a fresh scene; save ``blend_path``
    and render ``png_path`` (either may be None). Returns a summary dict.

    ``layout`` "row" puts the bundles side by side along +X (in the given order), "stack" leaves
    them where their files put them. ``ground_truth`` also shows each bundle's source mesh one
    row above it (skipped with a warning in the summary when the dataset is not there).

    Every bundle is read and checked before anything changes, and the scene is built all or
    nothing, so bad input raises and leaves the file as it was. ``fresh`` empties the file first
    (``wm.read_homefile(use_empty=True)``, which keeps add-ons enabled). The saved .blend keeps the
    resolution of the imported views, so looking through an imported camera shows exactly its
    view; the PNG is rendered at ``resolution``.
    """
    if not bundles:
        raise ValueError("give at least one bundle")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {sorted(ENGINES)}, got {engine!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    W, H = (int(x) for x in resolution)
    options = dataclasses.replace(
        options or ImportOptions(), renderable_frusta=False
    )  # frusta: built here
    options.validate()
    sources = _read_sources(bundles, options, ground_truth)
    if fresh:
        bpy.ops.wm.read_homefile(use_empty=True)
    context = bpy.context
    scene = context.scene
    with all_or_nothing(context):
        placed = _build(sources, context, options, layout)
        view_res = (
            scene.render.resolution_x,
            scene.render.resolution_y,
            scene.render.pixel_aspect_x,
            scene.render.pixel_aspect_y,
        )
        points = _framed_points(placed, layout)
        if len(points) == 0:
            raise ValueError("nothing was imported to look at")

        overview = bpy.data.collections.new("ns overview")
        scene.collection.children.link(overview)
        cam = bpy.data.objects.new("ns overview camera", bpy.data.cameras.new("ns overview camera"))
        overview.objects.link(cam)
        if layout == "row":
            c2w, dist, (near, far) = fit_view(points, ROW_VIEW, ROW_FOV_DEG, W / H)
            clip = (max(1e-3, 0.5 * near), 2.0 * far)
        else:
            c2w, dist, radius = overview_c2w(frusta.bounds_of(points), FOV_DEG, W / H)
            clip = (max(1e-3, (dist - 2 * radius) * 0.5), dist + 4 * radius)
        K = cv.K_from_fov(ROW_FOV_DEG if layout == "row" else FOV_DEG, W, H)
        set_camera_K_c2w(cam, scene, K, c2w, W, H)
        # Thin frustum edges vanish in a small picture: thicken them to a pixel or two at the centre.
        min_thickness = MIN_EDGE_PX * dist / K[0, 0]
        for p in placed:
            for mod in p.frusta.modifiers if p.frusta else []:
                if mod.type == "WIREFRAME":
                    mod.thickness = max(mod.thickness, min_thickness)
        cam.data.clip_start, cam.data.clip_end = clip
        scene.camera = cam
        _add_lighting(scene, overview)

    warnings = [w for s in sources for w in s.spec.warnings + s.warnings]
    summary: dict[str, Any] = {
        "bundles": [str(b) for b in bundles],
        "layout": layout,
        "collections": [p.result.collection.name for p in placed],
        "cameras": sum(len(p.result.cameras) for p in placed),
        "meshes": sum(len(p.result.meshes) for p in placed),
        "ground_truth": [p.gt.collection.name for p in placed if p.gt is not None],
        "offsets": [[round(float(x), 6) for x in p.offset] for p in placed],
        "warnings": warnings,
    }
    if png_path is not None:
        png = Path(png_path).resolve()
        png.parent.mkdir(parents=True, exist_ok=True)
        _configure_render(scene, engine, samples, png)
        bpy.ops.render.render(write_still=True)
        if not png.is_file():
            raise RuntimeError(f"{png}: Blender did not write the picture")
        summary["png"] = str(png)
    if blend_path is not None:
        r = scene.render
        r.resolution_x, r.resolution_y, r.pixel_aspect_x, r.pixel_aspect_y = view_res
        blend = Path(blend_path).resolve()
        blend.parent.mkdir(parents=True, exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=str(blend), check_existing=False)
        summary["blend"] = str(blend)
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="export-scene", description=__doc__.split("\n\n")[0])
    p.add_argument("bundles", nargs="+", help="bundle folders (or their bundle.json)")
    p.add_argument("--blend", help="write the scene to this .blend file")
    p.add_argument("--png", help="render an overview picture to this PNG")
    p.add_argument("--engine", choices=sorted(ENGINES), default="WORKBENCH")
    p.add_argument("--resolution", default="960x540", help="WxH of the picture")
    p.add_argument("--samples", type=int, default=8, help="Cycles samples")
    p.add_argument("--up-axis", choices=("Z", "Y"), default="Z")
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument(
        "--layout",
        choices=LAYOUTS,
        default="row",
        help="row: bundles side by side along +X (default); stack: where their files put them",
    )
    p.add_argument(
        "--ground-truth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="show each bundle's source mesh one row above it (default on; skipped with a warning "
        "when the dataset is missing)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        W, H = (int(x) for x in args.resolution.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--resolution must be WxH, got {args.resolution!r}") from None
    summary = export_scene(
        args.bundles,
        blend_path=args.blend,
        png_path=args.png,
        engine=args.engine,
        resolution=(W, H),
        samples=args.samples,
        options=ImportOptions(up_axis=args.up_axis, scale=args.scale),
        layout=args.layout,
        ground_truth=args.ground_truth,
    )
    for w in summary["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(json.dumps(summary, indent=2))
    return 0
