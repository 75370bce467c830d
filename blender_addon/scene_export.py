"""Headless scene export: reconstruction bundles -> a fresh scene -> a .blend file and an overview
PNG showing the meshes and the camera frusta.

Camera objects never show up in renders, so the frusta are also built as one wireframe mesh
(``ImportOptions.renderable_frusta``). The overview camera looks at the bounding sphere of
everything imported from above and to the side.

Command line (documented in docs/ADDON.md), with a Python that has the ``bpy`` module::

    .venv/bin/python blender_addon/cli.py export-scene BUNDLE [BUNDLE ...] \\
        --blend out/scene.blend --png out/scene.png [--zip build/neural_scenes-0.1.0.zip]

or, in a script that already installed/enabled the extension::

    from bl_ext.user_default.neural_scenes.blender_addon import scene_export
    scene_export.export_scene(["out/bundle"], blend_path="out/scene.blend", png_path="out/scene.png")
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import bpy
import numpy as np

from ..datagen import conventions as cv
from ..datagen.blender.camera import set_camera_K_c2w
from . import frusta
from .importers import ImportOptions, import_bundle

ENGINES = {"WORKBENCH": "BLENDER_WORKBENCH", "CYCLES": "CYCLES"}
MESH_COLOR = (0.75, 0.75, 0.78, 1.0)
FRUSTUM_COLOR = (1.0, 0.45, 0.05, 1.0)
BACKGROUND = (0.02, 0.02, 0.025)  # linear; dark, so grey meshes and orange frusta stand out
#: Frustum edges at least this many pixels thick in the overview picture.
MIN_EDGE_PX = 1.5


def overview_c2w(bounds: np.ndarray, fov_deg: float, aspect: float) -> tuple[np.ndarray, float, float]:
    """An OpenCV c2w looking at the bounds' centre from above/aside, far enough that the bounding
    sphere fits the narrower field of view. Returns (c2w, distance, radius)."""
    lo, hi = np.asarray(bounds, dtype=np.float64)
    centre = (lo + hi) / 2
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
    fov_x = np.deg2rad(fov_deg)
    fov_min = min(fov_x, 2 * np.arctan(np.tan(fov_x / 2) / aspect))
    dist = 1.1 * radius / np.sin(fov_min / 2)
    direction = np.array([1.0, -1.2, 0.8])
    direction /= np.linalg.norm(direction)
    return cv.look_at(centre + dist * direction, centre, up=(0.0, 0.0, 1.0)), dist, radius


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
        shading.color_type = "OBJECT"  # per-object colours: grey meshes, orange frusta
        shading.show_cavity = False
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
) -> dict[str, Any]:
    """Import ``bundles`` (each: mesh + source cameras) into a fresh scene; save ``blend_path``
    and render ``png_path`` (either may be None). Returns a summary dict.

    ``fresh`` empties the file first (``wm.read_homefile(use_empty=True)``, which keeps add-ons
    enabled). The saved .blend keeps the resolution of the imported views, so looking through an
    imported camera shows exactly its view; the PNG is rendered at ``resolution``.
    """
    if not bundles:
        raise ValueError("give at least one bundle")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {sorted(ENGINES)}, got {engine!r}")
    W, H = (int(x) for x in resolution)
    if fresh:
        bpy.ops.wm.read_homefile(use_empty=True)
    context = bpy.context
    scene = context.scene
    options = dataclasses.replace(options or ImportOptions(), renderable_frusta=True)
    results = [import_bundle(b, context, options) for b in bundles]
    view_res = (scene.render.resolution_x, scene.render.resolution_y, scene.render.pixel_aspect_x, scene.render.pixel_aspect_y)

    for res in results:
        for obj in res.meshes:
            obj.color = MESH_COLOR
        for obj in res.objects:
            if obj.name.endswith(" frusta"):
                obj.color = FRUSTUM_COLOR
    context.view_layer.update()
    objs = [o for r in results for o in r.objects]
    centres = np.array([np.array(c.matrix_world)[:3, 3] for r in results for c in r.cameras]).reshape(-1, 3)
    mesh_bounds = frusta.object_world_bounds(objs)
    pts = [centres] + ([mesh_bounds] if mesh_bounds is not None else [])
    bounds = frusta.bounds_of(np.vstack(pts))
    if bounds is None:
        raise ValueError("nothing was imported to look at")

    overview = bpy.data.collections.new("ns overview")
    scene.collection.children.link(overview)
    cam = bpy.data.objects.new("ns overview camera", bpy.data.cameras.new("ns overview camera"))
    overview.objects.link(cam)
    c2w, dist, radius = overview_c2w(bounds, 50.0, W / H)
    K = cv.K_from_fov(50.0, W, H)
    set_camera_K_c2w(cam, scene, K, c2w, W, H)
    # Thin frustum edges vanish in a small picture: thicken them to a pixel or two at the centre.
    min_thickness = MIN_EDGE_PX * dist / K[0, 0]
    for obj in objs:
        for mod in obj.modifiers:
            if mod.type == "WIREFRAME":
                mod.thickness = max(mod.thickness, min_thickness)
    cam.data.clip_start = max(1e-3, (dist - 2 * radius) * 0.5)
    cam.data.clip_end = dist + 4 * radius
    scene.camera = cam
    _add_lighting(scene, overview)

    summary: dict[str, Any] = {
        "bundles": [str(b) for b in bundles],
        "collections": [r.collection.name for r in results],
        "cameras": sum(len(r.cameras) for r in results),
        "meshes": sum(len(r.meshes) for r in results),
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
    )
    print(json.dumps(summary, indent=2))
    return 0
