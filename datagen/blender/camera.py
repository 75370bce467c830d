"""Blender cameras <-> (K, c2w), through :mod:`datagen.conventions` (the one implementation)."""

from __future__ import annotations

from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from .. import conventions as cv


def read_blender_camera(cam_obj: Any, scene: Any) -> cv.BlenderCamera:
    """The intrinsics-relevant settings of camera object ``cam_obj`` rendered by ``scene``."""
    data, r = cam_obj.data, scene.render
    if data.type != "PERSP":
        raise ValueError(
            f"camera {cam_obj.name!r} is {data.type}; only perspective cameras have a K"
        )
    return cv.BlenderCamera(
        lens=data.lens,
        sensor_width=data.sensor_width,
        sensor_height=data.sensor_height,
        sensor_fit=data.sensor_fit,
        shift_x=data.shift_x,
        shift_y=data.shift_y,
        resolution_x=r.resolution_x,
        resolution_y=r.resolution_y,
        resolution_percentage=r.resolution_percentage,
        pixel_aspect_x=r.pixel_aspect_x,
        pixel_aspect_y=r.pixel_aspect_y,
    )


def camera_K_c2w(cam_obj: Any, scene: Any) -> tuple[np.ndarray, np.ndarray, int, int]:
    """``(K, c2w, W, H)`` of a Blender camera, c2w in the OpenCV convention from ``matrix_world``."""
    K, W, H = cv.blender_to_K(read_blender_camera(cam_obj, scene))
    c2w = cv.matrix_world_to_c2w(np.array(cam_obj.matrix_world))
    return K, c2w, W, H


def apply_blender_camera(cam_data: Any, scene: Any | None, bc: cv.BlenderCamera) -> None:
    """Write ``bc`` into camera data (and the scene's render resolution when ``scene`` is given)."""
    cam_data.type = "PERSP"
    cam_data.lens_unit = "MILLIMETERS"
    cam_data.sensor_fit = bc.sensor_fit
    cam_data.sensor_width = bc.sensor_width
    cam_data.sensor_height = bc.sensor_height
    cam_data.lens = bc.lens
    cam_data.shift_x = bc.shift_x
    cam_data.shift_y = bc.shift_y
    if scene is not None:
        r = scene.render
        r.resolution_x = bc.resolution_x
        r.resolution_y = bc.resolution_y
        r.resolution_percentage = bc.resolution_percentage
        r.pixel_aspect_x = bc.pixel_aspect_x
        r.pixel_aspect_y = bc.pixel_aspect_y


def set_camera_K_c2w(
    cam_obj: Any, scene: Any | None, K: np.ndarray, c2w: np.ndarray, width: int, height: int
) -> None:
    """Pose ``cam_obj`` at OpenCV ``c2w`` with intrinsics exactly ``K`` at ``width`` x ``height``.

    The camera is unparented first so that ``matrix_world`` is the pose. Resolution and pixel
    aspect are scene settings in Blender: pass the scene that renders the view (or None to leave
    it alone, e.g. for imported cameras that only show frusta).
    """
    apply_blender_camera(cam_obj.data, scene, cv.K_to_blender(K, width, height))
    cam_obj.parent = None
    cam_obj.matrix_world = Matrix(cv.c2w_to_matrix_world(cv.check_c2w(c2w)).tolist())


def new_camera(name: str, collection: Any | None = None) -> Any:
    data = bpy.data.cameras.new(name)
    obj = bpy.data.objects.new(name, data)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj
