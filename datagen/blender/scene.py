"""A clean, reusable Cycles scene for dataset rendering (bpy 4.5 LTS and 5.0).

What this module sets up, and why:

* an empty scene from factory settings (:func:`reset_blender`), so nothing from a user's
  startup file or preferences changes what is rendered;
* Cycles on the CPU, chosen explicitly (``scene.cycles.device = 'CPU'``) rather than letting
  Blender auto-select a GPU, so every machine renders the same way; a GPU only when the run asks
  for one (:func:`select_device`: ``--device gpu|auto``, OptiX before CUDA, HIP, oneAPI, Metal);
* fixed sample count (adaptive sampling off), so every pixel takes exactly ``samples`` samples
  and coverage (alpha) is a multiple of 1 / samples;
* ``film_transparent`` unless a background colour is given, ``view_transform = 'Standard'`` (the
  linear render maps to sRGB by the plain sRGB curve; we encode PNGs ourselves from the linear
  EXR, but anything Blender displays then agrees);
* view-layer passes Combined, Z and Normal, written into one multilayer float32 EXR per render
  (no compositor: its API moved in 5.0);
* ``render.use_persistent_data = True``: Cycles keeps the synced scene and BVH between renders, so
  a camera move re-renders without rebuilding the geometry.

Meshes come from trimesh arrays via ``foreach_set`` (no Python loops), flat-shaded so the Normal
pass equals the mesh's face normals, with no modifiers, so the rendered geometry is exactly the
ground-truth mesh.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import bpy
import numpy as np

from ..settings import RenderSettings
from ..worker_protocol import DEVICE_REQUESTS

#: Blender >= 5.0 (multilayer EXR needs ``media_type`` first; ``use_nodes`` is deprecated).
BLENDER_5 = bpy.app.version >= (5, 0, 0)

#: Light paths kept short: the scenes are single objects (or open rooms) on a transparent film,
#: where deeper bounces change the image little and cost render time.
LIGHT_PATHS = {
    "max_bounces": 6,
    "diffuse_bounces": 3,
    "glossy_bounces": 3,
    "transmission_bounces": 4,
    "volume_bounces": 0,
    "transparent_max_bounces": 4,
}


def reset_blender() -> None:
    """Load Blender's factory settings with an empty scene (drops ALL data in this process)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)


def set_use_nodes(idblock: Any) -> None:
    """Enable the node tree of a material or world. In 5.0 it is always on and ``use_nodes`` is
    deprecated (it warns), so only set it before 5.0."""
    if not BLENDER_5:
        idblock.use_nodes = True


#: Cycles' GPU backends, in the order ``--device gpu`` tries them (OptiX is NVIDIA's fastest).
GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")

_selected: dict[str, str] = {}


def gpu_backends() -> dict[str, list[str]]:
    """``{backend: [device names]}`` for each Cycles GPU backend that has a device here."""
    prefs = bpy.context.preferences.addons["cycles"].preferences
    found = {}
    for kind in GPU_BACKENDS:
        try:
            prefs.compute_device_type = kind
        except TypeError:  # not a backend of this build or platform (Metal off macOS)
            continue
        prefs.refresh_devices()
        names = [d.name for d in prefs.get_devices_for_type(kind) if d.type == kind]
        if names:
            found[kind] = names
    prefs.compute_device_type = "NONE"
    return found


def select_device(request: str) -> str:
    """The Cycles device for ``request`` (``"cpu"``, ``"gpu"``, ``"auto"``): ``"CPU"`` or the
    GPU backend used (one of :data:`GPU_BACKENDS`), whose GPUs are then enabled in Cycles'
    preferences for this process (CPU devices off: one Blender process renders on the GPUs it
    sees, ``CUDA_VISIBLE_DEVICES`` and friends decide which). ``"auto"``: a GPU when there is
    one, else the CPU. Raises RuntimeError for ``"gpu"`` with no GPU Cycles can use.
    Detected once per process."""
    if request not in DEVICE_REQUESTS:
        raise ValueError(f"device must be one of {DEVICE_REQUESTS}, got {request!r}")
    if request not in _selected:
        device = "CPU"
        if request != "cpu":
            backends = gpu_backends()
            if backends:
                device = next(iter(backends))
            elif request == "gpu":
                raise RuntimeError(
                    "--device gpu: Cycles finds no GPU here (tried "
                    + ", ".join(GPU_BACKENDS)
                    + "); render with --device cpu or auto"
                )
        _selected[request] = device
    enable_device(_selected[request])
    return _selected[request]


def enable_device(device: str) -> None:
    """Point Cycles' preferences at ``device`` (``"CPU"``: nothing to do) with every GPU of that
    backend on and the CPU off. Called again for each scene set-up: a factory reset
    (:func:`reset_blender`) also resets the preferences."""
    if device == "CPU":
        return
    prefs = bpy.context.preferences.addons["cycles"].preferences
    prefs.compute_device_type = device
    prefs.refresh_devices()
    for d in prefs.devices:
        d.use = d.type == device


def configure_cycles(
    scene: Any, settings: RenderSettings, threads: int | None = None, device: str = "CPU"
) -> None:
    """Cycles with the sampling, film, colour and pass settings of ``settings``.

    ``threads``: a fixed render thread count (None = Blender's automatic, all cores).
    ``device``: ``"CPU"`` or a GPU backend already chosen by :func:`select_device`.
    """
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    # Explicit: never let Blender pick a GPU on machines that have one unless the run asked.
    enable_device(device)
    cy.device = "CPU" if device == "CPU" else "GPU"
    cy.samples = settings.samples
    cy.use_adaptive_sampling = False  # every pixel takes exactly `samples` samples
    cy.use_denoising = bool(settings.denoise)
    if settings.denoise:
        import _cycles  # Blender's own module; tells whether this build has OIDN

        if not getattr(_cycles, "with_openimagedenoise", False):
            raise RuntimeError(
                "settings.denoise is set but this Blender build has no OpenImageDenoise"
            )
        cy.denoiser = "OPENIMAGEDENOISE"
        cy.denoising_use_gpu = False
    cy.seed = 0
    cy.use_animated_seed = False
    for key, value in LIGHT_PATHS.items():
        setattr(cy, key, value)
    cy.caustics_reflective = False
    cy.caustics_refractive = False

    r = scene.render
    r.resolution_x = r.resolution_y = settings.resolution
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = settings.background is None
    r.use_persistent_data = True
    if threads is not None:
        r.threads_mode = "FIXED"
        r.threads = int(threads)
    else:
        r.threads_mode = "AUTO"

    scene.display_settings.display_device = "sRGB"
    vs = scene.view_settings
    vs.view_transform = "Standard"
    vs.look = "None"
    vs.exposure = 0.0
    vs.gamma = 1.0

    vl = scene.view_layers[0]
    vl.use_pass_combined = True
    vl.use_pass_z = True
    vl.use_pass_normal = True
    configure_exr_output(scene)


def configure_exr_output(scene: Any) -> None:
    """Write renders as one multilayer float32 EXR (Combined RGBA, Depth Z, Normal XYZ).

    5.0 moved the multilayer choice into ``media_type``, which must be set before
    ``file_format`` (it then refuses plain ``'OPEN_EXR'`` for multilayer output). Full float
    (``'32'``), because half floats would round depth to 11 bits of mantissa; no compression,
    because the file is read back once and deleted.
    """
    im = scene.render.image_settings
    if BLENDER_5:
        im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "32"
    im.exr_codec = "NONE"
    scene.render.use_file_extension = False
    scene.render.use_overwrite = True


def mesh_from_arrays(name: str, vertices: np.ndarray, faces: np.ndarray) -> Any:
    """A Blender mesh (flat-shaded triangles) from (V, 3) float vertices and (F, 3) int faces.

    Uses ``foreach_set`` on numpy buffers (what ``Mesh.from_pydata`` does, without building
    Python tuples). Vertices are stored as float32, as Blender stores them.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices out of range for {len(v)} vertices")
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(v))
    me.loops.add(3 * len(f))
    me.polygons.add(len(f))
    me.vertices.foreach_set("co", v.ravel())
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * len(f), 3, dtype=np.int32))
    me.polygons.foreach_set("vertices", f.ravel())
    # Flat shading: the Normal pass is then the face normal, as for the ground-truth mesh.
    me.shade_flat()
    me.update(calc_edges=True)
    return me


def add_mesh_object(
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    collection: Any,
    material_index: np.ndarray | None = None,
) -> Any:
    """Link a new object with the mesh of ``vertices``/``faces`` at the identity transform (so
    world coordinates are the vertex coordinates), no modifiers. ``material_index`` (F,) assigns
    each face a material slot (append the materials to ``obj.data.materials`` in slot order)."""
    me = mesh_from_arrays(name, vertices, faces)
    if material_index is not None:
        idx = np.ascontiguousarray(material_index, dtype=np.int32)
        if idx.shape != (len(me.polygons),):
            raise ValueError(f"material_index must have one entry per face, got {idx.shape}")
        me.polygons.foreach_set("material_index", idx)
    obj = bpy.data.objects.new(name, me)
    obj.matrix_world.identity()
    collection.objects.link(obj)
    return obj


# ----------------------------------------------------------------------------------------------
# Lighting


@dataclass
class LightSpec:
    """One light. ``kind``: 'SUN' or 'AREA'. Directions: the light shines from ``azimuth`` /
    ``elevation`` (degrees, as for cameras) towards the scene centre. Sun: ``strength`` in W/m^2
    (irradiance, independent of distance, so the same for objects and metric rooms), ``angle``
    in degrees (soft shadows). Area: ``strength`` is the power in W per (scene scale)^2, placed at
    ``distance`` scene scales, ``size`` in scene scales."""

    kind: str
    azimuth: float
    elevation: float
    strength: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    angle: float = 2.0
    distance: float = 3.0
    size: float = 1.0


@dataclass
class Lighting:
    """Lights plus a uniform world (ambient) colour and strength; JSON-able via :meth:`to_dict`."""

    lights: list[LightSpec] = field(default_factory=list)
    world_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    world_strength: float = 0.25

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (lists, not tuples), as params.json stores and reads it back."""
        return json.loads(json.dumps(asdict(self)))


def default_lighting() -> Lighting:
    """The fixed rig used when ``randomize_lights`` is off: a key sun from the front left, a
    weaker fill from the back right, and a dim white world."""
    return Lighting(
        lights=[
            LightSpec("SUN", azimuth=-120.0, elevation=50.0, strength=2.5, angle=3.0),
            LightSpec("SUN", azimuth=60.0, elevation=20.0, strength=0.8, angle=10.0),
        ],
        world_color=(1.0, 1.0, 1.0),
        world_strength=0.25,
    )


def _r(x: float) -> float:
    # Rounded so params.json stays readable and its floats are exactly what was used.
    return round(float(x), 6)


def sample_lighting(rng: np.random.Generator) -> Lighting:
    """A random rig: a key light (sun, or a large area light a third of the time) at a random
    azimuth and elevation 20-75 degrees, a weaker fill sun roughly opposite, and a slightly tinted
    world of random strength. All values drawn from ``rng`` in a fixed order."""
    key_az = rng.uniform(-180.0, 180.0)
    key_el = rng.uniform(20.0, 75.0)
    key_strength = rng.uniform(1.5, 3.5)
    use_area = rng.random() < 1.0 / 3.0
    warm = rng.uniform(-0.1, 0.1)  # > 0: warmer (less blue), < 0: cooler (less red); kept mild
    if warm > 0:
        key_color = (1.0, _r(1.0 - 0.4 * warm), _r(1.0 - warm))
    else:
        key_color = (_r(1.0 + warm), _r(1.0 + 0.4 * warm), 1.0)
    if use_area:
        # Power chosen so the irradiance at the centre roughly matches a sun of key_strength:
        # E ~ P / (4 pi d^2) for a small emitter; Blender's area lights emit into a hemisphere.
        dist = rng.uniform(2.5, 4.0)
        key = LightSpec(
            "AREA",
            _r(key_az),
            _r(key_el),
            _r(key_strength * math.pi * dist * dist),
            key_color,
            distance=_r(dist),
            size=_r(rng.uniform(0.5, 2.0)),
        )
    else:
        key = LightSpec(
            "SUN",
            _r(key_az),
            _r(key_el),
            _r(key_strength),
            key_color,
            angle=_r(rng.uniform(0.5, 15.0)),
        )
    fill = LightSpec(
        "SUN",
        _r((key_az + 180.0 + rng.uniform(-50.0, 50.0) + 180.0) % 360.0 - 180.0),
        _r(rng.uniform(5.0, 45.0)),
        _r(key_strength * rng.uniform(0.15, 0.45)),
        angle=_r(rng.uniform(5.0, 30.0)),
    )
    tint = rng.uniform(-0.05, 0.05, 3)
    return Lighting(
        lights=[key, fill],
        world_color=tuple(_r(1.0 + t) for t in tint),
        world_strength=_r(rng.uniform(0.1, 0.45)),
    )


def _direction(azimuth: float, elevation: float) -> np.ndarray:
    az, el = math.radians(azimuth), math.radians(elevation)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _aim_matrix(position: np.ndarray, target: np.ndarray) -> Any:
    """matrix_world of a light at ``position`` whose -Z axis points at ``target``."""
    from mathutils import Matrix, Vector

    d = Vector((target - position).tolist())
    rot = d.to_track_quat("-Z", "Y").to_matrix().to_4x4()
    return Matrix.Translation(Vector(position.tolist())) @ rot


def add_lights(
    lighting: Lighting,
    collection: Any,
    centre: Sequence[float] = (0.0, 0.0, 0.0),
    scale: float = 1.0,
) -> list[Any]:
    """Create the lights of ``lighting`` in ``collection``, aimed at ``centre``; lengths (area
    light distance, size) and area power scale with ``scale`` (the scene's size)."""
    centre = np.asarray(centre, dtype=np.float64)
    objs = []
    for i, spec in enumerate(lighting.lights):
        data = bpy.data.lights.new(f"ns_light_{i}", spec.kind)
        data.color = spec.color
        pos = centre + _direction(spec.azimuth, spec.elevation) * spec.distance * scale
        if spec.kind == "SUN":
            data.energy = spec.strength
            data.angle = math.radians(spec.angle)
        elif spec.kind == "AREA":
            data.energy = spec.strength * scale * scale
            data.shape = "SQUARE"
            data.size = spec.size * scale
        else:
            raise ValueError(f"unsupported light kind {spec.kind!r}")
        obj = bpy.data.objects.new(f"ns_light_{i}", data)
        obj.matrix_world = _aim_matrix(pos, centre)
        collection.objects.link(obj)
        objs.append(obj)
    return objs


def setup_world(scene: Any, lighting: Lighting, background: Sequence[float] | None) -> Any:
    """A world that lights the scene with ``lighting.world_color * world_strength``.

    With a ``background`` colour (linear RGB) camera rays see that colour instead (Light Path
    "Is Camera Ray"), so the backdrop does not change the lighting; without one the film is
    transparent and the world only lights.
    """
    world = scene.world or bpy.data.worlds.new("ns_world")
    scene.world = world
    set_use_nodes(world)
    nt = world.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputWorld")
    light_bg = nt.nodes.new("ShaderNodeBackground")
    light_bg.inputs["Color"].default_value = (*lighting.world_color, 1.0)
    light_bg.inputs["Strength"].default_value = lighting.world_strength
    if background is None:
        nt.links.new(light_bg.outputs[0], out.inputs["Surface"])
        return world
    seen_bg = nt.nodes.new("ShaderNodeBackground")
    seen_bg.inputs["Color"].default_value = (*(float(c) for c in background), 1.0)
    seen_bg.inputs["Strength"].default_value = 1.0
    path = nt.nodes.new("ShaderNodeLightPath")
    mix = nt.nodes.new("ShaderNodeMixShader")
    nt.links.new(path.outputs["Is Camera Ray"], mix.inputs[0])
    nt.links.new(light_bg.outputs[0], mix.inputs[1])
    nt.links.new(seen_bg.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], out.inputs["Surface"])
    return world


# ----------------------------------------------------------------------------------------------
# Clean-up between instances


def remove_objects(objects: Sequence[Any]) -> None:
    """Remove objects and the data blocks they own (meshes, lights), so a long-running worker does
    not accumulate data between instances."""
    for obj in list(objects):
        try:
            data = obj.data
        except ReferenceError:  # already freed (e.g. by a factory reset)
            continue
        bpy.data.objects.remove(obj, do_unlink=True)
        if data is None:
            continue
        if isinstance(data, bpy.types.Mesh):
            if data.users == 0:
                bpy.data.meshes.remove(data)
        elif isinstance(data, bpy.types.Light):
            if data.users == 0:
                bpy.data.lights.remove(data)


def remove_materials(materials: Sequence[Any]) -> None:
    for mat in list(materials):
        try:
            bpy.data.materials.remove(mat, do_unlink=True)
        except ReferenceError:
            continue


def datablock_counts() -> dict[str, int]:
    """How many data blocks of each kind the renderer creates exist (for leak checks)."""
    d = bpy.data
    return {
        "scenes": len(d.scenes),
        "collections": len(d.collections),
        "cameras": len(d.cameras),
        "worlds": len(d.worlds),
        "objects": len(d.objects),
        "meshes": len(d.meshes),
        "materials": len(d.materials),
        "lights": len(d.lights),
        "images": len(d.images),
        "node_groups": len(d.node_groups),
    }
