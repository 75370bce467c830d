"""Importers: bundles, dataset instances, NeRF transforms.json, SRN folders -> Blender objects.

Each public function validates its input completely (``formats``) before creating anything, then
creates everything inside :func:`transaction.all_or_nothing`, so a failure leaves the file exactly
as it was. Each returns an :class:`ImportResult` with the created collection and objects.

Cameras go through ``datagen.blender.camera.set_camera_K_c2w`` (the project's one K/c2w <-> Blender
implementation): explicit HORIZONTAL sensor fit, lens, shift and, for the scene, resolution and
pixel aspect. Blender keeps resolution per *scene*, so the scene gets the most common view size;
views of another size get a warning (their camera data is still exact for their own size,
recorded in the object's ``ns_width``/``ns_height``/``ns_K`` custom properties).
"""

from __future__ import annotations

import dataclasses
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from ..datagen import conventions as cv
from ..datagen.blender.camera import set_camera_K_c2w
from . import formats, frusta
from .formats import InputError, SceneSpec, ViewSpec
from .transaction import all_or_nothing, find_layer_collection

UP_AXES = ("Z", "Y")
IMAGE_MODES = ("NONE", "BACKGROUND", "PLANE")


@dataclass
class ImportOptions:
    """How to bring a file in.

    up_axis: the file's up axis; "Y" rotates +Y-up data (ShapeNet-style) to Blender's +Z up.
    scale: uniform scale applied to meshes and camera positions (the views stay the same views).
    images: "NONE", "BACKGROUND" (camera background images) or "PLANE" (textured quad in the frustum).
    frustum_factor: multiplies the automatic frustum display size.
    set_resolution: set the scene's resolution/pixel aspect from the views (needed for exact K).
    import_mesh: import the mesh files too (cameras only when False).
    renderable_frusta: also build one mesh of all frusta with a Wireframe modifier (renders).
    textured: bundles: import core's textured mesh (mesh.obj / mesh.glb) when there is one.
    file_root: NeRF: the folder every file a transforms.json names (file_path, ply_file_path)
        must resolve inside; empty = the transforms.json's own folder. A file can name anything,
        so by default it may not reach outside its folder; a user who trusts one that keeps its
        images beside it (``../images/...``) names the folder above.
    """

    up_axis: str = "Z"
    scale: float = 1.0
    images: str = "NONE"
    frustum_factor: float = 1.0
    set_resolution: bool = True
    import_mesh: bool = True
    renderable_frusta: bool = False
    textured: bool = True
    file_root: str = ""

    def validate(self) -> None:
        if self.up_axis not in UP_AXES:
            raise ValueError(f"up_axis must be one of {UP_AXES}, got {self.up_axis!r}")
        if self.images not in IMAGE_MODES:
            raise ValueError(f"images must be one of {IMAGE_MODES}, got {self.images!r}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be positive, got {self.scale}")
        if not (np.isfinite(self.frustum_factor) and self.frustum_factor > 0):
            raise ValueError(f"frustum_factor must be positive, got {self.frustum_factor}")

    @property
    def want_images(self) -> bool:
        return self.images != "NONE"


@dataclass
class ImportResult:
    collection: Any
    objects: list[Any] = field(
        default_factory=list
    )  # everything created, meshes and cameras included
    cameras: list[Any] = field(default_factory=list)
    meshes: list[Any] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    display_size: float = 0.0


# ----------------------------------------------------------------------------------------------
# Frames


def up_rotation(up_axis: str) -> np.ndarray:
    """3x3 rotation taking the file's up axis to Blender's +Z: the inverse (transpose) of
    ``conventions.up_axis_rotation`` (for "Y": +Y -> +Z, +Z -> -Y, +90 degrees about X)."""
    return cv.up_axis_rotation(up_axis.lower())[:3, :3].T


def world_transform(options: ImportOptions) -> np.ndarray:
    """4x4 file-world -> Blender-world (rotation and uniform scale) applied to meshes."""
    return cv.similarity(options.scale, up_rotation(options.up_axis))


def transform_c2w(c2w: np.ndarray, options: ImportOptions) -> np.ndarray:
    """The same view in the transformed world: rotate the pose, scale only its position (a
    camera's matrix must stay rigid; scaling the world does not change what a camera sees)."""
    A = world_transform(options)
    if np.array_equal(A, np.eye(4)):  # the usual import (Z up, scale 1): nothing to move
        return np.asarray(c2w, dtype=np.float64)
    return cv.transform_pose(c2w, A)


# ----------------------------------------------------------------------------------------------
# Mesh files through Blender's own importers


def _call_importer(path: Path) -> set[str]:
    suffix = path.suffix.lower()
    fp = str(path)
    # Axis arguments are explicit: the PLY/OBJ importers' defaults differ (OBJ assumes -Z forward,
    # +Y up) and our files are already in Blender's frame. glTF is +Y up by definition and its
    # importer converts it.
    if suffix == ".ply":
        return bpy.ops.wm.ply_import(filepath=fp, forward_axis="Y", up_axis="Z")
    if suffix == ".obj":
        return bpy.ops.wm.obj_import(filepath=fp, forward_axis="Y", up_axis="Z")
    if suffix in (".glb", ".gltf"):
        return bpy.ops.import_scene.gltf(filepath=fp)
    raise InputError(path, f"unsupported mesh format {suffix!r}")


def import_mesh_file(context: bpy.types.Context, path: Path, collection: Any) -> list[Any]:
    """Import one mesh file into ``collection`` with Blender's importer; returns the new objects."""
    view_layer = context.view_layer
    layer = find_layer_collection(view_layer.layer_collection, collection)
    previous = view_layer.active_layer_collection.collection
    before = {o.as_pointer() for o in bpy.data.objects}
    if layer is not None:
        view_layer.active_layer_collection = layer  # importers link new objects to the active one
    try:
        result = _call_importer(path)
    except RuntimeError as e:
        raise InputError(path, f"Blender's importer failed: {_blender_message(e)}") from None
    finally:
        back = find_layer_collection(view_layer.layer_collection, previous)
        if back is not None:
            view_layer.active_layer_collection = back
    new = [o for o in bpy.data.objects if o.as_pointer() not in before]
    if "FINISHED" not in result or not new:
        raise InputError(path, f"Blender's importer created nothing (result {sorted(result)})")
    for obj in new:  # make sure they live in our collection only
        if obj.name not in collection.objects:
            collection.objects.link(obj)
        for c in list(obj.users_collection):
            if c != collection:
                c.objects.unlink(obj)
    return new


# ----------------------------------------------------------------------------------------------
# Cameras


def _blender_message(e: Exception) -> str:
    """Blender's RuntimeError text without its 'Error: ' prefix."""
    return str(e).strip().removeprefix("Error: ").strip()


def _load_image(path: Path) -> Any:
    try:
        img = bpy.data.images.load(str(path), check_existing=True)
    except RuntimeError as e:
        raise InputError(path, f"Blender cannot load the image ({_blender_message(e)})") from None
    if img.size[0] == 0 or img.size[1] == 0:  # loads lazily: size 0 = undecodable file
        raise InputError(path, "not a readable image")
    return img


def _scene_size(views: Sequence[ViewSpec]) -> tuple[int, int, float]:
    """The most common (W, H, fx/fy) among the views: what the scene's render settings get."""
    keys = Counter((v.width, v.height, round(float(v.K[0, 0] / v.K[1, 1]), 9)) for v in views)
    return keys.most_common(1)[0][0]


def create_cameras(
    context: bpy.types.Context,
    views: Sequence[ViewSpec],
    collection: Any,
    options: ImportOptions,
    display_size: float,
    source: str,
    set_scene: bool,
) -> tuple[list[Any], list[Any], list[str]]:
    """Camera objects for ``views`` in ``collection``; returns (cameras, other objects, warnings)."""
    scene = context.scene
    warnings = []
    cams, extra = [], []
    scene_key = _scene_size(views) if views else None
    scene_set = not set_scene
    mismatched = 0
    for v in views:
        data = bpy.data.cameras.new(v.name)
        obj = bpy.data.objects.new(v.name, data)
        collection.objects.link(obj)
        key = (v.width, v.height, round(float(v.K[0, 0] / v.K[1, 1]), 9))
        use_scene = not scene_set and key == scene_key
        set_camera_K_c2w(
            obj, scene if use_scene else None, v.K, transform_c2w(v.c2w, options), v.width, v.height
        )
        scene_set = scene_set or use_scene
        if key != scene_key:
            mismatched += 1
        data.display_size = display_size
        if v.near > 0 and v.far > v.near:
            data.clip_start = max(1e-4, 0.5 * v.near * options.scale)
            data.clip_end = max(data.clip_start * 10, 2.0 * v.far * options.scale)
        obj["ns_K"] = np.asarray(v.K, dtype=float).reshape(-1).tolist()
        obj["ns_width"] = int(v.width)
        obj["ns_height"] = int(v.height)
        obj["ns_source"] = source
        if v.image is not None:
            img = _load_image(v.image)
            if options.images == "BACKGROUND":
                frusta.add_background_image(obj, img)
            elif options.images == "PLANE":
                extra.append(
                    frusta.create_image_plane(obj, v.K, v.width, v.height, img, collection)
                )
        cams.append(obj)
    if mismatched:
        W, H, _ = scene_key
        warnings.append(
            f"{mismatched} of {len(views)} views differ in size or pixel aspect from the scene's "
            f"{W}x{H}: look through them only after setting the resolution from their ns_width/ns_height"
        )
    return cams, extra, warnings


# ----------------------------------------------------------------------------------------------
# The one import path every format goes through


def _unique_collection_name(base: str) -> str:
    base = base[:50] or "import"
    name, n = base, 1
    while name in bpy.data.collections:
        n += 1
        name = f"{base} {n}"
    return name


def import_scene_spec(
    context: bpy.types.Context, spec: SceneSpec, options: ImportOptions
) -> ImportResult:
    """Create ``spec`` in Blender, all or nothing."""
    options.validate()
    with all_or_nothing(context):
        scene = context.scene
        coll = bpy.data.collections.new(_unique_collection_name(spec.name))
        scene.collection.children.link(coll)
        result = ImportResult(collection=coll, warnings=list(spec.warnings))
        A = world_transform(options)
        if options.import_mesh:
            for m in spec.meshes:
                new = import_mesh_file(context, m.path, coll)
                M = Matrix((A @ m.matrix).tolist())
                for obj in new:
                    if obj.parent is None:
                        obj.matrix_world = M @ obj.matrix_world
                result.meshes += new
        all_views = spec.all_views()
        centres = np.array([transform_c2w(v.c2w, options)[:3, 3] for v in all_views]).reshape(-1, 3)
        context.view_layer.update()  # matrix_world of the meshes, for their bounds
        bounds = frusta.object_world_bounds(result.meshes)
        size = frusta.frustum_display_size(centres, bounds, options.frustum_factor)
        result.display_size = size
        source = str(spec.source)
        groups = [("", spec.views), *spec.groups.items()]
        set_scene = options.set_resolution
        for group, views in groups:
            if not views:
                continue
            target = coll
            if group:
                target = bpy.data.collections.new(f"{coll.name} {group}")
                coll.children.link(target)
            cams, extra, warnings = create_cameras(
                context, views, target, options, size, source, set_scene
            )
            set_scene = False  # one group decides the scene's resolution
            result.cameras += cams
            result.objects += extra
            result.warnings += warnings
        if options.renderable_frusta and all_views:
            cams = [(v.K, transform_c2w(v.c2w, options), v.width, v.height) for v in all_views]
            depths = [frusta.frame_depth(size, v.K, v.width) for v in all_views]
            result.objects.append(
                frusta.create_frusta_object(f"{coll.name} frusta", cams, depths, coll, 0.04 * size)
            )
        result.objects = result.meshes + result.cameras + result.objects
        if not result.objects:
            raise InputError(spec.source, "nothing to import (no mesh and no views)")
    return result


# ----------------------------------------------------------------------------------------------
# Public entry points (what operators, scripts and tests call)


def _opts(options: ImportOptions | None, **overrides: Any) -> ImportOptions:
    o = dataclasses.replace(options, **overrides) if options else ImportOptions(**overrides)
    o.validate()
    return o


def import_bundle(
    path: str | os.PathLike[str],
    context: bpy.types.Context | None = None,
    options: ImportOptions | None = None,
) -> ImportResult:
    """A reconstruction bundle (folder or bundle.json): its mesh and its source views."""
    options = _opts(options)
    spec = formats.read_bundle_spec(
        path, want_images=options.want_images, textured=options.textured
    )
    return import_scene_spec(context or bpy.context, spec, options)


def import_dataset_instance(
    path: str | os.PathLike[str],
    context: bpy.types.Context | None = None,
    options: ImportOptions | None = None,
) -> ImportResult:
    """A dataset instance folder (cameras.json + mesh.ply placed with its loc/scale)."""
    options = _opts(options)
    spec = formats.read_instance_spec(path, want_images=options.want_images)
    return import_scene_spec(context or bpy.context, spec, options)


def import_nerf_transforms(
    path: str | os.PathLike[str],
    context: bpy.types.Context | None = None,
    options: ImportOptions | None = None,
) -> ImportResult:
    """A NeRF/nerfstudio/instant-ngp transforms.json (or a folder of transforms_<split>.json);
    the files it names must lie inside ``options.file_root`` (default: its own folder)."""
    options = _opts(options)
    spec = formats.read_nerf_spec(
        path, want_images=options.want_images, root=options.file_root or None
    )
    return import_scene_spec(context or bpy.context, spec, options)


def import_srn_folder(
    path: str | os.PathLike[str],
    context: bpy.types.Context | None = None,
    options: ImportOptions | None = None,
) -> ImportResult:
    """An SRN instance folder (intrinsics.txt, pose/*.txt, rgb/*.png)."""
    options = _opts(options)
    spec = formats.read_srn_spec(path, want_images=options.want_images)
    return import_scene_spec(context or bpy.context, spec, options)


IMPORTERS = {
    "BUNDLE": import_bundle,
    "INSTANCE": import_dataset_instance,
    "NERF": import_nerf_transforms,
    "SRN": import_srn_folder,
}
