"""Render the user's selected objects into a dataset instance, in this Blender, one view per step.

Why in-process and not ``python -m datagen render``: datagen renders its own procedural classes;
the user's objects (with their materials, modifiers and lights) exist only in this Blender file.
Exporting them for a child would lose the materials, so the current scene renders them itself,
one view per timer tick (the UI stays usable between views; cancel takes effect at the next tick).

What is written (``docs/DATASET_FORMAT.md``), through datagen's one instance writer
(:class:`datagen.writers.InstanceWriter`, numpy only, the renderer's too):
``<out>/<class>/<instance>/``: ``mesh.ply`` (the selection's evaluated, triangulated meshes in the
canonical frame of :func:`datagen.conventions.canonical_frame`: bounding box centred at 0, longest
side 1), ``pointcloud.npz`` (datagen's area-weighted surface samples,
:func:`datagen.surface.sample_surface`, with face normals, ``loc``/``scale`` mapping back to the
world), ``cameras.json`` (world frame), ``rgb/*.png`` (Cycles, transparent film, Standard view
transform = sRGB; Blender's PNG writer, checked to be 8-bit RGBA of the view's size),
``depth/*.exr`` and ``normal/*.exr`` (ray cast against the same triangles at pixel centres: exact
planar depth, no anti-aliased silhouettes), ``params.json``; and ``<out>/manifest.json`` (created,
or updated when the folder already holds a dataset, under the dataset's manifest lock). No
``points.npz``: occupancy needs a watertight mesh, which user meshes rarely are.

The instance folder is built under a ``.tmp-`` name and renamed when complete
(:func:`datagen.writers.new_instance`), so a cancelled or failed run leaves nothing half-written;
the scene's settings are restored either way. An existing folder at the instance's place is
replaced only when it is a dataset instance (``datagen.dataset.is_instance_dir``) or empty:
checked before the first view renders and again just before the swap, so a user's folder of the
same name is never swapped away.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import bpy
import numpy as np

from ..datagen import conventions as cv
from ..datagen import dataset as ds
from ..datagen.blender.camera import set_camera_K_c2w
from ..datagen.surface import face_areas, flat_extent, sample_surface
from ..datagen.writers import InstanceWriter, add_to_manifest, new_instance, point_cloud_instance
from .formats import InputError
from .jobs import Progress

SAMPLERS = ("sphere", "hemisphere", "random")
RENDERABLE = (
    "MESH",
    "CURVE",
    "SURFACE",
    "META",
    "FONT",
    "CURVES",
    "POINTCLOUD",
    "VOLUME",
    "GPENCIL",
    "GREASEPENCIL",
)


@dataclass
class SelectionRenderSettings:
    views: int = 24
    resolution: int = 128
    samples: int = 16
    seed: int = 0
    fov: float = 40.0  # horizontal field of view, degrees
    sampler: str = "sphere"
    distance: float = 1.2  # camera distance, in multiples of the distance that just fits the object
    n_surface: int = 100_000  # pointcloud.npz samples
    depth_normals: bool = True

    def validate(self) -> None:
        if self.views < 0 or self.resolution < 8 or self.samples < 1:
            raise ValueError("views >= 0, resolution >= 8 and samples >= 1 are required")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if not 1.0 <= self.fov < 170.0 or self.distance <= 0:
            raise ValueError("fov must be in [1, 170) degrees and distance > 0")


# ----------------------------------------------------------------------------------------------
# bpy-free pieces


def view_directions(n: int, sampler: str, seed: int) -> np.ndarray:
    """(n, 3) unit vectors from the object centre to the cameras.

    sphere / hemisphere: a Fibonacci lattice (even coverage, deterministic; never exactly at the
    poles, where look_at with +Z up is undefined); random: uniform on the sphere from ``seed``.
    """
    if n == 0:
        return np.zeros((0, 3))
    if sampler == "random":
        rng = np.random.default_rng(seed)
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d[:, 2] = np.clip(d[:, 2], -0.995, 0.995)
        return d / np.linalg.norm(d, axis=1, keepdims=True)
    i = np.arange(n) + 0.5
    z = 1.0 - i / n if sampler == "hemisphere" else 1.0 - 2.0 * i / n
    z = np.clip(z, -0.995, 0.995)
    phi = i * np.pi * (3.0 - np.sqrt(5.0)) + (seed % 360) * np.pi / 180.0
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def sample_views(bounds: np.ndarray, s: SelectionRenderSettings) -> list[ds.View]:
    """Cameras looking at the bounding box centre from a distance at which the bounding sphere
    fits the field of view (times ``s.distance``)."""
    lo, hi = np.asarray(bounds, dtype=np.float64)
    centre = (lo + hi) / 2
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    dist = s.distance * radius / np.sin(np.deg2rad(s.fov) / 2)
    K = cv.K_from_fov(s.fov, s.resolution, s.resolution)
    views = []
    for i, d in enumerate(view_directions(s.views, s.sampler, s.seed)):
        c2w = cv.look_at(centre + dist * d, centre, up=(0.0, 0.0, 1.0))
        views.append(
            InstanceWriter.view(i, K, c2w, s.resolution, s.resolution, max(dist - radius, 1e-4), dist + radius,
                                depth=s.depth_normals, normal=s.depth_normals)
        )  # fmt: skip
    return views


def safe_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._")
    return s or "selection"


# ----------------------------------------------------------------------------------------------
# Blender pieces


def _evaluated_meshes(objects: list[Any], depsgraph: Any) -> Iterator[tuple[Any, np.ndarray]]:
    """(evaluated mesh, 4x4 matrix_world) of each object that has one (modifiers applied),
    its temporary mesh cleared when the caller moves on."""
    for obj in objects:
        ev = obj.evaluated_get(depsgraph)
        try:
            mesh = ev.to_mesh()
        except RuntimeError:
            continue
        if mesh is None:
            continue
        try:
            yield mesh, np.array(ev.matrix_world)
        finally:
            ev.to_mesh_clear()


def _world_vertices(mesh: Any, M: np.ndarray) -> np.ndarray:
    v = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", v)
    return v.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]


def selection_triangles(objects: list[Any], depsgraph: Any) -> tuple[np.ndarray, np.ndarray]:
    """World-frame vertices and triangles of the objects' evaluated meshes (modifiers applied)."""
    all_v, all_f, base = [], [], 0
    for mesh, M in _evaluated_meshes(objects, depsgraph):
        mesh.calc_loop_triangles()
        nv, nt = len(mesh.vertices), len(mesh.loop_triangles)
        if nv == 0 or nt == 0:
            continue
        t = np.empty(nt * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", t)
        all_v.append(_world_vertices(mesh, M))
        all_f.append(t.reshape(-1, 3) + base)
        base += nv
    if not all_v:
        return np.zeros((0, 3)), np.zeros((0, 3), int)
    return np.vstack(all_v), np.vstack(all_f)


#: Point-domain vector attributes taken as a vertex cloud's normals (PLY importers and
#: geometry nodes name them so); Blender's own vertex normals are meaningless without faces.
NORMAL_ATTRIBUTES = ("normal", "normals", "Normal", "N")


def selection_vertices(objects: list[Any], depsgraph: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """World-frame vertices (N, 3) of the objects' evaluated meshes, and their normals (N, 3)
    when every object has a normal attribute (:data:`NORMAL_ATTRIBUTES`), else None: the point
    cloud of a selection without faces (a scan, an imported .ply of points)."""
    all_v: list[np.ndarray] = []
    all_n: list[np.ndarray | None] = []
    for mesh, M in _evaluated_meshes(objects, depsgraph):
        nv = len(mesh.vertices)
        if nv == 0:
            continue
        all_v.append(_world_vertices(mesh, M))
        attr = next(
            (
                a
                for a in mesh.attributes
                if a.name in NORMAL_ATTRIBUTES
                and a.domain == "POINT"
                and a.data_type == "FLOAT_VECTOR"
            ),
            None,
        )
        if attr is None:
            all_n.append(None)
        else:
            n = np.empty(nv * 3, dtype=np.float64)
            attr.data.foreach_get("vector", n)
            # Normals transform with the inverse transpose (non-uniform scale).
            all_n.append(n.reshape(-1, 3) @ np.linalg.inv(M[:3, :3]))
    if not all_v:
        return np.zeros((0, 3)), None
    normals = None if any(n is None for n in all_n) else np.vstack(all_n)  # type: ignore[arg-type]
    return np.vstack(all_v), normals


def raycast_depth_normals(bvh: Any, view: ds.View) -> tuple[np.ndarray, np.ndarray]:
    """Planar depth and world normals at the pixel centres, 0 where the ray misses."""
    from mathutils import Vector

    H, W = view.height, view.width
    rays = cv.camera_rays(view.K, W, H).reshape(-1, 3)
    R, t = view.c2w[:3, :3], view.c2w[:3, 3]
    dirs = rays @ R.T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = Vector(t.tolist())
    depth = np.zeros(H * W, dtype=np.float32)
    normal = np.zeros((H * W, 3), dtype=np.float32)
    axis = R[:, 2]
    for i, d in enumerate(dirs):
        loc, nrm, _, _ = bvh.ray_cast(origin, Vector(d.tolist()))
        if loc is not None:
            depth[i] = float(np.dot(np.asarray(loc) - t, axis))
            normal[i] = tuple(nrm)
    return depth.reshape(H, W), normal.reshape(H, W, 3)


class _Saved:
    """Remembers attribute values to put them back in reverse order."""

    def __init__(self) -> None:
        self._items: list[tuple[Any, str, Any]] = []

    def set(self, owner: Any, attr: str, value: Any) -> None:
        self._items.append((owner, attr, getattr(owner, attr)))
        setattr(owner, attr, value)

    def restore(self) -> None:
        for owner, attr, value in reversed(self._items):
            with contextlib.suppress(ReferenceError, AttributeError, TypeError, ValueError):
                setattr(owner, attr, value)
        self._items.clear()


def _configure_render(saved: _Saved, scene: Any, samples: int) -> None:
    r = scene.render
    saved.set(r, "engine", "CYCLES")
    saved.set(scene.cycles, "samples", samples)
    saved.set(scene.cycles, "use_denoising", False)
    saved.set(scene.cycles, "device", "CPU")
    saved.set(r, "film_transparent", True)
    saved.set(r, "use_persistent_data", True)  # ~1.65x faster over many views (ARCHITECTURE.md)
    img = r.image_settings
    if hasattr(img, "media_type"):  # 5.0 picks the media type before the format
        saved.set(img, "media_type", "IMAGE")
    saved.set(img, "file_format", "PNG")
    saved.set(img, "color_mode", "RGBA")
    saved.set(img, "color_depth", "8")
    saved.set(scene.view_settings, "view_transform", "Standard")  # plain sRGB, as the format says
    saved.set(scene.view_settings, "look", "None")
    saved.set(scene.view_settings, "exposure", 0.0)
    saved.set(scene.view_settings, "gamma", 1.0)
    for key in (
        "resolution_x",
        "resolution_y",
        "resolution_percentage",
        "pixel_aspect_x",
        "pixel_aspect_y",
        "filepath",
    ):
        saved.set(r, key, getattr(r, key))


def validate_selection(context: Any) -> list[Any]:
    objs = [o for o in context.selected_objects if o.type in RENDERABLE]
    if not objs:
        raise InputError(
            Path(bpy.data.filepath or "<scene>"), "select at least one mesh-like object to render"
        )
    return objs


def _update_manifest(
    out: Path, instance_id: str, record: dict[str, Any], settings: dict[str, Any], seed: int
) -> None:
    """Add the instance's record to ``out/manifest.json`` under the manifest lock
    (:func:`datagen.writers.add_to_manifest`)."""
    add_to_manifest(
        out,
        instance_id,
        record,
        seed=seed,
        settings=settings,
        source="blender selection (neural_scenes add-on)",
        blender_version=bpy.app.version_string,
    )


def render_selection_steps(
    context: Any,
    out: str | Path,
    settings: SelectionRenderSettings,
    class_name: str = "selection",
    instance_name: str | None = None,
) -> Iterator[Progress]:
    """Validate now (bad settings, empty selection raise here), then return a generator that
    does one unit of work per ``next()``: the mesh files, each rendered view, the finalisation.

    Closing the generator early (cancel) restores the scene and removes the partial output.
    """
    settings.validate()
    scene = context.scene
    objects = validate_selection(context)
    out = Path(out)
    if not str(out) or str(out) == ".":
        raise InputError(out, "choose an output folder")
    if (out / ds.MANIFEST).exists():  # adding to a dataset: it must be one we can update
        ds.validate_manifest(ds.read_json(out / ds.MANIFEST), out / ds.MANIFEST)
    instance_name = safe_name(instance_name or (context.active_object or objects[0]).name)
    instance_id = f"{safe_name(class_name)}/{instance_name}"
    ds.check_instance_id(instance_id, out / ds.MANIFEST)
    ds.check_replaceable(out / instance_id, ds.is_instance_dir, "dataset instance")
    depsgraph = context.evaluated_depsgraph_get()
    verts, faces = selection_triangles(objects, depsgraph)
    if len(faces) == 0:
        points, normals = selection_vertices(objects, depsgraph)
        if len(points) == 0:
            raise InputError(out, "the selected objects have no faces or vertices")
        if settings.views > 0:
            raise InputError(
                out,
                f"the selection is a point cloud ({len(points)} vertices, no faces): there is "
                "nothing to render; 'Surface with SAP' takes it as it is (0 views)",
            )
        flat = flat_extent(points)
        if flat is not None:
            raise InputError(
                out, f"the selected vertices all lie on one {flat}: no volume to surface"
            )
        return _cloud_steps(out, objects, settings, instance_id, points, normals)
    if not face_areas(verts, faces).sum() > 0:
        raise InputError(out, "the selected objects' faces have no area (nothing to sample or see)")
    loc, scale = cv.canonical_frame(verts)
    bounds = np.stack([verts.min(axis=0), verts.max(axis=0)])
    views = sample_views(bounds, settings)
    return _render_steps(
        scene, objects, out, settings, instance_id, verts, faces, views, (loc, scale)
    )


def _render_steps(
    scene: Any,
    objects: list[Any],
    out: Path,
    settings: SelectionRenderSettings,
    instance_id: str,
    verts: np.ndarray,
    faces: np.ndarray,
    views: list[ds.View],
    frame: tuple[np.ndarray, float],
) -> Iterator[Progress]:
    loc, scale = frame
    total = len(views) + 2
    yield Progress(0, total, "preparing")

    final = out / instance_id
    saved = _Saved()
    created: list[Any] = []
    try:
        with new_instance(final) as w:
            canon = cv.world_to_canonical(verts, loc, scale)
            w.write_mesh(canon, faces)
            pts, nrm, _ = sample_surface(canon, faces, settings.n_surface, settings.seed)
            w.write_pointcloud(
                ds.PointCloud(pts.astype(np.float32), nrm.astype(np.float32), loc, scale)
            )
            w.write_params(
                {
                    "source": "blender selection",
                    "objects": [o.name for o in objects],
                    "blend_file": bpy.data.filepath,
                    "blender_version": bpy.app.version_string,
                    "loc": [float(x) for x in loc],
                    "scale": float(scale),
                    "frame": {
                        "world": "metric",
                        "definition": "world = canonical * scale + loc (cameras.json is in the world frame)",
                    },
                    "settings": asdict(settings),
                }
            )
            yield Progress(1, total, "mesh and point cloud written")

            # Render only the selection: hide every other renderable object from the render.
            # Lights stay (they are the user's lighting); with none, a temporary sun lights the views.
            selected = {o.as_pointer() for o in objects}
            for o in scene.objects:
                if o.type in RENDERABLE and o.as_pointer() not in selected and not o.hide_render:
                    saved.set(o, "hide_render", True)
            if not any(o.type == "LIGHT" and not o.hide_render for o in scene.objects):
                sun_data = bpy.data.lights.new("ns sun (temporary)", "SUN")
                sun = bpy.data.objects.new("ns sun (temporary)", sun_data)
                created += [sun, sun_data]
                scene.collection.objects.link(sun)
                sun.rotation_euler = (0.7, 0.2, 0.5)
                sun_data.energy = 3.0
            cam_data = bpy.data.cameras.new("ns dataset camera (temporary)")
            cam = bpy.data.objects.new(cam_data.name, cam_data)
            created += [cam, cam_data]
            scene.collection.objects.link(cam)
            _configure_render(saved, scene, settings.samples)
            saved.set(scene, "camera", cam)
            bvh = None
            if settings.depth_normals:
                from mathutils.bvhtree import BVHTree

                bvh = BVHTree.FromPolygons(verts.tolist(), faces.tolist(), all_triangles=True)
            for i, v in enumerate(views):
                set_camera_K_c2w(cam, scene, v.K, v.c2w, v.width, v.height)
                cam_data.clip_start, cam_data.clip_end = v.near * 0.5, v.far * 2.0
                rgb = w.path(v.rgb)
                rgb.parent.mkdir(parents=True, exist_ok=True)
                scene.render.filepath = str(rgb)
                bpy.ops.render.render(write_still=True)
                depth = normal = None
                if bvh is not None:
                    depth, normal = raycast_depth_normals(bvh, v)
                w.write_view(v, depth=depth, normal=normal)  # the PNG Blender wrote is checked
                yield Progress(i + 2, total, "rendering views")
            record = w.finish(seed=settings.seed, cameras_extra={"source": "blender selection"})
        _update_manifest(out, instance_id, record, {"selection": asdict(settings)}, settings.seed)
        yield Progress(total, total, f"wrote {final}")
    finally:
        saved.restore()
        if created:
            with contextlib.suppress(Exception):
                bpy.data.batch_remove(created)


def _cloud_steps(
    out: Path,
    objects: list[Any],
    settings: SelectionRenderSettings,
    instance_id: str,
    points: np.ndarray,
    normals: np.ndarray | None,
) -> Iterator[Progress]:
    """Write the selection's vertices as a point-cloud instance (no mesh, no views)."""
    yield Progress(0, 1, "preparing")
    record = point_cloud_instance(
        out / instance_id,
        points,
        normals,
        params={
            "objects": [o.name for o in objects],
            "blend_file": bpy.data.filepath,
            "blender_version": bpy.app.version_string,
            "selection": "blender selection (vertices)",
        },
        seed=settings.seed,
    )
    _update_manifest(out, instance_id, record, {"selection": asdict(settings)}, settings.seed)
    yield Progress(1, 1, f"wrote {out / instance_id} ({len(points)} points)")


def instance_dir(out: str | Path, class_name: str, instance_name: str) -> Path:
    return Path(out) / safe_name(class_name) / safe_name(instance_name)


__all__ = [
    "SelectionRenderSettings",
    "instance_dir",
    "render_selection_steps",
    "sample_views",
    "view_directions",
]
