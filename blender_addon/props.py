"""Property definitions shared by the panel's scene settings and the operators.

The operators' properties are the source of truth (headless callers pass them directly); the
panel keeps the user's choices in ``Scene.neural_scenes`` and copies them into the operator it
calls (:func:`copy_into`). One factory per group keeps the two definitions from drifting apart.
"""

from __future__ import annotations

from typing import Any

import bpy

from .importers import ImportOptions
from .selection_dataset import SelectionRenderSettings

METHODS = (
    ("AUTO", "From checkpoint", "Let core read the method from the checkpoint (no --method flag)"),
    ("onet", "ONet", "Occupancy Networks"),
    ("convonet", "ConvONet", "Convolutional Occupancy Networks"),
    ("sap", "SAP", "Shape As Points: Poisson surfacing by optimisation, no checkpoint needed"),
    ("srn", "SRN", "Scene Representation Networks"),
)
#: Methods that reconstruct without a trained model (core's MethodSpec.needs_training False).
TRAINING_FREE = ("sap",)
MODES = (
    (
        "AUTO",
        "Auto",
        "Wait for the job in background mode (no event loop), else run it asynchronously",
    ),
    ("WAIT", "Wait", "Block until the job ends (scripts)"),
    ("ASYNC", "Async", "Return at once; a timer polls the job (call runner.tick() headless)"),
)


def import_option_props() -> dict[str, Any]:
    d = ImportOptions()
    return {
        "up_axis": bpy.props.EnumProperty(
            name="Up axis",
            description="The file's up axis (Y-up data is rotated to Blender's Z up)",
            items=(
                ("Z", "Z up", "Blender / the project's convention"),
                ("Y", "Y up", "ShapeNet / glTF style"),
            ),
            default=d.up_axis,
        ),
        "scale": bpy.props.FloatProperty(
            name="Scale",
            description="Uniform scale of meshes and camera positions",
            default=d.scale,
            min=1e-6,
            soft_max=100.0,
        ),
        "images": bpy.props.EnumProperty(
            name="Images",
            description="Show each view's RGB image",
            items=(
                ("NONE", "None", "Cameras only"),
                (
                    "BACKGROUND",
                    "Background",
                    "Camera background images (seen when looking through a camera)",
                ),
                ("PLANE", "Planes", "Textured planes inside the frusta"),
            ),
            default=d.images,
        ),
        "frustum_factor": bpy.props.FloatProperty(
            name="Frustum size",
            description="Multiplies the automatic frustum display size",
            default=d.frustum_factor,
            min=1e-3,
            soft_max=10.0,
        ),
        "set_resolution": bpy.props.BoolProperty(
            name="Set resolution",
            description="Set the scene's resolution from the views (exact intrinsics)",
            default=d.set_resolution,
        ),
        "import_mesh": bpy.props.BoolProperty(
            name="Mesh", description="Import the mesh too", default=d.import_mesh
        ),
        "textured": bpy.props.BoolProperty(
            name="Textured",
            description="Bundles: import the textured mesh (mesh.obj / mesh.glb) when there is one",
            default=d.textured,
        ),
        "renderable_frusta": bpy.props.BoolProperty(
            name="Renderable frusta",
            description="Also build a wireframe mesh of the frusta that shows in renders",
            default=d.renderable_frusta,
        ),
    }


def mode_prop() -> Any:
    return bpy.props.EnumProperty(name="Mode", items=MODES, default="AUTO")


def dataset_props() -> dict[str, Any]:
    return {
        "out": bpy.props.StringProperty(
            name="Output", description="Dataset folder to write", subtype="DIR_PATH", default=""
        ),
        "classes": bpy.props.StringProperty(
            name="Classes", description="Comma-separated datagen classes", default="chair"
        ),
        "instances": bpy.props.IntProperty(
            name="Instances", description="Instances per class", default=2, min=1
        ),
        "views": bpy.props.IntProperty(
            name="Views", description="Views per instance", default=24, min=1
        ),
        "resolution": bpy.props.IntProperty(
            name="Resolution", description="Square image size, pixels", default=128, min=8
        ),
        "samples": bpy.props.IntProperty(
            name="Samples", description="Cycles samples per pixel", default=16, min=1
        ),
        "seed": bpy.props.IntProperty(name="Seed", description="Root seed", default=0, min=0),
    }


def selection_props() -> dict[str, Any]:
    d = SelectionRenderSettings()
    return {
        "out": bpy.props.StringProperty(
            name="Output",
            description="Dataset folder (created or added to)",
            subtype="DIR_PATH",
            default="",
        ),
        "class_name": bpy.props.StringProperty(name="Class", default="selection"),
        "instance_name": bpy.props.StringProperty(
            name="Instance", description="Empty: the active object's name", default=""
        ),
        "views": bpy.props.IntProperty(name="Views", default=d.views, min=0),
        "resolution": bpy.props.IntProperty(name="Resolution", default=d.resolution, min=8),
        "samples": bpy.props.IntProperty(name="Samples", default=d.samples, min=1),
        "seed": bpy.props.IntProperty(name="Seed", default=d.seed, min=0),
        "fov": bpy.props.FloatProperty(
            name="Field of view",
            description="Horizontal, degrees",
            default=d.fov,
            min=1.0,
            max=169.0,
        ),
        "sampler": bpy.props.EnumProperty(
            name="Views from",
            items=(
                ("sphere", "Sphere", ""),
                ("hemisphere", "Upper hemisphere", ""),
                ("random", "Random", ""),
            ),
            default=d.sampler,
        ),
        "distance": bpy.props.FloatProperty(
            name="Distance",
            description="Multiple of the distance that just fits the object",
            default=d.distance,
            min=0.1,
        ),
        "depth_normals": bpy.props.BoolProperty(name="Depth and normals", default=d.depth_normals),
    }


def reconstruct_props() -> dict[str, Any]:
    return {
        "method": bpy.props.EnumProperty(name="Method", items=METHODS, default="AUTO"),
        "source": bpy.props.EnumProperty(
            name="Input",
            items=(
                ("DATASET", "Dataset instance", "An instance of a dataset on disk"),
                (
                    "SELECTION",
                    "Selection",
                    "The selected objects, written to a temporary dataset instance first",
                ),
            ),
            default="DATASET",
        ),
        "checkpoint": bpy.props.StringProperty(name="Checkpoint", subtype="FILE_PATH", default=""),
        "model": bpy.props.StringProperty(
            name="Shipped model",
            description=(
                "A trained model that ships with the project, used instead of Checkpoint "
                "(e.g. convonet-objects; 'python -m core models' lists them)"
            ),
            default="",
        ),
        "dataset": bpy.props.StringProperty(name="Dataset", subtype="DIR_PATH", default=""),
        "instance": bpy.props.StringProperty(
            name="Instance", description="<class>/<instance>", default=""
        ),
        "out": bpy.props.StringProperty(
            name="Bundle folder",
            description="Empty: a new temporary folder",
            subtype="DIR_PATH",
            default="",
        ),
        "options": bpy.props.StringProperty(
            name="Options",
            description=(
                "Space-separated KEY=VALUE settings passed to core as -o (e.g. grids=32,64 "
                "steps=100,50 for SAP, threshold=0.3)"
            ),
            default="",
        ),
        "device": bpy.props.StringProperty(
            name="Device", description="Passed as --device (empty: core's default)", default=""
        ),
        "selection_views": bpy.props.IntProperty(
            name="Selection views",
            description="Views rendered of the selection for image-based methods (0: point cloud only)",
            default=0,
            min=0,
        ),
    }


def _annotate(cls: type, props: dict[str, Any], prefix: str = "") -> type:
    cls.__annotations__ = {
        **getattr(cls, "__annotations__", {}),
        **{prefix + k: v for k, v in props.items()},
    }
    return cls


class NS_SceneSettings(bpy.types.PropertyGroup):
    """The panel's fields (saved with the .blend file)."""

    import_kind: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Import",
        items=(
            ("BUNDLE", "Bundle", "A reconstruction bundle (bundle.json)"),
            ("INSTANCE", "Dataset instance", "A dataset instance folder (cameras.json + mesh.ply)"),
            ("NERF", "NeRF transforms", "transforms.json (NeRF / nerfstudio / instant-ngp)"),
            ("SRN", "SRN folder", "intrinsics.txt + pose/ + rgb/"),
        ),
        default="BUNDLE",
    )


_annotate(NS_SceneSettings, import_option_props(), "imp_")
_annotate(NS_SceneSettings, dataset_props(), "ds_")
_annotate(NS_SceneSettings, selection_props(), "sel_")
_annotate(NS_SceneSettings, reconstruct_props(), "rc_")


def copy_into(op_props: Any, settings: Any, prefix: str, names: dict[str, Any]) -> None:
    """Fill an operator's properties from the scene settings (panel buttons)."""
    for k in names:
        setattr(op_props, k, getattr(settings, prefix + k))


def import_options_from(props: Any) -> ImportOptions:
    return ImportOptions(**{k: getattr(props, k) for k in import_option_props()})


def selection_settings_from(props: Any) -> SelectionRenderSettings:
    names = (
        "views",
        "resolution",
        "samples",
        "seed",
        "fov",
        "sampler",
        "distance",
        "depth_normals",
    )
    return SelectionRenderSettings(**{k: getattr(props, k) for k in names})


_classes = (NS_SceneSettings,)


def register() -> None:
    for c in _classes:
        bpy.utils.register_class(c)
    bpy.types.Scene.neural_scenes = bpy.props.PointerProperty(type=NS_SceneSettings)


def unregister() -> None:
    del bpy.types.Scene.neural_scenes
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)


__all__ = [
    "METHODS",
    "MODES",
    "NS_SceneSettings",
    "copy_into",
    "dataset_props",
    "import_option_props",
    "import_options_from",
    "mode_prop",
    "reconstruct_props",
    "selection_props",
    "selection_settings_from",
]
