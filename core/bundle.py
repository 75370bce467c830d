"""Reconstruction bundles (``docs/DATASET_FORMAT.md``): what ``reconstruct`` hands the add-on.

::

    <bundle>/
      bundle.json    method, source (dataset, instance, checkpoint), config, metrics, files,
                     conventions, frame "world", versions, seed (datagen.bundle.bundle_json)
      mesh.ply       the reconstruction in the WORLD frame: canonical * scale + loc (Instance.frame)
      cameras.json   the source instance's views (same schema; image paths dropped, since the
                     images stay in the dataset)
      views/*.png    optional rendered views (image methods)
      preview.png    the mesh flat-shaded from a source view, beside that view's image

The bundle is assembled in a temporary sibling directory and renamed into place, with
``bundle.json`` written last inside it, so a reader never sees a half-written bundle.
Metrics are computed in the canonical object frame, as in the ONet/ConvONet evaluation code.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from datagen import conventions as cv
from datagen.bundle import bundle_json, is_bundle_dir, write_bundle_json
from datagen.dataset import (
    Dataset,
    Instance,
    View,
    atomic_instance_dir,
    atomic_write_bytes,
    check_replaceable,
    composite,
    write_cameras,
)
from datagen.provenance import versions

MESH = "mesh.ply"
CAMERAS = "cameras.json"
PREVIEW = "preview.png"


def to_world(mesh: Any, loc: np.ndarray, scale: float) -> Any:
    """A copy of a canonical-frame ``trimesh.Trimesh`` in the world frame (x * scale + loc)."""
    import trimesh

    vertices = cv.canonical_to_world(np.asarray(mesh.vertices, dtype=np.float64), loc, scale)
    return trimesh.Trimesh(vertices=vertices, faces=np.asarray(mesh.faces), process=False)


def json_safe(value: Any) -> Any:
    """Recursively turn numpy scalars into Python numbers and NaN/inf into None (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    return value


def _upscale(img: np.ndarray, min_size: int) -> np.ndarray:
    factor = max(1, math.ceil(min_size / max(1, min(img.shape[:2]))))
    return img.repeat(factor, axis=0).repeat(factor, axis=1) if factor > 1 else img


def render_preview(
    world_mesh: Any, instance: Instance, view_index: int = 0, min_size: int = 256
) -> np.ndarray:
    """(H, 2W + gap, 3) uint8: the world-frame mesh flat-shaded from source view ``view_index``
    beside that view's ground-truth image on white (grey where the view has no image)."""
    from core.texture import rasterize_mesh, shade_flat

    view: View = instance.views()[view_index]
    raster = rasterize_mesh(
        world_mesh.vertices, world_mesh.faces, view.K, view.c2w, view.width, view.height
    )
    render = shade_flat(world_mesh.vertices, world_mesh.faces, raster, view.c2w)
    if view.rgb is not None:
        gt = composite(instance.load_rgba(view_index))
    else:
        gt = np.full((view.height, view.width, 3), 0.5)
    gap = np.ones((view.height, max(2, view.width // 32), 3))
    both = np.concatenate([render, gap, gt], axis=1)
    return _upscale(np.clip(np.round(both * 255), 0, 255).astype(np.uint8), min_size)


def image_preview(
    views: dict[str, np.ndarray], instance: Instance, min_size: int = 256
) -> np.ndarray:
    """(H, 2W + gap, 3) uint8: the first rendered view beside its ground truth (when the view is
    named after a view index of the instance; grey otherwise)."""
    name = sorted(views)[0]
    img = np.clip(np.asarray(views[name], dtype=np.float64), 0.0, 1.0)
    n = len(instance.views())
    gt = (
        composite(instance.load_rgba(int(name)))
        if name.isdigit() and int(name) < n and instance.views()[int(name)].rgb is not None
        else np.full_like(img, 0.5)
    )
    if gt.shape != img.shape:
        gt = np.full_like(img, 0.5)
    gap = np.ones((img.shape[0], max(2, img.shape[1] // 32), 3))
    both = np.concatenate([img, gap, gt], axis=1)
    return _upscale(np.clip(np.round(both * 255), 0, 255).astype(np.uint8), min_size)


def png_bytes(img: np.ndarray) -> bytes:
    """(H, W, 3|4) uint8 (or float in [0, 1]) -> PNG bytes."""
    from PIL import Image

    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def source_views(instance: Instance) -> list[View]:
    """The instance's views without their image paths (the images are not copied)."""
    return [
        View(K=v.K, c2w=v.c2w, width=v.width, height=v.height, near=v.near, far=v.far)
        for v in instance.views()
    ]


def check_bundle_out(out_dir: str | os.PathLike[str], dataset: Dataset | None = None) -> Path:
    """``out_dir`` as a Path if a bundle may be written there: new, empty, or a bundle of ours,
    and neither inside nor around ``dataset``; else :class:`datagen.dataset.OutputError`."""
    inputs = (dataset.root,) if dataset is not None else ()
    return check_replaceable(out_dir, is_bundle_dir, "reconstruction bundle", inputs=inputs)


def write_bundle(
    out_dir: str | os.PathLike[str],
    *,
    method: str,
    dataset: Dataset,
    instance: Instance,
    mesh: Any,
    metrics: dict[str, Any],
    config: dict[str, Any],
    seed: int | None,
    extras: dict[str, Any] | None = None,
    source: dict[str, Any] | None = None,
    views: dict[str, np.ndarray] | None = None,
    preview_view: int = 0,
    extra_files: dict[str, bytes] | None = None,
) -> Path:
    """Write a bundle for one reconstructed instance; returns its directory.

    mesh: canonical-frame ``trimesh.Trimesh`` (moved to the world frame here, with loc and scale
    from the instance, ``Instance.frame``), or None for a method that produces
    images only (then ``views`` must hold some). metrics/config/extras: plain values (NaN
    becomes null).
    views: optional rendered images written to ``views/<name>.png``. extra_files: more files
    (relative path -> bytes) listed under their stem in ``files``. An existing ``out_dir`` is
    replaced only when it is a bundle (:func:`check_bundle_out`), once the new one is complete.
    """
    out_dir = check_bundle_out(out_dir, dataset)
    if mesh is None and not views:
        raise ValueError(f"{instance.id}: a bundle needs a mesh or rendered views")
    loc, scale = instance.frame()
    world = to_world(mesh, loc, scale) if mesh is not None else None
    with atomic_instance_dir(out_dir, is_bundle_dir, "reconstruction bundle") as tmp:
        files: dict[str, str] = {"cameras": CAMERAS}
        if world is not None:
            atomic_write_bytes(tmp / MESH, world.export(file_type="ply"))
            files["mesh"] = MESH
        write_cameras(tmp / CAMERAS, source_views(instance), extra={"source_instance": instance.id})
        if instance.views() and world is not None:
            atomic_write_bytes(
                tmp / PREVIEW, png_bytes(render_preview(world, instance, preview_view))
            )
            files["preview"] = PREVIEW
        elif views:
            atomic_write_bytes(tmp / PREVIEW, png_bytes(image_preview(views, instance)))
            files["preview"] = PREVIEW
        for name, img in (views or {}).items():
            rel = f"views/{name}.png"
            atomic_write_bytes(tmp / rel, png_bytes(img))
            files[f"view_{name}"] = rel
        for rel, data in (extra_files or {}).items():
            atomic_write_bytes(tmp / rel, data)
            files[Path(rel).stem] = rel
        doc = bundle_json(
            method=method,
            files=files,
            source={
                "dataset": str(dataset.root.resolve()),
                "instance": instance.id,
                "dataset_seed": dataset.seed,
                "loc": np.asarray(loc, dtype=float).tolist(),
                "scale": float(scale),
                **(source or {}),
            },
            config=json_safe(config),
            metrics=json_safe(metrics),
            versions=versions(),
            seed=seed,
            extra={"reconstruction": json_safe(extras or {})},
        )
        write_bundle_json(tmp, doc)
    return out_dir


# Files a textured export adds; a re-export replaces them.
TEXTURED_KEYS = ("mesh_glb", "mesh_obj", "mesh_mtl", "texture")


def write_textured_bundle(
    bundle: Any,
    dataset: Dataset,
    out_dir: str | os.PathLike[str],
    *,
    max_faces: int = 20_000,
    texture_size: int = 1024,
    depth_tolerance_px: float = 1.0,
    views: list[int] | None = None,
    progress: Any = None,
    visibility: str = "dataset",
) -> dict[str, Any]:
    """Texture a bundle's world-frame mesh from its source instance's views (see
    :mod:`core.texture`) and write a new bundle at ``out_dir``: the original files plus
    mesh.glb, mesh.obj, mesh.mtl, texture.png, and a "texture" record in bundle.json.

    bundle: a ``datagen.bundle.Bundle``. ``out_dir`` may be the bundle itself (replaced once
    the new one is complete). Returns {"faces", "coverage", "seconds", "files"}.
    """
    import trimesh

    from core.texture import load_view_images, texture_mesh, write_textured
    from datagen.dataset import DatasetError

    out_dir = check_bundle_out(out_dir, dataset)
    instance_id = bundle.source.get("instance")
    if not instance_id:
        raise DatasetError(
            bundle.root / "bundle.json", "source.instance is missing; cannot find the views"
        )
    instance = dataset.instance(instance_id)
    if bundle.mesh_path is None:
        raise DatasetError(
            bundle.root / "bundle.json",
            "the bundle has no mesh (its method renders images); nothing to texture",
        )
    try:
        mesh = trimesh.load(bundle.mesh_path, process=False, force="mesh")
    except Exception as e:
        raise DatasetError(bundle.mesh_path, f"not a readable mesh ({e})") from None
    if len(mesh.faces) == 0:
        raise DatasetError(bundle.mesh_path, "the mesh has no faces; nothing to texture")
    if progress:
        progress(0, 3, f"loading views of {instance_id}")
    images = load_view_images(instance, views)
    if not images:
        raise DatasetError(instance.path("cameras.json"), "no view has an rgb image to bake from")
    if progress:
        progress(1, 3, f"unwrapping and baking {len(mesh.faces)} faces")
    textured = texture_mesh(
        mesh.vertices,
        mesh.faces,
        images,
        max_faces=max_faces,
        size=texture_size,
        depth_tolerance_px=depth_tolerance_px,
        visibility=visibility,
    )
    # Read everything the new bundle copies before writing: out_dir may be the source bundle.
    kept = {k: rel for k, rel in bundle.files.items() if k not in TEXTURED_KEYS}
    data = {rel: bundle.file(k).read_bytes() for k, rel in kept.items()}
    with atomic_instance_dir(out_dir, is_bundle_dir, "reconstruction bundle") as tmp:
        for rel, content in data.items():
            atomic_write_bytes(tmp / rel, content)
        files = {**kept, **write_textured(textured.mesh, textured.bake.texture, tmp)}
        doc = dict(bundle.doc)
        doc["files"] = files
        doc["texture"] = json_safe(
            {
                "faces_in": textured.faces_in,
                "faces": len(textured.mesh.faces),
                "texture_size": texture_size,
                "views": len(images),
                "views_used": textured.bake.views_used,
                "coverage": textured.bake.stats.get("coverage"),
                "seconds": textured.seconds,
                "depth_tolerance_px": depth_tolerance_px,
                "visibility": visibility,
            }
        )
        doc["versions"] = versions(("xatlas", "fast_simplification"))
        write_bundle_json(tmp, doc)
    if progress:
        progress(3, 3, f"wrote {out_dir}")
    return {
        "faces": len(textured.mesh.faces),
        "coverage": float(textured.bake.stats.get("coverage", 0.0)),
        "seconds": textured.seconds,
        "files": files,
    }
