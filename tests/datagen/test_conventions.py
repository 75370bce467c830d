"""Round trips and properties of the camera/depth/normal conventions (numpy only)."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from datagen import conventions as cv


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def random_c2w(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.uniform(-5, 5, 3)
    return T


cameras = st.builds(
    cv.BlenderCamera,
    lens=st.floats(10, 200),
    sensor_width=st.floats(10, 50),
    sensor_height=st.floats(10, 50),
    sensor_fit=st.sampled_from(cv.SENSOR_FITS),
    shift_x=st.floats(-0.5, 0.5),
    shift_y=st.floats(-0.5, 0.5),
    resolution_x=st.integers(16, 1024),
    resolution_y=st.integers(16, 1024),
    resolution_percentage=st.integers(25, 100),
    pixel_aspect_x=st.floats(1, 3),
    pixel_aspect_y=st.floats(1, 3),
)


@settings(max_examples=300, deadline=None)
@given(cameras)
def test_blender_K_round_trip(cam: cv.BlenderCamera) -> None:
    K, W, H = cv.blender_to_K(cam)
    back = cv.K_to_blender(K, W, H)
    K2, W2, H2 = cv.blender_to_K(back)
    assert (W2, H2) == (W, H)
    np.testing.assert_allclose(K2, K, rtol=1e-9, atol=1e-9)
    assert back.sensor_fit == "HORIZONTAL"
    assert back.pixel_aspect_x >= 1 and back.pixel_aspect_y >= 1


def test_centred_camera_has_principal_point_at_half_size() -> None:
    K, W, H = cv.blender_to_K(cv.BlenderCamera(resolution_x=640, resolution_y=480))
    assert (W, H) == (640, 480)
    assert K[0, 2] == 320 and K[1, 2] == 240
    assert K[0, 0] == pytest.approx(50 / 36 * 640)


def test_auto_fit_portrait_uses_vertical_fit_with_sensor_width() -> None:
    # Portrait AUTO: the larger image side (height) spans sensor_width, not sensor_height.
    K, _, _ = cv.blender_to_K(cv.BlenderCamera(resolution_x=480, resolution_y=640, sensor_width=36))
    assert K[1, 1] == pytest.approx(50 / 36 * 640)


def test_resolution_percentage_scales_K() -> None:
    full, _, _ = cv.blender_to_K(cv.BlenderCamera(resolution_x=800, resolution_y=600, shift_x=0.1))
    half, W, H = cv.blender_to_K(
        cv.BlenderCamera(resolution_x=800, resolution_y=600, resolution_percentage=50, shift_x=0.1)
    )
    assert (W, H) == (400, 300)
    np.testing.assert_allclose(half[:2], full[:2] / 2)


@given(st.integers(0, 2**31))
def test_c2w_matrix_world_round_trip(seed: int) -> None:
    c2w = random_c2w(seed)
    mw = cv.c2w_to_matrix_world(c2w)
    np.testing.assert_allclose(cv.matrix_world_to_c2w(mw), c2w, atol=1e-12)
    # Blender cameras look along their local -Z: that must be OpenCV +Z.
    np.testing.assert_allclose(-mw[:3, 2], c2w[:3, 2], atol=1e-12)
    np.testing.assert_allclose(-mw[:3, 1], c2w[:3, 1], atol=1e-12)


def test_check_c2w_rejects_non_rigid() -> None:
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(cv.ConventionError, match="not a rigid"):
        cv.check_c2w(bad)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(cv.ConventionError, match="not a rigid"):
        cv.check_c2w(mirror)
    with pytest.raises(cv.ConventionError, match="4x4"):
        cv.check_c2w(np.eye(3))


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**31), cameras)
def test_project_backproject_round_trip(seed: int, cam: cv.BlenderCamera) -> None:
    K, W, H = cv.blender_to_K(cam)
    c2w = random_c2w(seed)
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 10.0, (H, W)) * (rng.random((H, W)) > 0.3)
    pts = cv.backproject(depth, K, c2w)
    uv, z = cv.project(pts, K, c2w)
    mask = depth > 0
    np.testing.assert_allclose(z, depth[mask], rtol=1e-9)
    np.testing.assert_allclose(uv, cv.pixel_centres(W, H)[mask], atol=1e-6)


def test_depth_distance_round_trip_and_centre_ray() -> None:
    K = cv.K_from_fov(60, 64, 48)
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 3, (48, 64))
    distance = cv.depth_to_distance(depth, K)
    assert np.all(distance >= depth)
    np.testing.assert_allclose(cv.distance_to_depth(distance, K), depth, rtol=1e-12)
    # Off-axis rays are longer: distance / depth = |K^-1 (u, v, 1)|.
    u, v = 0.5, 0.5
    ray = np.linalg.inv(K) @ [u, v, 1.0]
    assert distance[0, 0] / depth[0, 0] == pytest.approx(np.linalg.norm(ray))


@given(st.integers(0, 2**31))
def test_normals_frame_round_trip(seed: int) -> None:
    c2w = random_c2w(seed)
    n = np.random.default_rng(seed).normal(size=(10, 3))
    nc = cv.normals_world_to_camera(n, c2w)
    np.testing.assert_allclose(cv.normals_camera_to_world(nc, c2w), n, atol=1e-12)
    # The optical axis in world coordinates is the camera-frame +Z.
    np.testing.assert_allclose(cv.normals_world_to_camera(c2w[:3, 2], c2w), [0, 0, 1], atol=1e-12)


def test_integer_centre_conversion() -> None:
    K = cv.K_from_fov(50, 128, 128)
    Ki = cv.K_to_integer_centres(K)
    assert Ki[0, 2] == pytest.approx(63.5) and Ki[1, 2] == pytest.approx(63.5)
    np.testing.assert_allclose(cv.K_from_integer_centres(Ki), K)


def test_look_at_points_the_optical_axis_at_the_target() -> None:
    c2w = cv.look_at([2.0, -3.0, 1.5], [0.0, 0.0, 0.0])
    cv.check_c2w(c2w)
    K = cv.K_from_fov(40, 100, 80)
    uv, z = cv.project(np.zeros((1, 3)), K, c2w)
    np.testing.assert_allclose(uv[0], [50, 40], atol=1e-9)
    assert z[0] == pytest.approx(np.linalg.norm([2.0, -3.0, 1.5]))
    # World up (+Z) projects upward in the image (smaller v).
    uv_up, _ = cv.project(np.array([[0.0, 0.0, 0.3]]), K, c2w)
    assert uv_up[0, 1] < 40
    with pytest.raises(cv.ConventionError):
        cv.look_at([0, 0, 2], [0, 0, 0])


# ----------------------------------------------------------------------------------------------
# Canonical frame <-> world, the up axis, similarities


def test_canonical_frame_and_world_round_trip() -> None:
    rng = np.random.default_rng(3)
    world = rng.uniform([-2, 1, 0], [3, 1.5, 0.2], (500, 3))
    loc, scale = cv.canonical_frame(world)
    canon = cv.world_to_canonical(world, loc, scale)
    assert np.abs(canon).max() == pytest.approx(0.5) and (
        canon.max(0) - canon.min(0)
    ).max() == pytest.approx(1.0)
    np.testing.assert_allclose(canon.max(0), -canon.min(0), atol=1e-12)  # centred
    np.testing.assert_allclose(cv.canonical_to_world(canon, loc, scale), world, atol=1e-12)
    M, Minv = cv.canonical_to_world_matrix(loc, scale), cv.world_to_canonical_matrix(loc, scale)
    np.testing.assert_allclose(canon @ M[:3, :3].T + M[:3, 3], world, atol=1e-12)
    np.testing.assert_allclose(M @ Minv, np.eye(4), atol=1e-12)
    for bad in (np.zeros((0, 3)), np.ones((4, 3)), np.array([[0, 0, np.nan]])):
        with pytest.raises(cv.ConventionError, match="canonical_frame"):
            cv.canonical_frame(bad)


def test_up_axis_rotation_is_the_documented_proper_rotation() -> None:
    R = cv.up_axis_rotation("y")[:3, :3]
    np.testing.assert_array_equal(R @ [1.0, 2.0, 3.0], [1.0, 3.0, -2.0])  # (x, y, z) -> (x, z, -y)
    assert np.linalg.det(R) == 1.0
    np.testing.assert_array_equal(cv.up_axis_rotation("z"), np.eye(4))
    np.testing.assert_array_equal(R, cv.Z_UP_TO_Y_UP)
    assert cv.up_axis_of(cv.up_axis_rotation("y")) == "y" and cv.up_axis_of(np.eye(3)) == "z"
    assert cv.up_axis_of(np.diag([1.0, -1.0, -1.0])) is None
    with pytest.raises(ValueError, match="up_axis"):
        cv.up_axis_rotation("Y")


@given(st.integers(0, 2**31), st.floats(0.01, 100.0))
def test_transform_pose_sees_the_transformed_scene_the_same(seed: int, s: float) -> None:
    rng = np.random.default_rng(seed)
    c2w = random_c2w(seed)
    A = cv.similarity(s, random_rotation(rng), rng.uniform(-3, 3, 3))
    K = cv.K_from_fov(50, 64, 48)
    pts = c2w[:3, :3] @ np.array([[0.1, -0.2, 2.0], [0.3, 0.1, 4.0]]).T
    pts = pts.T + c2w[:3, 3]
    moved = cv.transform_pose(c2w, A)
    cv.check_c2w(moved)
    uv, z = cv.project(pts, K, c2w)
    uv2, z2 = cv.project(pts @ A[:3, :3].T + A[:3, 3], K, moved)
    np.testing.assert_allclose(uv2, uv, atol=1e-6)
    np.testing.assert_allclose(z2, s * z, rtol=1e-9)
    with pytest.raises(cv.ConventionError, match="rotation, a uniform scale"):
        cv.transform_pose(c2w, np.diag([1.0, 2.0, 1.0, 1.0]))


# ----------------------------------------------------------------------------------------------
# What Blender renders from a scaled camera or a fractional resolution (BlenderNeRF's files)


def test_pose_without_scale_removes_a_camera_objects_scale() -> None:
    c2w = random_c2w(11)
    mw = cv.c2w_to_matrix_world(c2w)
    for scale in ([2.0, 2.0, 2.0], [0.5, 1.0, 3.0]):
        scaled = mw @ np.diag([*scale, 1.0])
        pose, got = cv.pose_without_scale(scaled)
        np.testing.assert_allclose(pose, mw, atol=1e-12)
        np.testing.assert_allclose(got, scale, rtol=1e-12)
    shear = np.eye(4)
    shear[0, 1] = 0.3
    mirror = np.diag([1.0, -1.0, 1.0, 1.0])
    flat = np.diag([1.0, 0.0, 1.0, 1.0])
    for bad, message in (
        (mw @ shear, "not perpendicular"),
        (mw @ mirror, "mirrors"),
        (flat, "length 0"),
    ):
        with pytest.raises(cv.ConventionError, match=message):
            cv.pose_without_scale(bad)
    projective = np.array(mw)
    projective[3, 2] = 0.1
    with pytest.raises(cv.ConventionError, match="last row"):
        cv.pose_without_scale(projective)


def _unrounded_K(cam: cv.BlenderCamera) -> tuple[np.ndarray, float, float]:
    """blender_to_K's formulas on the unrounded frame (resolution x percentage / 100 as a float):
    what Blender's world_to_camera_view and add-ons like BlenderNeRF compute."""
    w = cam.resolution_x * cam.resolution_percentage / 100
    h = cam.resolution_y * cam.resolution_percentage / 100
    par = cam.pixel_aspect_y / cam.pixel_aspect_x
    fit = (
        cam.sensor_fit
        if cam.sensor_fit != "AUTO"
        else ("HORIZONTAL" if cam.pixel_aspect_x * w >= cam.pixel_aspect_y * h else "VERTICAL")
    )
    S = cam.sensor_height if cam.sensor_fit == "VERTICAL" else cam.sensor_width
    view = w if fit == "HORIZONTAL" else par * h
    fx = cam.lens / S * view
    K = np.array(
        [
            [fx, 0, w / 2 - cam.shift_x * view],
            [0, fx / par, h / 2 + cam.shift_y * view / par],
            [0, 0, 1.0],
        ]
    )
    return K, w, h


@settings(max_examples=300, deadline=None)
@given(cameras)
def test_K_at_rendered_size_is_blenders_K_at_the_truncated_size(cam: cv.BlenderCamera) -> None:
    K, w, h = _unrounded_K(cam)
    W, H = cam.width, cam.height
    fit = cam.sensor_fit
    if fit == "AUTO":  # resolved on the truncated size, as Blender does (may differ from w, h's)
        fit = "HORIZONTAL" if cam.pixel_aspect_x * W >= cam.pixel_aspect_y * H else "VERTICAL"
        # Where truncation flips AUTO's choice (e.g. 150 x 124 at 25 % with pixel aspect
        # 1.656 : 2), the unrounded K was built with the other fit and no fit-preserving rescale
        # maps it onto Blender's: the property is about the cases where both sizes agree.
        unrounded = cam.pixel_aspect_x * w >= cam.pixel_aspect_y * h
        assume(unrounded == (fit == "HORIZONTAL"))
    got, W2, H2 = cv.K_at_rendered_size(K, w, h, fit)
    want, W3, H3 = cv.blender_to_K(cam)
    assert (W2, H2) == (W3, H3) == (W, H)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_K_at_rendered_size_leaves_whole_sizes_and_refuses_tiny_ones() -> None:
    K = cv.K_from_fov(40, 64, 48)
    got, W, H = cv.K_at_rendered_size(K, 64.0, 48.0)
    assert (W, H) == (64, 48) and np.array_equal(got, K)
    # 1920 x 1080 at 33 %: BlenderNeRF writes w = 633.6, h = 356.4, cx = 316.8; Blender renders 633 x 356.
    K = np.array([[633.6 * 50 / 36, 0, 316.8], [0, 633.6 * 50 / 36, 178.2], [0, 0, 1]])
    got, W, H = cv.K_at_rendered_size(K, 633.6, 356.4)
    assert (W, H) == (633, 356)
    np.testing.assert_allclose(
        got, cv.blender_to_K(cv.BlenderCamera(resolution_percentage=33))[0], rtol=1e-12
    )
    with pytest.raises(cv.ConventionError, match="at least 1 x 1"):
        cv.K_at_rendered_size(K, 0.5, 10.0)
