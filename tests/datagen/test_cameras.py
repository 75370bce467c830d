"""Camera samplers: look-at, ranges, hemisphere, spread, poles, determinism (bpy-free)."""

import numpy as np
import pytest

from datagen import cameras as C
from datagen import conventions as cv
from datagen.settings import CAMERA_SAMPLERS, RenderSettings

W = 128


def _elevation(c2w: np.ndarray, target) -> float:
    v = c2w[:3, 3] - np.asarray(target, float)
    return float(np.degrees(np.arcsin(v[2] / np.linalg.norm(v))))


@pytest.mark.parametrize("sampler", CAMERA_SAMPLERS)
def test_cameras_look_at_target_and_stay_in_range(sampler) -> None:
    settings = RenderSettings(
        views=40, resolution=W, sampler=sampler, distance=(1.5, 2.5), elevation=(-20.0, 60.0)
    )
    target = np.array([0.3, -0.2, 0.1])
    poses = C.sample_cameras(settings, np.random.default_rng(3), target=target)
    K = C.intrinsics(settings)
    assert len(poses) == 40
    for c2w in poses:
        cv.check_c2w(c2w, tol=1e-9)
        uv, z = cv.project(target[None], K, c2w)
        assert z[0] > 0
        np.testing.assert_allclose(uv[0], [W / 2, W / 2], atol=1e-6)
        d = np.linalg.norm(c2w[:3, 3] - target)
        assert 1.5 - 1e-9 <= d <= 2.5 + 1e-9
        assert -20.0 - 1e-6 <= _elevation(c2w, target) <= 60.0 + 1e-6
        # image-up is world +Z: the camera's x axis is horizontal, its y axis points down
        assert abs(c2w[2, 0]) < 1e-9 and c2w[2, 1] <= 1e-9


def test_jitter_moves_target_within_bound() -> None:
    jitter = 0.05
    settings = RenderSettings(views=60, resolution=W, jitter=jitter, distance=(1.6, 2.0))
    poses = C.sample_cameras(settings, np.random.default_rng(0))
    K = C.intrinsics(settings)
    offsets = []
    for c2w in poses:
        uv, _ = cv.project(np.zeros((1, 3)), K, c2w)
        off = np.linalg.norm(uv[0] - W / 2)
        # A cube of half-size j seen from >= d - sqrt(3) j subtends at most this many pixels.
        bound = K[0, 0] * np.sqrt(3) * jitter / (1.6 - np.sqrt(3) * jitter)
        assert off <= bound + 1e-6
        offsets.append(off)
    assert max(offsets) > 1.0  # the jitter really moved the look-at point


def test_scale_and_target_scale_distances() -> None:
    s = RenderSettings(views=10, distance=(1.0, 1.2), jitter=0.0)
    poses = C.sample_cameras(s, np.random.default_rng(1), scale=5.0, target=(1, 2, 3))
    d = [np.linalg.norm(p[:3, 3] - [1, 2, 3]) for p in poses]
    assert min(d) >= 5.0 - 1e-9 and max(d) <= 6.0 + 1e-9


def test_hemisphere_never_below_target() -> None:
    s = RenderSettings(views=200, sampler="hemisphere", elevation=(-60.0, 90.0))
    target = (0.0, 0.0, 0.25)
    poses = C.sample_cameras(s, np.random.default_rng(5), target=target)
    z = np.array([p[2, 3] for p in poses])
    assert z.min() >= 0.25
    assert z.max() > 1.5  # reaches high elevations too
    with pytest.raises(ValueError):
        C.sample_cameras(
            RenderSettings(sampler="hemisphere", elevation=(-60.0, -10.0)), np.random.default_rng(0)
        )


def _min_pairwise_angle(poses) -> float:
    u = np.array([p[:3, 3] / np.linalg.norm(p[:3, 3]) for p in poses])
    cos = u @ u.T
    np.fill_diagonal(cos, -1.0)
    return float(np.degrees(np.arccos(np.clip(cos.max(), -1, 1))))


def test_fibonacci_is_well_spread() -> None:
    n = 100
    s = RenderSettings(views=n, sampler="fibonacci", elevation=(-90.0, 90.0), distance=(2.0, 2.0))
    fib = _min_pairwise_angle(C.sample_cameras(s, np.random.default_rng(0)))
    # n equal caps cover the sphere at spacing ~ sqrt(4 pi / n) rad; a Fibonacci lattice keeps a
    # large fraction of it, while uniform random points clump (min angle shrinks like 1/n).
    ideal = np.degrees(np.sqrt(4 * np.pi / n))
    assert fib > 0.5 * ideal, (fib, ideal)
    rand = _min_pairwise_angle(
        C.sample_cameras(RenderSettings(views=n, elevation=(-90.0, 90.0)), np.random.default_rng(0))
    )
    assert fib > 2 * rand


def test_spiral_goes_pole_to_pole_and_turns() -> None:
    n = 61
    s = RenderSettings(
        views=n, sampler="spiral", elevation=(-90.0, 90.0), spiral_turns=3.0, distance=(2.0, 2.0)
    )
    poses = C.sample_cameras(s, np.random.default_rng(0))
    el = np.array([_elevation(p, (0, 0, 0)) for p in poses])
    np.testing.assert_allclose(el[[0, -1]], [90.0, -90.0], atol=1e-6)
    assert np.all(np.diff(el) < 0)  # monotone from the top pole to the bottom one
    az = np.unwrap(np.array([np.arctan2(p[1, 3], p[0, 3]) for p in poses[1:-1]]))
    np.testing.assert_allclose(
        abs(az[-1] - az[0]) / (2 * np.pi), 3.0 * (n - 3) / (n - 1), atol=1e-6
    )
    # the spiral's directions do not depend on the generator
    other = C.sample_cameras(s, np.random.default_rng(99))
    np.testing.assert_allclose(np.array(poses), np.array(other), atol=1e-12)


@pytest.mark.parametrize("sampler", CAMERA_SAMPLERS)
def test_poles_are_valid_poses(sampler) -> None:
    """Elevations of exactly +/-90 degrees (view parallel to up) still give rigid poses that look
    at the target, with and without jitter."""
    K = C.intrinsics(RenderSettings(resolution=W))
    for el in ((90.0, 90.0), (-90.0, -90.0)):
        if sampler == "hemisphere" and el[1] < 0:
            continue
        for jitter in (0.0, 1e-9):
            poses = C.sample_c2w(sampler, 5, np.random.default_rng(0), elevation=el, jitter=jitter)
            for c2w in poses:
                cv.check_c2w(c2w, tol=1e-9)
                uv, z = cv.project(np.zeros((1, 3)), K, c2w)
                assert z[0] > 0
                np.testing.assert_allclose(uv[0], [W / 2, W / 2], atol=1e-4)


def test_pole_fallback_matches_limit() -> None:
    """The fallback up vector is the limit of the +Z construction: a camera 1e-7 degrees off the
    pole (regular look_at) and one exactly at it (fallback) have the same orientation."""
    target = np.zeros(3)
    for az in (0.0, 45.0, 123.0, 300.0):
        for el in (90.0, -90.0):
            u_pole = C.direction(np.array([az]), np.array([el]))[0]
            u_off = C.direction(np.array([az]), np.array([el - np.sign(el) * 1e-3]))[0]
            pole = C._pose(target, u_pole, 2.0, np.zeros(3), az, el)
            off = cv.look_at(2.0 * u_off, target)
            np.testing.assert_allclose(pole[:3, :3], off[:3, :3], atol=1e-4)


@pytest.mark.parametrize("sampler", CAMERA_SAMPLERS)
def test_deterministic(sampler) -> None:
    s = RenderSettings(views=12, sampler=sampler, jitter=0.03)
    a = C.sample_cameras(s, np.random.default_rng(42))
    b = C.sample_cameras(s, np.random.default_rng(42))
    c = C.sample_cameras(s, np.random.default_rng(43))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_intrinsics_centred() -> None:
    K = C.intrinsics(RenderSettings(resolution=96, fov=40.0))
    np.testing.assert_allclose(K, cv.K_from_fov(40.0, 96, 96))
    assert K[0, 2] == 48.0 and K[1, 2] == 48.0


def test_bad_ranges_rejected() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError):
        C.sample_c2w("sphere", 4, rng, distance=(2.0, 1.0))
    with pytest.raises(ValueError):
        C.sample_c2w("sphere", 4, rng, elevation=(10.0, 100.0))
    with pytest.raises(ValueError):
        C.sample_c2w("sphere", 4, rng, distance=(0.1, 0.2), jitter=0.1)
    with pytest.raises(ValueError):
        C.sample_c2w("grid", 4, rng)


@pytest.mark.parametrize("sampler", CAMERA_SAMPLERS)
def test_azimuth_range_and_min_elevation(sampler) -> None:
    s = RenderSettings(views=50, sampler=sampler, elevation=(-40.0, 70.0))
    poses = C.sample_cameras(
        s, np.random.default_rng(2), azimuth=(-135.0, -45.0), min_elevation=10.0
    )
    az = np.array([np.degrees(np.arctan2(p[1, 3], p[0, 3])) for p in poses])
    el = np.array([_elevation(p, (0, 0, 0)) for p in poses])
    assert az.min() >= -135.0 - 1e-6 and az.max() <= -45.0 + 1e-6
    assert az.max() - az.min() > 45.0  # spread over the range, not collapsed
    assert el.min() >= 10.0 - 1e-6 and el.max() <= 70.0 + 1e-6
    with pytest.raises(ValueError):
        C.sample_c2w(sampler, 3, np.random.default_rng(0), azimuth=(10.0, 10.0))
