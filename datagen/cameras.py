"""Camera samplers (bpy-free): posed views looking at a target, as OpenCV camera-to-world matrices.

Every sampler returns a list of 4x4 float64 ``c2w`` matrices (OpenCV camera: x right, y down,
+z forward; world: Blender's, +Z up) built with :func:`datagen.conventions.look_at`, and draws all
its randomness from the ``numpy.random.Generator`` it is given, so a seed fixes the views.

Geometry shared by all samplers (angles in degrees, lengths in the world frame):

* the camera centre is ``target + d * u`` with ``u`` a unit direction whose elevation (angle above
  the XY plane through ``target``) lies in ``elevation`` and ``d`` uniform in ``distance``;
* the camera looks at ``target + j`` with ``j`` uniform in the cube ``[-jitter, jitter]^3``
  (``jitter = 0`` puts the target exactly at the principal point);
* image-up is world +Z. Where the view direction is (nearly) parallel to +Z (a camera at a pole)
  the up vector becomes the horizontal direction from the camera towards the target's azimuth,
  which is the limit of the +Z construction as the camera approaches the pole, so orientations
  stay continuous along a spiral through the pole.

Samplers (``RenderSettings.sampler``):

``sphere``      directions uniform in area on the sphere band allowed by ``elevation``.
``hemisphere``  the same, with the band clipped to elevations >= 0 (camera never below the target).
``fibonacci``   a Fibonacci lattice over the band (evenly spread, no clumps), randomly rotated
                about +Z.
``spiral``      the Archimedean spiral SRN uses for its test views: elevation falls linearly from
                ``elevation[1]`` to ``elevation[0]`` (pole to pole for (-90, 90)) while the azimuth
                makes ``spiral_turns`` full turns; deterministic directions (only the distances and
                jitter use the generator).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import conventions as cv
from .settings import CAMERA_SAMPLERS, RenderSettings

#: Below this sine of the angle between the view direction and +Z, look_at's right vector is
#: numerically meaningless, so the pole fallback up vector is used instead.
_POLE_SIN = 1e-6
_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
_UP = np.array([0.0, 0.0, 1.0])


def direction(azimuth_deg: np.ndarray, elevation_deg: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) at the given azimuths (from +X towards +Y) and elevations (above XY)."""
    az = np.deg2rad(np.asarray(azimuth_deg, dtype=np.float64))
    el = np.deg2rad(np.asarray(elevation_deg, dtype=np.float64))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def _pole_up(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """The limit of image-up (+Z projected onto the image plane) for a camera approaching the
    pole at this azimuth: horizontal, pointing from the camera towards the target's side when the
    camera is above, away from it when below."""
    az = np.deg2rad(azimuth_deg)
    towards_target = -np.array([np.cos(az), np.sin(az), 0.0])
    return towards_target if elevation_deg > 0 else -towards_target


def _pose(
    target: np.ndarray,
    u: np.ndarray,
    d: float,
    j: np.ndarray,
    azimuth_deg: float,
    elevation_deg: float,
) -> np.ndarray:
    eye = target + d * u
    aim = target + j
    forward = aim - eye
    forward = forward / np.linalg.norm(forward)
    if np.linalg.norm(np.cross(forward, _UP)) >= _POLE_SIN:
        return cv.look_at(eye, aim, _UP)
    return cv.look_at(eye, aim, _pole_up(azimuth_deg, elevation_deg))


def _check_ranges(
    n: int, distance: Sequence[float], elevation: Sequence[float], jitter: float
) -> tuple[float, float, float, float]:
    if n < 1:
        raise ValueError(f"need at least one view, got {n}")
    d0, d1 = (float(x) for x in distance)
    e0, e1 = (float(x) for x in elevation)
    if not 0 < d0 <= d1:
        raise ValueError(f"distance range must satisfy 0 < min <= max, got {tuple(distance)}")
    if not -90.0 <= e0 <= e1 <= 90.0:
        raise ValueError(
            f"elevation range must satisfy -90 <= min <= max <= 90, got {tuple(elevation)}"
        )
    if jitter < 0 or np.sqrt(3.0) * jitter >= d0:
        raise ValueError(
            f"jitter must be >= 0 and keep the look-at point in front of the camera, got {jitter}"
        )
    return d0, d1, e0, e1


def sample_c2w(
    sampler: str,
    n: int,
    rng: np.random.Generator,
    *,
    distance: Sequence[float] = (1.6, 2.0),
    elevation: Sequence[float] = (-30.0, 80.0),
    jitter: float = 0.0,
    spiral_turns: float = 3.0,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    azimuth: Sequence[float] = (0.0, 360.0),
) -> list[np.ndarray]:
    """``n`` OpenCV c2w (4, 4) float64 poses from ``sampler`` (one of
    :data:`datagen.settings.CAMERA_SAMPLERS`), in the world frame.

    ``distance``: (min, max) camera-to-target distance; ``elevation``: (min, max) degrees above the
    XY plane through ``target``; ``jitter``: half-size of the cube the look-at point is drawn from;
    ``azimuth``: (start, end) degrees from +X towards +Y that camera directions are confined to
    (default the full circle; rooms use their open side). Samplers map their full-circle azimuth
    linearly onto this range (the spiral's turns then sweep the range ``spiral_turns`` times).
    Draws from ``rng`` in a fixed order (directions, then distances, then jitter), so the same
    generator state gives the same poses.
    """
    if sampler not in CAMERA_SAMPLERS:
        raise ValueError(f"sampler must be one of {CAMERA_SAMPLERS}, got {sampler!r}")
    d0, d1, e0, e1 = _check_ranges(n, distance, elevation, jitter)
    a0, a1 = (float(x) for x in azimuth)
    if not 0.0 < a1 - a0 <= 360.0:
        raise ValueError(f"azimuth range must satisfy 0 < end - start <= 360, got {tuple(azimuth)}")
    target = np.asarray(target, dtype=np.float64)
    if sampler == "hemisphere":
        if e1 < 0:
            raise ValueError(f"hemisphere sampler needs elevation max >= 0, got {tuple(elevation)}")
        e0 = max(e0, 0.0)
    s0, s1 = np.sin(np.deg2rad(e0)), np.sin(np.deg2rad(e1))

    if sampler in ("sphere", "hemisphere"):
        # sin(elevation) uniform = uniform area on the band (Archimedes' hat-box theorem).
        az = rng.uniform(0.0, 360.0, n)
        el = np.rad2deg(np.arcsin(rng.uniform(s0, s1, n)))
    elif sampler == "fibonacci":
        k = np.arange(n, dtype=np.float64)
        el = np.rad2deg(np.arcsin(s0 + (k + 0.5) / n * (s1 - s0)))
        az = (np.rad2deg(k * _GOLDEN_ANGLE) + rng.uniform(0.0, 360.0)) % 360.0
    else:  # spiral
        t = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
        el = e1 - t * (e1 - e0)
        az = (360.0 * spiral_turns * t) % 360.0
    az = a0 + az * ((a1 - a0) / 360.0)
    d = rng.uniform(d0, d1, n)
    j = rng.uniform(-jitter, jitter, (n, 3)) if jitter > 0 else np.zeros((n, 3))
    u = direction(az, el)
    return [_pose(target, u[i], float(d[i]), j[i], float(az[i]), float(el[i])) for i in range(n)]


def sample_cameras(
    settings: RenderSettings,
    rng: np.random.Generator,
    scale: float = 1.0,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    azimuth: Sequence[float] = (0.0, 360.0),
    min_elevation: float | None = None,
) -> list[np.ndarray]:
    """``settings.views`` OpenCV c2w (4, 4) poses in the world frame from ``settings.sampler``.

    Distances and jitter in ``settings`` are in the canonical frame (unit cube); ``scale`` converts
    them to the world frame (1 for objects rendered canonically, the room size for rooms), and
    ``target`` is the world look-at point (the room centre for rooms). ``azimuth`` confines the
    directions (see :func:`sample_c2w`); ``min_elevation`` raises the lower end of
    ``settings.elevation`` (rooms are not seen from under the floor).
    """
    if scale <= 0:
        raise ValueError(f"scale must be positive, got {scale}")
    elevation = tuple(settings.elevation)
    if min_elevation is not None:
        elevation = (max(elevation[0], min_elevation), max(elevation[1], min_elevation))
    return sample_c2w(
        settings.sampler,
        settings.views,
        rng,
        distance=(settings.distance[0] * scale, settings.distance[1] * scale),
        elevation=elevation,
        jitter=settings.jitter * scale,
        spiral_turns=settings.spiral_turns,
        target=target,
        azimuth=azimuth,
    )


def intrinsics(settings: RenderSettings) -> np.ndarray:
    """Centred square-pixel K (3, 3) for ``settings.resolution`` x ``settings.resolution`` at
    horizontal field of view ``settings.fov`` degrees (pixel-centre convention of conventions)."""
    return cv.K_from_fov(settings.fov, settings.resolution, settings.resolution)


__all__ = ["direction", "intrinsics", "sample_c2w", "sample_cameras"]
