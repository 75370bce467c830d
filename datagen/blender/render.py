"""Render one instance (shape or room) into a dataset instance directory (bpy 4.5 and 5.0).

Entry points::

    render_instance(class_name, seed, settings, out_dir, *, mesh=None, params=None, progress=None)
    Renderer(...).render_instance(...)   # the same, with an explicit, reusable scene
    reset_scene()                        # drop the process-wide renderer and Blender's data

Per view, two renders of the same scene and camera, each writing one multilayer EXR:

1. the image pass: ``settings.samples`` samples, Blackman-Harris filter 1.5 px, Combined RGBA
   (linear, premultiplied) -> ``rgb/NNNNNN.png``: 8-bit sRGB (exact IEC 61966-2-1 curve) with
   straight alpha;
2. the ground-truth pass: 1 sample with a 0.01 px filter -> Depth (Z) and Normal at the exact
   pixel centre -> ``depth/NNNNNN.exr`` (planar depth, background 1e10 -> 0) and
   ``normal/NNNNNN.exr`` (world-frame unit normals, background 0).

Why two: Cycles writes the Z pass from the first sample only (never blended), but that sample is
placed by the pixel filter's inverse CDF at 0.5, which with the 1.5 px filter lands about 1e-3 px
off the centre; and it *accumulates* the Normal pass over all samples, so at silhouettes and creases
normals are averages of several faces (up to 24 degrees off at 16 spp on an icosphere). A second
1-sample render with a 0.01 px filter is exact at the pixel centre for both and costs about 1/16
of the image pass; it only changes ``samples`` and ``filter_width``, which keeps Cycles' persistent
data (no BVH rebuild). See ``docs/RENDERING.md`` for the measurements.

Frames: objects are rendered at their canonical pose (world = canonical: loc 0, scale 1); rooms are
rendered in metres (canonical = (world - loc) / scale with the room's bounding-box centre and
longest side). ``mesh.ply``, ``points.npz`` and ``pointcloud.npz`` are always canonical, with
``loc``/``scale`` stored; ``cameras.json`` is in the world frame.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from .. import conventions as cv
from .. import dataset as ds
from ..cameras import intrinsics, sample_cameras
from ..encode import png_bytes as encode_png
from ..provenance import versions
from ..scratch import RENDER_SCRATCH_PREFIX, make_owned_dir, scratch_base, sweep_dead_owned_dirs
from ..settings import RenderSettings
from ..worker_protocol import DEVICE_ENV
from ..writers import InstanceWriter
from . import scene as sc
from .camera import new_camera, set_camera_K_c2w
from .materials import material_from_params, resolve_texture

#: Cycles writes this depth where a ray hits nothing; anything this far is background.
BACKGROUND_DEPTH = 1e9
#: The ground-truth pass: one sample at (essentially) the pixel centre.
GT_SAMPLES = 1
GT_FILTER_WIDTH = 0.01
#: Pixel filter of the image pass (Blender's default Blackman-Harris width).
IMAGE_FILTER_WIDTH = 1.5
#: Independent random streams derived from an instance seed (the shape itself uses the plain
#: seed, see datagen.shapes.sample_instance).
STREAM_CAMERAS, STREAM_LIGHTS, STREAM_SUPERVISION, STREAM_CYCLES = 1, 2, 3, 4

VIEW_LAYER = "ViewLayer"
ROOM_CLASSES = ("room",)
#: Rooms are open at the front (-Y, azimuth -90 deg): cameras look in from that side, within 45
#: degrees of it (steeper side views look at the outside of the side walls), from above the floor.
ROOM_AZIMUTH = (-135.0, -45.0)
ROOM_MIN_ELEVATION = 10.0
DEFAULT_MATERIAL = {"base_color": [0.6, 0.6, 0.6], "roughness": 0.5, "texture": "none"}

Progress = Callable[[int, int], None]


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream])


# ----------------------------------------------------------------------------------------------
# Scratch folders: Cycles writes each pass to a file, which is read back and deleted at once. The
# folder is ``ns-render-<pid>-*`` in /dev/shm (see datagen.scratch.scratch_base); it goes when
# its renderer closes or the process exits, and a killed process's is removed by the next
# renderer (or render run, or the coordinator that started the worker).

_SCRATCH_DIRS: set[Path] = set()


def _remove_scratch_dirs() -> None:
    for path in list(_SCRATCH_DIRS):
        shutil.rmtree(path, ignore_errors=True)
        _SCRATCH_DIRS.discard(path)


atexit.register(_remove_scratch_dirs)


def new_scratch_dir() -> Path:
    """A scratch folder for this process, after removing those of processes that are gone."""
    base = scratch_base()
    sweep_dead_owned_dirs(base, RENDER_SCRATCH_PREFIX)
    path = make_owned_dir(base, RENDER_SCRATCH_PREFIX)
    _SCRATCH_DIRS.add(path)
    return path


# ----------------------------------------------------------------------------------------------
# EXR and image conversion (numpy only)


def read_multilayer_exr(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """All channels of a Blender multilayer EXR keyed by full name (``"ViewLayer.Depth.Z"``), each
    (H, W) float32. 4.5 writes one part holding every channel, 5.0 one part per pass; both read
    the same here."""
    import OpenEXR

    out: dict[str, np.ndarray] = {}
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                out[name] = np.array(ch.pixels, dtype=np.float32)
    return out


@dataclass
class Passes:
    """One render's passes: ``rgba`` (H, W, 4) linear premultiplied, ``depth`` (H, W) planar depth
    as Cycles writes it (1e10 background), ``normal`` (H, W, 3) world frame, unnormalised."""

    rgba: np.ndarray
    depth: np.ndarray
    normal: np.ndarray


def split_passes(channels: dict[str, np.ndarray], layer: str = VIEW_LAYER) -> Passes:
    """The Combined, Depth and Normal passes of ``layer`` from :func:`read_multilayer_exr`."""

    def get(name: str) -> np.ndarray:
        key = f"{layer}.{name}"
        if key not in channels:
            raise KeyError(f"render has no channel {key!r} (has {sorted(channels)})")
        return channels[key]

    rgba = np.stack([get(f"Combined.{c}") for c in "RGBA"], axis=-1)
    normal = np.stack([get(f"Normal.{c}") for c in "XYZ"], axis=-1)
    return Passes(rgba=rgba, depth=get("Depth.Z"), normal=normal)


def srgb_oetf(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1], the exact IEC 61966-2-1 piecewise curve."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def rgba_to_srgb8(rgba: np.ndarray) -> np.ndarray:
    """Linear premultiplied RGBA (H, W, 4) float -> 8-bit sRGB RGBA with straight alpha.

    Colour is unpremultiplied (divided by alpha) before the sRGB curve, so an edge pixel keeps the
    surface's colour and only its alpha says how much of the pixel it covers. Pixels whose 8-bit
    alpha is 0 get colour 0.
    """
    rgba = np.asarray(rgba, dtype=np.float64)
    a = np.clip(rgba[..., 3:4], 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        straight = np.where(a > 0, rgba[..., :3] / a, 0.0)
    rgb8 = np.round(srgb_oetf(straight) * 255.0)
    a8 = np.round(a * 255.0)
    rgb8 = np.where(a8 > 0, rgb8, 0.0)
    return np.concatenate([rgb8, a8], axis=-1).astype(np.uint8)


def clean_depth(z: np.ndarray) -> np.ndarray:
    """Cycles' Z pass -> planar depth with background (1e10, non-finite or <= 0) set to 0."""
    z = np.asarray(z, dtype=np.float32)
    bg = ~np.isfinite(z) | (z >= BACKGROUND_DEPTH) | (z <= 0)
    return np.where(bg, np.float32(0.0), z)


def clean_normal(normal: np.ndarray, foreground: np.ndarray) -> np.ndarray:
    """Normal pass (H, W, 3) -> unit normals on ``foreground`` (H, W) bool, (0, 0, 0) elsewhere."""
    n = np.asarray(normal, dtype=np.float64)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = foreground[..., None] & (length > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.where(ok, n / length, 0.0)
    return unit.astype(np.float32)


def png_bytes(rgba8: np.ndarray) -> bytes:
    """(H, W, 4) uint8 -> PNG file bytes (:func:`datagen.encode.png_bytes`; deterministic)."""
    return encode_png(rgba8)


def view_near_far(bounds: np.ndarray, c2w: np.ndarray, scale: float) -> tuple[float, float]:
    """Planar depth range (near, far) of the world-frame bounding box ``bounds`` (2, 3) in the
    camera ``c2w``; near is clamped to 1e-3 * scale when the camera is inside the box."""
    lo, hi = bounds
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    z = cv.world_to_camera(corners, c2w)[:, 2]
    near = max(float(z.min()), 1e-3 * scale)
    far = max(float(z.max()), near + 1e-3 * scale)
    return near, far


# ----------------------------------------------------------------------------------------------
# Supervision (points.npz, pointcloud.npz)


def make_supervision(
    mesh: Any, settings: RenderSettings, seed: int, loc: np.ndarray, scale: float
) -> tuple[ds.Points, ds.PointCloud]:
    """``points.npz`` / ``pointcloud.npz`` contents for the canonical ``mesh`` via
    :func:`datagen.supervision.make_supervision`, with ``loc``/``scale`` (world = canonical *
    scale + loc) of the frame the instance was rendered in."""
    from ..supervision import make_supervision as supervise

    sup = supervise(
        mesh,
        n_points=settings.n_points,
        n_surface=settings.n_surface,
        padding=settings.padding,
        near_surface_fraction=settings.near_surface_fraction,
        near_surface_sigma=settings.near_surface_sigma,
        seed=seed,
    )
    loc32 = np.asarray(loc, dtype=np.float32)
    return (
        ds.Points(sup["points"], sup["occupancies"], loc32, float(scale)),
        ds.PointCloud(sup["surface_points"], sup["normals"], loc32, float(scale)),
    )


# ----------------------------------------------------------------------------------------------
# The renderer


@dataclass
class Part:
    """A material region of a shape: ``name``, ``material`` (params["material"]-style dict) and
    ``texture_space`` (4x4 canonical_from_world similarity of its texture, None = world is
    canonical)."""

    name: str
    material: dict[str, Any]
    texture_space: np.ndarray | None = None


@dataclass
class Shape:
    """A shape ready to render: ``world_mesh`` (trimesh, world frame), ``canonical_mesh`` (same
    faces, canonical frame), ``loc`` (3,) and ``scale`` with world = canonical * scale + loc,
    ``params`` (JSON-able), ``is_room``, ``parts`` (materials) and ``face_part`` ((F,) index into
    ``parts``, None for a single part)."""

    world_mesh: Any
    canonical_mesh: Any
    loc: np.ndarray
    scale: float
    params: dict[str, Any]
    is_room: bool
    parts: list[Part]
    face_part: np.ndarray | None = None


def room_face_parts(mesh: Any, records: list[dict[str, Any]], tol: float = 1e-6) -> np.ndarray:
    """Which part each face of a room's union ``mesh`` (metres) comes from: 0 floor, 1 wall,
    2 + k the k-th placed object (``records[k]["mesh"]``, as :func:`generate_room` returns them).

    A boolean union keeps pieces of its operands' surfaces, so every face centroid lies on the
    surface of the part it came from (distance < ``tol`` m). Faces on no object are structure:
    floor when at or below the floor's top (z <= 0), wall otherwise.
    """
    import igl

    centroids = np.asarray(mesh.triangles_center, dtype=np.float64)
    labels = np.where(centroids[:, 2] <= 1e-9, 0, 1).astype(np.int32)
    best = np.full(len(centroids), np.inf)
    for k, rec in enumerate(records):
        part = rec["mesh"]
        lo, hi = np.asarray(part.bounds, dtype=np.float64) + np.array([[-tol], [tol]])
        cand = np.flatnonzero(np.all((centroids >= lo) & (centroids <= hi), axis=1))
        if not len(cand):
            continue
        d2, _, _ = igl.point_mesh_squared_distance(
            centroids[cand], np.asarray(part.vertices, np.float64), np.asarray(part.faces, np.int64)
        )
        d = np.sqrt(d2)
        take = (d < tol) & (d < best[cand])
        labels[cand[take]] = 2 + k
        best[cand[take]] = d[take]
    return labels


def build_shape(
    class_name: str,
    seed: int,
    mesh: Any = None,
    params: dict[str, Any] | None = None,
    records: list[dict[str, Any]] | None = None,
) -> Shape:
    """Generate (or wrap the given) shape and work out its frames and material parts.

    ``mesh``, when given, is in the frame it is rendered in: canonical for objects, metres for
    rooms (``class_name in ROOM_CLASSES`` or ``params["kind"] == "room"``). Rooms from
    :func:`datagen.shapes.room.generate_room` (or given with its ``records``) get a floor, a wall
    and one material per piece of furniture; other meshes one material, ``params["material"]``
    (default grey).
    """
    import trimesh

    is_room = class_name in ROOM_CLASSES or (params or {}).get("kind") == "room"
    if mesh is None:
        if is_room:
            from ..shapes.room import generate_room

            params, mesh, records = generate_room(seed)
        else:
            from ..shapes import generate

            params, mesh = generate(class_name, seed)
    params = dict(params) if params is not None else {"class": class_name, "seed": int(seed)}
    params.setdefault("class", class_name)
    world = trimesh.Trimesh(
        np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=False
    )
    if not is_room:
        params.setdefault("material", dict(DEFAULT_MATERIAL))
        return Shape(
            world, world, np.zeros(3), 1.0, params, False, [Part("object", params["material"])]
        )

    loc, scale = cv.canonical_frame(world.vertices)
    canonical = trimesh.Trimesh(
        cv.world_to_canonical(world.vertices, loc, scale), world.faces.copy(), process=False
    )
    room_space = cv.world_to_canonical_matrix(loc, scale)
    if "floor_material" not in params:  # a plain metric mesh rendered as a room: one material
        params.setdefault("material", dict(DEFAULT_MATERIAL))
        return Shape(
            world,
            canonical,
            loc,
            scale,
            params,
            True,
            [Part("room", params["material"], room_space)],
        )
    parts = [
        Part("floor", params["floor_material"], room_space),
        Part("wall", params["wall_material"], room_space),
    ]
    for k, rec in enumerate(records or []):
        # Furniture is textured in its own canonical frame, as when it is rendered alone.
        canonical_from_world = np.linalg.inv(
            np.asarray(rec["world_from_canonical"], dtype=np.float64)
        )
        parts.append(
            Part(f"object_{k}_{rec['class']}", rec["instance"]["material"], canonical_from_world)
        )
    face_part = room_face_parts(world, records or [])
    return Shape(world, canonical, loc, scale, params, True, parts, face_part)


class Renderer:
    """A Cycles scene kept alive across instances (one per worker process).

    ``reset``: start from Blender's factory settings (drops every data block in the process). With
    ``reset=False`` (inside an interactive session) the renderer only adds its own scene, which
    :meth:`close` removes again.
    ``threads``: fixed render thread count (None = all cores). ``exact_gt``: render the 1-sample
    ground-truth pass for depth and normals (off: take them from the image pass, where normals
    blend at silhouettes and creases; only for speed comparisons).

    Between instances the previous object, its mesh, material and lights are removed; the scene,
    camera, world and Cycles' persistent session stay.
    """

    SCENE_NAME = "ns_render"

    def __init__(
        self,
        *,
        reset: bool = True,
        threads: int | None = None,
        exact_gt: bool = True,
        device: str | None = None,
    ) -> None:
        if reset:
            sc.reset_blender()
        self.threads = threads
        # "cpu" | "gpu" | "auto" (None: $NS_RENDER_DEVICE, else the CPU); resolved to "CPU" or a
        # Cycles GPU backend (params.json records which rendered the instance).
        self.device = sc.select_device(device or os.environ.get(DEVICE_ENV) or "cpu")
        self.exact_gt = exact_gt
        # A scene of our own (Blender makes the name unique), so that several renderers, or one
        # inside a user's session, never render each other's objects.
        self.scene = bpy.data.scenes.new(self.SCENE_NAME)
        self.collection = bpy.data.collections.new("ns_instance")
        self.scene.collection.children.link(self.collection)
        self.camera = new_camera("ns_camera", self.scene.collection)
        self.scene.camera = self.camera
        self.scene.render.use_compositing = False  # passes go straight from the render result
        self.scene.render.use_sequencer = False
        self._objects: list[Any] = []
        self._materials: list[Any] = []
        self._tmp = new_scratch_dir()
        self._intrinsics: tuple[Any, ...] | None = None
        self._samples = 16
        self._denoise = False

    # -- scene content ------------------------------------------------------------------------

    def alive(self) -> bool:
        """False once Blender's data was reset under this renderer (a factory reset elsewhere)."""
        try:
            return bool(self.scene.name and self.camera.name and self.collection.name)
        except ReferenceError:
            return False

    def clear(self) -> None:
        """Remove the current instance's object, mesh, material and lights."""
        sc.remove_objects(self._objects)
        sc.remove_materials(self._materials)
        self._objects, self._materials = [], []

    def load(self, shape: Shape, settings: RenderSettings, seed: int) -> dict[str, Any]:
        """Put ``shape`` (and its lights) into the scene; returns the render metadata for
        params.json (resolved texture, lighting)."""
        self.clear()
        sc.configure_cycles(self.scene, settings, self.threads, self.device)
        self.scene.cycles.filter_width = IMAGE_FILTER_WIDTH
        self._samples = settings.samples
        self._denoise = settings.denoise
        textures = {}
        for part in shape.parts:
            textures[part.name] = resolve_texture(part.material, settings.texture)
            self._materials.append(
                material_from_params(
                    part.material,
                    f"ns_{part.name}",
                    texture=settings.texture,
                    texture_space=part.texture_space,
                )
            )
        obj = sc.add_mesh_object(
            "ns_shape",
            shape.world_mesh.vertices,
            shape.world_mesh.faces,
            self.collection,
            material_index=shape.face_part,
        )
        for mat in self._materials:
            obj.data.materials.append(mat)
        self._objects.append(obj)
        lighting = (
            sc.sample_lighting(_rng(seed, STREAM_LIGHTS))
            if settings.randomize_lights
            else sc.default_lighting()
        )
        self._objects += sc.add_lights(
            lighting, self.collection, centre=shape.loc, scale=shape.scale
        )
        sc.setup_world(self.scene, lighting, settings.background)
        return {"textures": textures, "lighting": lighting.to_dict()}

    # -- rendering ----------------------------------------------------------------------------

    def _render_to(self, path: Path) -> dict[str, np.ndarray]:
        self.scene.render.filepath = str(path)
        result = bpy.ops.render.render(write_still=True, scene=self.scene.name)
        if "FINISHED" not in result or not path.is_file():
            raise RuntimeError(f"Blender render failed ({result}); no file at {path}")
        try:
            return read_multilayer_exr(path)
        finally:
            path.unlink(missing_ok=True)

    def set_intrinsics(self, K: np.ndarray, width: int, height: int) -> None:
        """Set the camera's intrinsics (only when they change: rewriting render settings tags the
        scene for a full update, which defeats persistent data)."""
        key = (np.asarray(K).tobytes(), width, height)
        if self._intrinsics != key:
            set_camera_K_c2w(self.camera, self.scene, K, np.eye(4), width, height)
            self._intrinsics = key

    def render_view(
        self, c2w: np.ndarray, cycles_seed: int = 0
    ) -> tuple[Passes, Passes | None, float]:
        """Render the current scene from OpenCV ``c2w`` (world frame). Returns the image pass, the
        ground-truth pass (None when ``exact_gt`` is off) and the seconds spent in render calls."""
        self.camera.matrix_world = Matrix(cv.c2w_to_matrix_world(cv.check_c2w(c2w)).tolist())
        cy = self.scene.cycles
        cy.seed = int(cycles_seed)
        t0 = time.perf_counter()
        # Only samples and filter width change between the two passes: anything else (passes,
        # materials, denoising) would make Cycles resync the scene and lose persistent data.
        cy.samples, cy.filter_width = self._samples, IMAGE_FILTER_WIDTH
        if self._denoise:
            cy.use_denoising = True
        image = split_passes(self._render_to(self._tmp / "image.exr"))
        gt = None
        if self.exact_gt:
            cy.samples, cy.filter_width = GT_SAMPLES, GT_FILTER_WIDTH
            if self._denoise:
                cy.use_denoising = False
            gt = split_passes(self._render_to(self._tmp / "gt.exr"))
        return image, gt, time.perf_counter() - t0

    def render_instance(
        self,
        class_name: str,
        seed: int,
        settings: RenderSettings,
        out_dir: str | os.PathLike[str],
        *,
        mesh: Any = None,
        params: dict[str, Any] | None = None,
        progress: Progress | None = None,
    ) -> dict[str, Any]:
        """Render instance ``seed`` of ``class_name`` into ``out_dir`` (which must exist; the
        caller's temporary directory from :func:`datagen.dataset.atomic_instance_dir`).

        ``mesh``/``params``: an already built shape (see :func:`build_shape` for its frame);
        default: generated from ``datagen.shapes``. ``progress(views_done, views_total)`` is
        called after each view.

        Writes params.json, mesh.ply, cameras.json, points.npz, pointcloud.npz, rgb/, depth/,
        normal/ through :class:`datagen.writers.InstanceWriter` (the add-on's selection renderer
        writes through it too). Returns its record ``{"seed", "status": "complete", "views",
        "sha256": {relative path: hex digest} (every file)}`` plus ``"timings": {"build",
        "render", "supervision", "write"}`` (seconds; EXR reading and PNG/EXR encoding count as
        "write").
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        seed = int(seed)
        timings = {"build": 0.0, "render": 0.0, "supervision": 0.0, "write": 0.0}

        t = time.perf_counter()
        shape = build_shape(class_name, seed, mesh, params)
        render_meta = self.load(shape, settings, seed)
        K = intrinsics(settings)
        W = H = settings.resolution
        self.set_intrinsics(K, W, H)
        room_view = (
            {"azimuth": ROOM_AZIMUTH, "min_elevation": ROOM_MIN_ELEVATION} if shape.is_room else {}
        )
        poses = sample_cameras(
            settings, _rng(seed, STREAM_CAMERAS), scale=shape.scale, target=shape.loc, **room_view
        )
        cycles_seeds = _rng(seed, STREAM_CYCLES).integers(0, 2**31 - 1, len(poses))
        timings["build"] = time.perf_counter() - t

        writer = InstanceWriter(out)
        bounds = shape.world_mesh.bounds
        for i, c2w in enumerate(poses):
            image, gt, dt = self.render_view(c2w, int(cycles_seeds[i]))
            timings["render"] += dt
            t = time.perf_counter()
            src = gt if gt is not None else image
            depth = clean_depth(src.depth)
            near, far = view_near_far(bounds, c2w, shape.scale)
            writer.write_view(
                writer.view(i, K, c2w, W, H, near, far),
                rgba=rgba_to_srgb8(image.rgba),
                depth=depth,
                normal=clean_normal(src.normal, depth > 0),
            )
            timings["write"] += time.perf_counter() - t
            if progress is not None:
                progress(i + 1, len(poses))

        t = time.perf_counter()
        sup_seed = int(_rng(seed, STREAM_SUPERVISION).integers(2**31))
        points, pointcloud = make_supervision(
            shape.canonical_mesh, settings, sup_seed, shape.loc, shape.scale
        )
        timings["supervision"] = time.perf_counter() - t

        t = time.perf_counter()
        doc = dict(shape.params)
        doc.update(
            {
                "class": shape.params.get("class", class_name),
                "seed": seed,
                "settings": settings.to_dict(),
                "versions": versions(),
                "frame": {
                    "world": "metric" if shape.is_room else "canonical",
                    "loc": [float(x) for x in shape.loc],
                    "scale": float(shape.scale),
                    "definition": "world = canonical * scale + loc (cameras.json is in the world frame)",
                },
                "render": {
                    **render_meta,
                    "engine": "CYCLES",
                    "device": self.device,
                    "image_pass": {"samples": settings.samples, "filter_width": IMAGE_FILTER_WIDTH},
                    "gt_pass": {"samples": GT_SAMPLES, "filter_width": GT_FILTER_WIDTH}
                    if self.exact_gt
                    else None,
                    "light_paths": dict(sc.LIGHT_PATHS),
                    "supervision_seed": sup_seed,
                },
            }
        )
        writer.write_params(doc)
        writer.write_mesh(shape.canonical_mesh.vertices, shape.canonical_mesh.faces)
        writer.write_points(points)
        writer.write_pointcloud(pointcloud)
        record = writer.finish(seed=seed)
        timings["write"] += time.perf_counter() - t
        return {**record, "timings": timings}

    def close(self) -> None:
        """Remove everything this renderer created (instance data, camera, world, scene) and its
        temporary folder. Safe after a factory reset freed them already."""
        with contextlib.suppress(ReferenceError):
            self.clear()
        with contextlib.suppress(ReferenceError):
            cam_data, world = self.camera.data, self.scene.world
            bpy.data.objects.remove(self.camera, do_unlink=True)
            bpy.data.cameras.remove(cam_data)
            bpy.data.collections.remove(self.collection)
            bpy.data.scenes.remove(self.scene)
            if world is not None and world.users == 0:
                bpy.data.worlds.remove(world)
        shutil.rmtree(self._tmp, ignore_errors=True)
        _SCRATCH_DIRS.discard(self._tmp)


_DEFAULT: Renderer | None = None


def get_renderer() -> Renderer:
    """The process-wide renderer (created on first use, recreated if Blender's data was reset)."""
    global _DEFAULT
    if _DEFAULT is None or not _DEFAULT.alive():
        if _DEFAULT is not None:
            _DEFAULT.close()
        _DEFAULT = Renderer()
    return _DEFAULT


def reset_scene() -> None:
    """Drop the process-wide renderer and reset Blender to an empty factory scene."""
    global _DEFAULT
    if _DEFAULT is not None:
        _DEFAULT.close()
        _DEFAULT = None
    sc.reset_blender()


def render_instance(
    class_name: str,
    seed: int,
    settings: RenderSettings,
    out_dir: str | os.PathLike[str],
    *,
    mesh: Any = None,
    params: dict[str, Any] | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """:meth:`Renderer.render_instance` on the process-wide renderer (see :func:`get_renderer`)."""
    return get_renderer().render_instance(
        class_name, seed, settings, out_dir, mesh=mesh, params=params, progress=progress
    )
