"""Our K and c2w put points exactly where Blender's own projection puts them (bpy 4.5 and 5.0)."""

import bpy  # the Blender-side suite always has bpy (scripts/test.sh): without it, it must fail
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Matrix, Vector

from datagen import conventions as cv
from datagen.blender import camera as bcam


@pytest.fixture()
def scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def blender_pixels(scene, cam_obj, points: np.ndarray) -> np.ndarray:
    W = int(scene.render.resolution_x * scene.render.resolution_percentage / 100)
    H = int(scene.render.resolution_y * scene.render.resolution_percentage / 100)
    ndc = np.array([tuple(world_to_camera_view(scene, cam_obj, Vector(p))) for p in points])
    return cv.blender_ndc_to_pixels(ndc[:, :2], W, H), ndc[:, 2]


def random_points_in_view(K, c2w, W, H, rng, n=50) -> np.ndarray:
    uv = rng.uniform([0, 0], [W, H], (n, 2))
    depth = rng.uniform(0.5, 20, n)
    rays = np.linalg.inv(K) @ np.c_[uv, np.ones(n)].T
    pc = (rays * depth).T
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def random_blender_camera(rng) -> cv.BlenderCamera:
    return cv.BlenderCamera(
        lens=float(rng.uniform(15, 120)),
        sensor_width=float(rng.uniform(10, 50)),
        sensor_height=float(rng.uniform(10, 50)),
        sensor_fit=str(rng.choice(cv.SENSOR_FITS)),
        shift_x=float(rng.uniform(-0.4, 0.4)),
        shift_y=float(rng.uniform(-0.4, 0.4)),
        # Multiples of 4 so that resolution x percentage is a whole number of pixels: Blender renders
        # int(res * pct / 100) pixels, but world_to_camera_view normalises by the unrounded frame,
        # so with fractional sizes the two disagree by design (docs/CONVENTIONS.md).
        resolution_x=int(rng.integers(8, 300)) * 4,
        resolution_y=int(rng.integers(8, 300)) * 4,
        resolution_percentage=int(rng.choice([25, 50, 75, 100])),
        pixel_aspect_x=float(rng.choice([1.0, rng.uniform(1, 2.5)])),
        pixel_aspect_y=float(rng.choice([1.0, rng.uniform(1, 2.5)])),
    )


def random_pose(rng) -> np.ndarray:
    eye = rng.uniform(-4, 4, 3)
    return cv.look_at(
        eye, rng.uniform(-0.5, 0.5, 3), up=(0, 0, 1) if rng.random() < 0.8 else (0, 1, 0)
    )


def test_blender_to_K_matches_world_to_camera_view(scene) -> None:
    """Settings chosen on the Blender side: our K and c2w must reproduce Blender's projection."""
    rng = np.random.default_rng(1)
    cam = bcam.new_camera("cam")
    scene.camera = cam
    worst = 0.0
    for _ in range(60):
        bc = random_blender_camera(rng)
        bcam.apply_blender_camera(cam.data, scene, bc)
        cam.matrix_world = Matrix(cv.c2w_to_matrix_world(random_pose(rng)).tolist())
        bpy.context.view_layer.update()
        K, c2w, W, H = bcam.camera_K_c2w(cam, scene)
        pts = random_points_in_view(K, c2w, W, H, rng)
        ours, z = cv.project(pts, K, c2w)
        theirs, z_blender = blender_pixels(scene, cam, pts)
        worst = max(worst, float(np.abs(ours - theirs).max()))
        np.testing.assert_allclose(z, z_blender, rtol=1e-4)
    assert worst < 1e-3, f"max pixel error {worst}"


@pytest.mark.parametrize(
    "case",
    [
        dict(resolution_x=480, resolution_y=640, sensor_fit="AUTO"),  # portrait, AUTO fit
        dict(resolution_x=640, resolution_y=480, sensor_fit="VERTICAL", sensor_height=18.0),
        dict(resolution_x=300, resolution_y=200, shift_x=0.2, shift_y=-0.15),
        dict(resolution_x=300, resolution_y=200, pixel_aspect_x=1.0, pixel_aspect_y=1.7),
        dict(resolution_x=300, resolution_y=500, pixel_aspect_x=2.0, sensor_fit="AUTO"),
        dict(resolution_x=1000, resolution_y=700, resolution_percentage=30, shift_x=-0.3),
    ],
)
def test_K_to_blender_places_points_where_we_project_them(scene, case) -> None:
    """K chosen on our side (from the named awkward cases), written into Blender, read back by
    Blender's own projection."""
    rng = np.random.default_rng(len(str(case)))
    K, W, H = cv.blender_to_K(cv.BlenderCamera(**case))
    c2w = random_pose(rng)
    cam = bcam.new_camera("cam")
    bcam.set_camera_K_c2w(cam, scene, K, c2w, W, H)
    bpy.context.view_layer.update()
    pts = random_points_in_view(K, c2w, W, H, rng)
    ours, _ = cv.project(pts, K, c2w)
    theirs, _ = blender_pixels(scene, cam, pts)
    assert np.abs(ours - theirs).max() < 1e-3
    K_back, c2w_back, W_back, H_back = bcam.camera_K_c2w(cam, scene)
    assert (W_back, H_back) == (W, H)
    np.testing.assert_allclose(K_back, K, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(c2w_back, c2w, atol=1e-5)
