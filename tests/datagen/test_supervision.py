"""3D supervision: occupancy (fast path vs reference), uniform/near-surface/surface sampling."""

from __future__ import annotations

import functools

import igl
import numpy as np
import pytest
import trimesh

from datagen import supervision as sup
from datagen.shapes import generate, generate_room, to_canonical


@functools.cache
def shape(cls: str, seed: int) -> trimesh.Trimesh:
    return generate(cls, seed)[1]


@functools.cache
def canonical_room(seed: int) -> trimesh.Trimesh:
    params, mesh, _ = generate_room(seed)
    return to_canonical(mesh, params["loc"], params["scale"])


def test_uniform_points_fill_the_padded_cube() -> None:
    pts = sup.sample_uniform_points(200_000, padding=0.1, rng=0)
    assert pts.shape == (200_000, 3) and pts.dtype == np.float32
    assert np.abs(pts).max() <= 0.55
    assert np.abs(pts).max() > 0.549
    # Uniform in a cube of side 1.1: the share outside the unit cube is 1 - (1 / 1.1)^3.
    outside = (np.abs(pts) > 0.5).any(axis=1).mean()
    assert abs(outside - (1.0 - 1.1**-3)) < 0.005
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=0.005)
    np.testing.assert_array_equal(pts, sup.sample_uniform_points(200_000, padding=0.1, rng=0))
    assert np.abs(sup.sample_uniform_points(1000, padding=0.0, rng=1)).max() <= 0.5


def test_occupancy_of_a_box_matches_the_analytic_answer() -> None:
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.2))
    pts = sup.sample_uniform_points(50_000, rng=3).astype(np.float64)
    inside = np.all(np.abs(pts) < np.array([0.3, 0.2, 0.1]), axis=1)
    margin = np.min(np.abs(np.abs(pts) - np.array([0.3, 0.2, 0.1])), axis=1)
    clear = margin > 1e-6  # ignore points within float noise of the boundary
    assert 0.02 < inside.mean() < 0.05
    np.testing.assert_array_equal(sup.occupancy(box, pts)[clear], inside[clear])
    np.testing.assert_array_equal(sup.occupancy_reference(box, pts)[clear], inside[clear])


CASES = [("chair", 1), ("mug", 0), ("lamp", 2), ("car", 4), ("airplane", 5), ("bottle", 6)]


@pytest.mark.parametrize(("cls", "seed"), CASES)
def test_fast_occupancy_agrees_with_the_reference(cls: str, seed: int) -> None:
    mesh = shape(cls, seed)
    uniform = sup.sample_uniform_points(100_000, rng=seed)
    near = sup.sample_near_surface_points(mesh, 100_000, 0.005, rng=seed + 100)
    for pts in (uniform, near):
        fast = sup.occupancy(mesh, pts)
        ref = sup.occupancy_reference(mesh, pts)
        assert fast.dtype == bool and fast.shape == (100_000,)
        assert (fast == ref).mean() >= 0.999
    # Near-surface points straddle the surface: both labels occur in quantity.
    assert 0.2 < sup.occupancy(mesh, near).mean() < 0.8


def test_fast_occupancy_agrees_on_a_room() -> None:
    mesh = canonical_room(1)
    pts = sup.sample_uniform_points(100_000, rng=9)
    fast, ref = sup.occupancy(mesh, pts), sup.occupancy_reference(mesh, pts)
    assert (fast == ref).mean() >= 0.999
    assert fast.any()


def test_occupancy_refuses_a_leaky_mesh() -> None:
    box = trimesh.creation.box()
    leaky = trimesh.Trimesh(box.vertices, box.faces[:-1], process=False)
    with pytest.raises(ValueError, match="watertight"):
        sup.occupancy(leaky, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="watertight"):
        sup.occupancy_reference(leaky, np.zeros((3, 3)))


def test_surface_samples_lie_on_the_surface_with_outward_normals() -> None:
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.2))
    pts, normals = sup.sample_surface(box, 20_000, rng=5)
    assert pts.dtype == np.float32 and normals.dtype == np.float32
    half = np.array([0.3, 0.2, 0.1])
    # Each point lies on the face its normal belongs to: coordinate along the normal = +-half.
    axis = np.argmax(np.abs(normals), axis=1)
    sign = np.sign(normals[np.arange(len(axis)), axis])
    np.testing.assert_allclose(pts[np.arange(len(axis)), axis], sign * half[axis], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # Area-weighted: the two largest faces (0.6 x 0.4) hold 0.24 / 0.88 of the area.
    assert abs((axis == 2).mean() - 0.24 / 0.44) < 0.02
    p2, n2 = sup.sample_surface(box, 20_000, rng=5)
    np.testing.assert_array_equal(pts, p2)
    np.testing.assert_array_equal(normals, n2)


@pytest.mark.parametrize(("cls", "seed"), CASES[:4])
def test_shape_normals_point_outward(cls: str, seed: int) -> None:
    mesh = shape(cls, seed)
    pts, normals = sup.sample_surface(mesh, 20_000, rng=seed)
    eps = 1e-4  # canonical units; thinner than every feature of every class
    outside = sup.occupancy(mesh, pts + eps * normals)
    inside = sup.occupancy(mesh, pts - eps * normals)
    assert (~outside).mean() > 0.995
    assert inside.mean() > 0.995


def test_near_surface_points_are_near_the_surface() -> None:
    mesh = shape("mug", 0)
    near = sup.sample_near_surface_points(mesh, 5_000, 0.01, rng=1)
    assert near.dtype == np.float32 and near.shape == (5_000, 3)
    dist, _, _, _ = igl.signed_distance(
        near.astype(np.float64), np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)
    )
    dist = np.abs(dist)
    # Off a flat face the distance is |normal component of the noise|: mean sigma * sqrt(2 / pi)
    # (0.8 sigma); curvature and nearby faces only make the nearest surface closer.
    assert 0.3 * 0.01 < dist.mean() < 0.9 * 0.01
    assert dist.max() < 0.06


def test_make_supervision_layout_and_determinism() -> None:
    mesh = shape("chair", 1)
    out = sup.make_supervision(
        mesh, n_points=20_000, n_surface=10_000, near_surface_fraction=0.25, seed=4
    )
    assert set(out) == {"points", "occupancies", "surface_points", "normals"}
    assert out["points"].shape == (20_000, 3) and out["points"].dtype == np.float32
    assert out["occupancies"].shape == (20_000,) and out["occupancies"].dtype == bool
    assert out["surface_points"].shape == (10_000, 3) and out["surface_points"].dtype == np.float32
    assert out["normals"].shape == (10_000, 3) and out["normals"].dtype == np.float32
    np.testing.assert_array_equal(out["occupancies"], sup.occupancy(mesh, out["points"]))
    # The last quarter is near the surface: far more of it is inside than of the uniform part.
    assert out["occupancies"][15_000:].mean() > 5 * out["occupancies"][:15_000].mean()
    again = sup.make_supervision(
        mesh, n_points=20_000, n_surface=10_000, near_surface_fraction=0.25, seed=4
    )
    for key in out:
        np.testing.assert_array_equal(out[key], again[key])
    # Independent streams: a different surface count leaves the query points unchanged.
    other = sup.make_supervision(
        mesh, n_points=20_000, n_surface=500, near_surface_fraction=0.25, seed=4
    )
    np.testing.assert_array_equal(out["points"], other["points"])
    assert not np.array_equal(
        out["points"], sup.make_supervision(mesh, n_points=20_000, n_surface=10, seed=5)["points"]
    )


def test_to_onet_npz_round_trips(tmp_path) -> None:
    mesh = shape("bottle", 2)
    out = sup.make_supervision(mesh, n_points=1_001, n_surface=300, seed=0)
    points_npz, cloud_npz = sup.to_onet_npz(out, loc=[1.0, 2.0, 3.0], scale=0.5)
    np.savez(tmp_path / "points.npz", **points_npz)
    np.savez(tmp_path / "pointcloud.npz", **cloud_npz)
    p = np.load(tmp_path / "points.npz")
    occ = np.unpackbits(p["occupancies"])[: len(p["points"])].astype(bool)
    np.testing.assert_array_equal(occ, out["occupancies"])
    np.testing.assert_array_equal(p["loc"], np.float32([1, 2, 3]))
    assert p["scale"] == np.float32(0.5)
    c = np.load(tmp_path / "pointcloud.npz")
    np.testing.assert_array_equal(c["points"], out["surface_points"])
    np.testing.assert_array_equal(c["normals"], out["normals"])


def test_near_surface_fraction_is_validated() -> None:
    with pytest.raises(ValueError):
        sup.make_supervision(shape("mug", 0), n_points=10, n_surface=10, near_surface_fraction=1.5)
