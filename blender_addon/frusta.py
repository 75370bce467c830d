"""Frustum sizing and geometry: how big to draw cameras, image planes, renderable frusta.

The math at the top is bpy-free; the functions that create Blender data are at the bottom.

Blender draws a perspective camera's frame at depth ``display_size * lens / sensor`` (half of
``display_size`` over half the fitted sensor, ``BKE_camera_view_frame_ex``). Our cameras use an
explicit HORIZONTAL fit with ``lens / sensor_width = fx / W`` (``conventions.K_to_blender``), so
the frame sits at ``depth = display_size * fx / W``: image planes are placed exactly there so they
fill the drawn frustum.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: Frustum size as a share of the typical camera-to-scene distance / of the mesh diagonal.
DIST_SHARE = 0.15
MESH_SHARE = 0.25


def frustum_display_size(
    camera_centres: np.ndarray, mesh_bounds: np.ndarray | None = None, factor: float = 1.0
) -> float:
    """A camera ``display_size`` that fits the scene: small against both the object (a quarter
    of its diagonal) and the camera-to-scene distance (so neighbouring frusta rarely overlap)."""
    c = np.asarray(camera_centres, dtype=np.float64).reshape(-1, 3)
    lengths = []
    centre = None
    if mesh_bounds is not None:
        lo, hi = np.asarray(mesh_bounds, dtype=np.float64)
        diag = float(np.linalg.norm(hi - lo))
        if diag > 0:
            lengths.append(MESH_SHARE * diag)
            centre = (lo + hi) / 2
    if len(c) >= 2 or (len(c) == 1 and centre is not None):
        if centre is None:
            centre = c.mean(axis=0)
        d = float(np.median(np.linalg.norm(c - centre, axis=1)))
        if d > 0:
            lengths.append(DIST_SHARE * d)
    size = min(lengths) if lengths else 1.0
    return max(size * factor, 1e-4)


def frame_depth(display_size: float, K: np.ndarray, width: int) -> float:
    """Depth (along the optical axis) at which Blender draws the camera frame."""
    return float(display_size * K[0, 0] / width)


def image_corners_camera(K: np.ndarray, width: int, height: int, depth: float) -> np.ndarray:
    """(4, 3) OpenCV camera-frame corners of the image rectangle at planar ``depth``, in the
    order top-left, top-right, bottom-right, bottom-left (pixel edges, not centres)."""
    uv = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, np.full(4, depth)], axis=1)


def frusta_geometry(
    cameras: Sequence[tuple[np.ndarray, np.ndarray, int, int]], depths: Sequence[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame pyramids for ``(K, c2w, W, H)`` cameras: vertices (5N, 3), triangle side
    faces (4N, 3) and image-rectangle quads (N, 4). Vertex 5i is camera i's centre."""
    verts, tris, quads = [], [], []
    for i, ((K, c2w, W, H), depth) in enumerate(zip(cameras, depths, strict=True)):
        corners = image_corners_camera(K, W, H, depth)
        R, t = np.asarray(c2w)[:3, :3], np.asarray(c2w)[:3, 3]
        verts.append(np.vstack([t, corners @ R.T + t]))
        b = 5 * i
        tris += [[b, b + 1, b + 2], [b, b + 2, b + 3], [b, b + 3, b + 4], [b, b + 4, b + 1]]
        quads.append([b + 1, b + 2, b + 3, b + 4])
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 4), int)
    return np.vstack(verts), np.asarray(tris, int), np.asarray(quads, int)


def bounds_of(points: np.ndarray) -> np.ndarray | None:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return None
    return np.stack([p.min(axis=0), p.max(axis=0)])


# ----------------------------------------------------------------------------------------------
# Blender data (bpy imported lazily so the math above stays importable without Blender)


def object_world_bounds(objects: Sequence[Any]) -> np.ndarray | None:
    """World-space axis-aligned bounds of objects' bounding boxes (None when there are none)."""
    pts = []
    for obj in objects:
        if getattr(obj, "type", None) not in (
            "MESH",
            "CURVE",
            "POINTCLOUD",
            "CURVES",
            "FONT",
            "SURFACE",
        ):
            continue
        M = np.array(obj.matrix_world)
        bb = np.array([tuple(c) for c in obj.bound_box], dtype=np.float64)
        pts.append(bb @ M[:3, :3].T + M[:3, 3])
    return bounds_of(np.vstack(pts)) if pts else None


def _emission_material(name: str, image: Any) -> Any:
    """Unlit, alpha-respecting material that shows ``image`` (Cycles, EEVEE; Workbench shows it in
    Texture colour mode)."""
    import bpy

    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # 4.x: node trees are opt-in (5.0 always has one)
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Closest"  # show the data's pixels as they are
    emit = nt.nodes.new("ShaderNodeEmission")
    transparent = nt.nodes.new("ShaderNodeBsdfTransparent")
    mix = nt.nodes.new("ShaderNodeMixShader")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(tex.outputs["Color"], emit.inputs["Color"])
    nt.links.new(tex.outputs["Alpha"], mix.inputs["Fac"])
    nt.links.new(transparent.outputs[0], mix.inputs[1])
    nt.links.new(emit.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], out.inputs["Surface"])
    return mat


def create_image_plane(
    cam_obj: Any, K: np.ndarray, width: int, height: int, image: Any, collection: Any
) -> Any:
    """A textured quad filling the camera's drawn frame, parented to the camera (it follows the
    camera when the user moves it)."""
    import bpy

    depth = frame_depth(cam_obj.data.display_size, K, width)
    corners = image_corners_camera(K, width, height, depth) * np.array(
        [1.0, -1.0, -1.0]
    )  # OpenCV -> Blender camera
    name = f"{cam_obj.name} image"
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(corners.tolist(), [], [[3, 2, 1, 0]])  # counter-clockwise seen from the camera
    uv = mesh.uv_layers.new(name="UVMap")
    # loop order 3, 2, 1, 0 = bottom-left, bottom-right, top-right, top-left
    uv.data.foreach_set("uv", [0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0])
    mesh.materials.append(_emission_material(name, image))
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    obj.parent = cam_obj  # matrix_parent_inverse stays identity: vertices are in camera space
    obj.hide_select = True
    return obj


def add_background_image(cam_obj: Any, image: Any, alpha: float = 0.6) -> None:
    bg = cam_obj.data.background_images.new()
    bg.image = image
    bg.alpha = alpha
    cam_obj.data.show_background_images = True


def create_frusta_object(
    name: str,
    cameras: Sequence[tuple[np.ndarray, np.ndarray, int, int]],
    depths: Sequence[float],
    collection: Any,
    thickness: float,
    color: tuple[float, float, float, float] = (1.0, 0.45, 0.05, 1.0),
) -> Any:
    """One mesh object of all frustum pyramids with a Wireframe modifier, so that frusta show up
    in *rendered* images too (camera objects themselves never render)."""
    import bpy

    verts, tris, _ = frusta_geometry(cameras, depths)
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts.tolist(), [], tris.tolist())
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = color  # Workbench (Material colour) and the viewport
    if mat.node_tree is None:
        mat.use_nodes = True
    bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is not None:  # Cycles
        bsdf.inputs["Base Color"].default_value = color
        if "Emission Color" in bsdf.inputs:
            bsdf.inputs["Emission Color"].default_value = color
            bsdf.inputs["Emission Strength"].default_value = 1.0
    mesh.materials.append(mat)
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    mod = obj.modifiers.new("frustum edges", "WIREFRAME")
    mod.thickness = thickness
    mod.use_replace = True
    mod.use_even_offset = False
    return obj
