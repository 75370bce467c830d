"""The project's one implementation of its frame, camera, depth and normal conventions.

Every package converts through this module; nothing else re-derives these formulas.
The conventions themselves are documented in ``docs/CONVENTIONS.md``.

Frames
    world      Blender's: right-handed, +Z up, metres.
    canonical  an object's tight bounding box centred at 0, longest side 1:
               ``world = canonical * scale + loc`` (:func:`canonical_frame`,
               :func:`canonical_to_world`, :func:`world_to_canonical`).
    up axis    a +Y-up world is ``Z_UP_TO_Y_UP @ world``, (x, y, z) -> (x, z, -y)
               (:func:`up_axis_rotation`).
    camera     OpenCV: the camera looks along +Z, x right, y down.
    c2w     4x4 camera-to-world matrix in the OpenCV camera convention (the only extrinsic stored).
    Blender ``Object.matrix_world`` of a camera = ``c2w @ diag(1, -1, -1, 1)`` (Blender cameras look
    along -Z with +Y up); the same product converts back.

Pixels
    Pixel (i, j) (column i, row j) covers [i, i+1) x [j, j+1); its centre is (i + 0.5, j + 0.5).
    A centred camera has cx = W / 2, cy = H / 2. Formats with integer pixel centres (SRN) have
    cx = (W - 1) / 2 for the same camera: convert with :func:`K_to_integer_centres`.

Depth
    ``depth`` is planar z-depth (third coordinate in the camera frame, metres); ``distance`` is the
    length of the ray from the camera centre. Background is 0 in both.

This module imports numpy only, so the Blender add-on, core and tests can all use it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Flips camera axes between OpenCV (x right, y down, +z forward) and Blender/OpenGL
#: (x right, y up, -z forward). Its own inverse.
OPENCV_TO_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])

#: Written into every manifest, cameras.json and bundle.json so that a file says what it follows.
CONVENTIONS: dict[str, str] = {
    "world": "blender: right-handed, +Z up, metres",
    "object_frame": "canonical: tight bounding box centred at the origin, longest side 1",
    "camera": "opencv: x right, y down, +z forward",
    "extrinsics": "c2w: 4x4 camera-to-world",
    "intrinsics": "K: 3x3 pixels, skew 0, pixel (i, j) centre at (i + 0.5, j + 0.5)",
    "depth": "planar z-depth in metres along the optical axis, 0 = background",
    "normals": "unit, world frame, outward, 0 = background",
    "rgb": "8-bit sRGB PNG, straight alpha, transparent background",
}

SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


class ConventionError(ValueError):
    """A matrix or camera that violates the conventions (not rigid, wrong shape, ...)."""


@dataclass(frozen=True)
class BlenderCamera:
    """The Blender camera and render settings that determine the intrinsics.

    Lengths are in millimetres (Blender's ``lens``, ``sensor_width``, ``sensor_height``); shifts
    are in units of the larger sensor dimension as Blender defines them.
    """

    lens: float = 50.0
    sensor_width: float = 36.0
    sensor_height: float = 24.0
    sensor_fit: str = "AUTO"
    shift_x: float = 0.0
    shift_y: float = 0.0
    resolution_x: int = 1920
    resolution_y: int = 1080
    resolution_percentage: int = 100
    pixel_aspect_x: float = 1.0
    pixel_aspect_y: float = 1.0

    def __post_init__(self) -> None:
        if self.sensor_fit not in SENSOR_FITS:
            raise ConventionError(
                f"sensor_fit must be one of {SENSOR_FITS}, got {self.sensor_fit!r}"
            )

    @property
    def width(self) -> int:
        """Rendered width in pixels (resolution times percentage, as Blender rounds it)."""
        return int(self.resolution_x * self.resolution_percentage / 100)

    @property
    def height(self) -> int:
        return int(self.resolution_y * self.resolution_percentage / 100)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _resolved_fit(cam: BlenderCamera, W: int, H: int) -> str:
    if cam.sensor_fit != "AUTO":
        return cam.sensor_fit
    return "HORIZONTAL" if cam.pixel_aspect_x * W >= cam.pixel_aspect_y * H else "VERTICAL"


def blender_to_K(cam: BlenderCamera) -> tuple[np.ndarray, int, int]:
    """Intrinsics of a Blender camera.

    Returns ``(K, W, H)``: K is 3x3 float64 in pixels (pixel-centre convention above), W and H the
    rendered size in pixels. Handles every sensor fit (AUTO resolved as Blender does), lens shift,
    non-square pixels and resolution percentage.
    """
    W, H = cam.width, cam.height
    par = cam.pixel_aspect_y / cam.pixel_aspect_x
    fit = _resolved_fit(cam, W, H)
    # Blender picks the sensor size from the *setting*, not from the resolved AUTO fit.
    S = cam.sensor_height if cam.sensor_fit == "VERTICAL" else cam.sensor_width
    view = W if fit == "HORIZONTAL" else par * H
    fx = cam.lens / S * view
    fy = fx / par
    cx = W / 2.0 - cam.shift_x * view
    cy = H / 2.0 + cam.shift_y * view / par
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, W, H


def K_to_blender(
    K: np.ndarray, width: int, height: int, sensor_width: float = 36.0
) -> BlenderCamera:
    """A Blender camera (explicit HORIZONTAL fit, 100 %) whose intrinsics are exactly ``K``.

    Non-square pixels (fx != fy) become a pixel aspect; Blender wants both aspects >= 1.
    """
    K = check_K(K)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    par = fx / fy  # = pixel_aspect_y / pixel_aspect_x
    aspect_x, aspect_y = (1.0, par) if par >= 1.0 else (1.0 / par, 1.0)
    view = float(width)
    return BlenderCamera(
        lens=fx * sensor_width / view,
        sensor_width=sensor_width,
        sensor_height=sensor_width * height / width,
        sensor_fit="HORIZONTAL",
        shift_x=(width / 2.0 - cx) / view,
        shift_y=(cy - height / 2.0) * par / view,
        resolution_x=int(width),
        resolution_y=int(height),
        resolution_percentage=100,
        pixel_aspect_x=aspect_x,
        pixel_aspect_y=aspect_y,
    )


def K_at_rendered_size(
    K: np.ndarray, width: float, height: float, sensor_fit: str = "AUTO"
) -> tuple[np.ndarray, int, int]:
    """Intrinsics given for a frame of ``width`` x ``height`` pixels that need not be whole (a
    resolution percentage: ``resolution_x * percentage / 100`` unrounded, as BlenderNeRF writes
    it) -> ``(K, W, H)`` of the image Blender renders: ``W = int(width)``, ``H = int(height)``
    pixels (Blender truncates), over the same field of view along the fitted axis.

    Blender fits the sensor to the truncated size: along the fit axis the view spans W (or H)
    pixels, so focal lengths and the principal point's offset from the centre scale by
    ``W / width`` for a HORIZONTAL fit and ``H / height`` for a VERTICAL one; the centre is
    ``(W/2, H/2)``. ``sensor_fit``: "AUTO" resolves as Blender does (HORIZONTAL when
    ``pixel_aspect_x * W >= pixel_aspect_y * H``, the pixel aspect from fx / fy). Whole sizes
    return ``K`` unchanged.
    """
    K = check_K(K)
    if sensor_fit not in SENSOR_FITS:
        raise ConventionError(f"sensor_fit must be one of {SENSOR_FITS}, got {sensor_fit!r}")
    if not (np.isfinite(width) and np.isfinite(height) and width >= 1 and height >= 1):
        raise ConventionError(f"image size must be at least 1 x 1 pixels, got {width} x {height}")
    W, H = int(width), int(height)
    if (W, H) == (width, height):
        return K, W, H
    par = K[0, 0] / K[1, 1]  # = pixel_aspect_y / pixel_aspect_x
    fit = sensor_fit if sensor_fit != "AUTO" else ("HORIZONTAL" if W >= par * H else "VERTICAL")
    s = W / width if fit == "HORIZONTAL" else H / height
    out = np.array(K)
    out[0, 0], out[1, 1] = K[0, 0] * s, K[1, 1] * s
    out[0, 2] = W / 2.0 + (K[0, 2] - width / 2.0) * s
    out[1, 2] = H / 2.0 + (K[1, 2] - height / 2.0) * s
    return out, W, H


def K_from_fov(fov_x_deg: float, width: int, height: int) -> np.ndarray:
    """Centred square-pixel intrinsics with the given horizontal field of view in degrees."""
    fx = width / 2.0 / np.tan(np.deg2rad(fov_x_deg) / 2.0)
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]])


def K_to_integer_centres(K: np.ndarray) -> np.ndarray:
    """Our K (pixel centres at i + 0.5) to the convention with integer pixel centres (SRN, some
    OpenCV code): the principal point moves by -0.5 px."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def K_from_integer_centres(K: np.ndarray) -> np.ndarray:
    """Inverse of :func:`K_to_integer_centres`."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


# ----------------------------------------------------------------------------------------------
# Extrinsics


def c2w_to_matrix_world(c2w: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world -> Blender camera ``matrix_world`` (also NeRF ``transform_matrix``)."""
    return np.asarray(c2w, dtype=np.float64) @ OPENCV_TO_BLENDER


def matrix_world_to_c2w(matrix_world: np.ndarray) -> np.ndarray:
    """Blender camera ``matrix_world`` (or NeRF ``transform_matrix``) -> OpenCV camera-to-world.

    ``matrix_world`` must be rigid: scale the camera object and Blender still renders the same
    view, but the matrix is no longer a pose, so it is rejected here.
    """
    return check_c2w(np.asarray(matrix_world, dtype=np.float64) @ OPENCV_TO_BLENDER)


def rigid_error(T: np.ndarray) -> float:
    """How far a 4x4 matrix is from a rigid transform (max abs deviation of R^T R from I, of
    det R from 1 and of the last row from [0, 0, 0, 1])."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    return float(
        max(
            np.abs(R.T @ R - np.eye(3)).max(),
            abs(np.linalg.det(R) - 1.0),
            np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max(),
        )
    )


def check_c2w(c2w: Any, tol: float = 1e-4) -> np.ndarray:
    """Return ``c2w`` as a 4x4 float64 array, or raise :class:`ConventionError` saying what is wrong."""
    T = np.asarray(c2w, dtype=np.float64)
    if T.shape != (4, 4):
        raise ConventionError(f"c2w must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ConventionError("c2w contains NaN or infinite values")
    err = rigid_error(T)
    if err > tol:
        raise ConventionError(
            f"c2w is not a rigid transform (rotation part not orthonormal with det +1, or last row "
            f"not [0, 0, 0, 1]; deviation {err:.3g} > {tol:g})"
        )
    return T


def pose_without_scale(T: Any, tol: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Split a camera ``matrix_world`` of a *scaled* camera object into its pose and its scale.

    Blender renders a camera object with a positive scale (uniform or not) exactly as the
    unscaled one (its view matrix is the normalised ``matrix_world``), but the matrix is no longer
    rigid. Returns ``(rigid, scale)``: ``T`` with the columns of its 3x3 part normalised (a rigid
    4x4) and the (3,) column lengths. :class:`ConventionError` for what no scale explains and
    Blender would not render as a pinhole camera: axes that are not perpendicular (shear, e.g. a
    non-uniformly scaled, rotated parent), a mirror (det < 0), a zero or non-finite column, a last
    row other than [0, 0, 0, 1].
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ConventionError(f"matrix must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ConventionError("matrix contains NaN or infinite values")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        raise ConventionError(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    scale = np.linalg.norm(T[:3, :3], axis=0)
    if not np.all(scale > 1e-12):
        raise ConventionError(f"an axis has length 0 (scale {scale.tolist()})")
    R = T[:3, :3] / scale
    shear = np.abs(R.T @ R - np.eye(3)).max()
    if shear > tol:
        raise ConventionError(
            f"the axes are not perpendicular (a sheared matrix; deviation {shear:.3g} > {tol:g})"
        )
    if np.linalg.det(R) < 0:
        raise ConventionError("the matrix mirrors (negative scale, det < 0)")
    out = np.array(T)
    out[:3, :3] = R
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return check_c2w(out, tol), scale


def check_K(K: Any) -> np.ndarray:
    """Return ``K`` as a 3x3 float64 array, or raise :class:`ConventionError`."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ConventionError(f"K must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ConventionError("K contains NaN or infinite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConventionError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[0, 1]) > 1e-9 or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9 or np.abs(K[1, 0]) > 1e-9:
        raise ConventionError("K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (skew 0)")
    return K


def w2c_from_c2w(c2w: np.ndarray) -> np.ndarray:
    """Rigid inverse (exact for rigid transforms, no general matrix inverse)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    R, t = c2w[:3, :3], c2w[:3, 3]
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ t
    return w2c


def similarity(scale: float = 1.0, rotation: Any = None, translation: Any = None) -> np.ndarray:
    """4x4 similarity ``p -> scale * (R @ p) + t`` (``R`` 3x3 or 4x4 rotation, default I)."""
    A = np.eye(4)
    if rotation is not None:
        A[:3, :3] = np.asarray(rotation, dtype=np.float64)[:3, :3]
    A[:3, :3] *= float(scale)
    if translation is not None:
        A[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return A


def transform_pose(c2w: np.ndarray, A: np.ndarray) -> np.ndarray:
    """The camera ``c2w`` (OpenCV camera-to-world) in the world mapped by the similarity ``A``
    (``s R`` with s > 0 and R a proper rotation, plus a translation): its axes turn with R and its
    centre maps through ``A``, so it sees the mapped scene as it saw the original. The result is
    rigid (scaling the world does not scale a camera); :class:`ConventionError` for an ``A`` that
    is not a similarity."""
    A = np.asarray(A, dtype=np.float64)
    det = np.linalg.det(A[:3, :3])
    if not det > 0:
        raise ConventionError("transform_pose: the transform must keep orientation (det > 0)")
    R = A[:3, :3] / np.cbrt(det)
    if (
        np.abs(R.T @ R - np.eye(3)).max() > 1e-9
        or np.abs(A[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-12
    ):
        raise ConventionError(
            "transform_pose: the transform must be a rotation, a uniform scale and a translation"
        )
    c2w = np.asarray(c2w, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = R @ c2w[:3, :3]
    out[:3, 3] = A[:3, :3] @ c2w[:3, 3] + A[:3, 3]
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV c2w of a camera at ``eye`` looking at ``target`` with image-up along ``up``.

    Raises :class:`ConventionError` when the view direction is parallel to ``up``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    norm = np.linalg.norm(forward)
    if norm == 0:
        raise ConventionError("look_at: eye and target coincide")
    z = forward / norm
    x = np.cross(z, np.asarray(up, dtype=np.float64))  # right = forward x up (y points down)
    if np.linalg.norm(x) < 1e-9:
        raise ConventionError("look_at: view direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


# ----------------------------------------------------------------------------------------------
# Frames: canonical object frame <-> world, and the up axis


def canonical_frame(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """``(loc, scale)`` of the canonical frame of ``vertices`` (N, 3): ``loc`` (3,) float64 the
    centre of their tight bounding box, ``scale`` its longest side, so that
    ``world_to_canonical(vertices, loc, scale)`` lies in [-0.5, 0.5]^3 with one side of length 1
    (the Occupancy Networks normalisation). :class:`ConventionError` when there are no vertices,
    they are not finite, or they all lie in one point (scale 0)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0 or not np.all(np.isfinite(v)):
        raise ConventionError("canonical_frame: needs at least one finite vertex")
    lo, hi = v.min(axis=0), v.max(axis=0)
    scale = float((hi - lo).max())
    if not scale > 0:
        raise ConventionError(
            "canonical_frame: every vertex lies in one point (bounding box of size 0)"
        )
    return (lo + hi) / 2.0, scale


def canonical_to_world(points: np.ndarray, loc: Any, scale: float) -> np.ndarray:
    """Canonical-frame points (..., 3) -> world: ``world = canonical * scale + loc`` (float64)."""
    return np.asarray(points, dtype=np.float64) * float(scale) + np.asarray(loc, dtype=np.float64)


def world_to_canonical(points: np.ndarray, loc: Any, scale: float) -> np.ndarray:
    """World points (..., 3) -> canonical frame: ``(world - loc) / scale`` (float64)."""
    return (np.asarray(points, dtype=np.float64) - np.asarray(loc, dtype=np.float64)) / float(scale)


def canonical_to_world_matrix(loc: Any, scale: float) -> np.ndarray:
    """4x4 similarity of :func:`canonical_to_world` (``p -> p * scale + loc``)."""
    M = np.eye(4)
    M[:3, :3] *= float(scale)
    M[:3, 3] = np.asarray(loc, dtype=np.float64).reshape(3)
    return M


def world_to_canonical_matrix(loc: Any, scale: float) -> np.ndarray:
    """4x4 similarity of :func:`world_to_canonical` (``p -> (p - loc) / scale``)."""
    M = np.eye(4) / float(scale)
    M[3, 3] = 1.0
    M[:3, 3] = -np.asarray(loc, dtype=np.float64).reshape(3) / float(scale)
    return M


#: The proper rotation taking the project's +Z-up world to a +Y-up one: (x, y, z) -> (x, z, -y).
#: It is the axis change Blender's glTF/OBJ exporters apply for "+Y up, -Z forward" (and its
#: transpose what Blender's glTF importer applies to bring +Y-up files to +Z up). det = +1.
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: Up axes a file may have: ``"z"`` (ours, Blender's), ``"y"`` (ShapeNet, glTF, ...).
UP_AXES = ("z", "y")


def up_axis_rotation(up_axis: str) -> np.ndarray:
    """4x4 rigid transform from the project's +Z-up world to a world with ``up_axis`` up: the
    identity for ``"z"``, :data:`Z_UP_TO_Y_UP` for ``"y"``. Its transpose goes back."""
    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}")
    T = np.eye(4)
    if up_axis == "y":
        T[:3, :3] = Z_UP_TO_Y_UP
    return T


def up_axis_of(rotation: np.ndarray, tol: float = 1e-9) -> str | None:
    """The ``up_axis`` whose :func:`up_axis_rotation` has the rotation part of ``rotation`` (3x3
    or 4x4), else None."""
    R = np.asarray(rotation, dtype=np.float64)[:3, :3]
    return next((a for a in UP_AXES if np.abs(R - up_axis_rotation(a)[:3, :3]).max() <= tol), None)


# ----------------------------------------------------------------------------------------------
# Projection, rays, depth


def pixel_centres(width: int, height: int) -> np.ndarray:
    """(H, W, 2) array of pixel-centre coordinates (u, v) = (i + 0.5, j + 0.5)."""
    u = np.arange(width, dtype=np.float64) + 0.5
    v = np.arange(height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) ray directions through the pixel centres in the camera frame, with z = 1.

    ``point_camera = depth * rays``, so planar depth scales them directly.
    """
    K = check_K(K)
    uv = pixel_centres(width, height)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Planar depth (H, W) -> ray distance (H, W) through the pixel centres; 0 stays 0."""
    H, W = depth.shape
    return depth * np.linalg.norm(camera_rays(K, W, H), axis=-1)


def distance_to_depth(distance: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Ray distance (H, W) -> planar depth (H, W); 0 stays 0."""
    H, W = distance.shape
    return distance / np.linalg.norm(camera_rays(K, W, H), axis=-1)


def world_to_camera(points: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 3) OpenCV camera-frame points."""
    w2c = w2c_from_c2w(c2w)
    return np.asarray(points, dtype=np.float64) @ w2c[:3, :3].T + w2c[:3, 3]


def project(points: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) world points. Returns ``(uv, depth)``: (N, 2) pixel coordinates in the
    pixel-centre convention and (N,) planar depth (negative behind the camera)."""
    pc = world_to_camera(points, c2w)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = pc @ np.asarray(K, dtype=np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def backproject(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Planar depth (H, W) -> (M, 3) world points of the foreground pixels (depth > 0), in row-major
    pixel order."""
    H, W = depth.shape
    rays = camera_rays(K, W, H)
    mask = depth > 0
    pc = rays[mask] * depth[mask][:, None]
    c2w = np.asarray(c2w, dtype=np.float64)
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def normals_world_to_camera(normals: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """(..., 3) world-frame normals -> OpenCV camera frame (``R^T n``); zeros stay zero."""
    R = np.asarray(c2w, dtype=np.float64)[:3, :3]
    return np.asarray(normals) @ R


def normals_camera_to_world(normals: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """(..., 3) OpenCV camera-frame normals -> world frame (``R n``)."""
    R = np.asarray(c2w, dtype=np.float64)[:3, :3]
    return np.asarray(normals) @ R.T


def blender_ndc_to_pixels(ndc_xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """Blender's ``world_to_camera_view`` (x, y in [0, 1], origin bottom-left) -> our pixel
    coordinates (origin top-left, pixel centres at i + 0.5)."""
    ndc_xy = np.asarray(ndc_xy, dtype=np.float64)
    return np.stack([ndc_xy[..., 0] * width, (1.0 - ndc_xy[..., 1]) * height], axis=-1)
