"""Mesh extraction on analytic occupancy fields: dense grid, marching cubes, MISE."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from core.extract import (
    dense_grid_values,
    extract_mesh,
    lattice_to_world,
    marching_cubes,
    mise,
    mise_grid,
)

BOX = 1.1
SHARPNESS = 100.0  # log-odds per unit of signed distance: ~0.9 per fine voxel at 128^3
FINE_VOXEL = BOX / 128


def _prob(sdf: np.ndarray) -> np.ndarray:
    """Occupancy probability from a signed distance (negative inside)."""
    return 1.0 / (1.0 + np.exp(SHARPNESS * sdf))


def sphere_sdf(p: np.ndarray, radius: float = 0.35) -> np.ndarray:
    return np.linalg.norm(p, axis=1) - radius


def box_sdf(p: np.ndarray, half: tuple[float, float, float] = (0.3, 0.2, 0.25)) -> np.ndarray:
    q = np.abs(p) - np.asarray(half)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def torus_sdf(p: np.ndarray, major: float = 0.3, minor: float = 0.1) -> np.ndarray:
    ring = np.linalg.norm(p[:, :2], axis=1) - major
    return np.hypot(ring, p[:, 2]) - minor


SHAPES = {"sphere": sphere_sdf, "box": box_sdf, "torus": torus_sdf}


def field(name: str):
    sdf = SHAPES[name]
    return lambda p: _prob(sdf(p))


def surface_offset(threshold: float) -> float:
    """Signed distance of the iso-surface {prob = threshold}: prob = sigmoid(-k d)."""
    return -np.log(threshold / (1 - threshold)) / SHARPNESS


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_mise_matches_dense(name: str) -> None:
    fn = field(name)
    threshold = 0.2
    grid, n_mise = mise_grid(fn, 32, 2, threshold, BOX)
    dense = dense_grid_values(fn, 129, BOX)
    # Every lattice point lands on the side of the threshold that evaluating it would give.
    assert np.array_equal(grid > threshold, dense > threshold)

    v_mise, f_mise, n_eval = mise(fn, 32, 2, threshold, BOX)
    mesh_dense = extract_mesh(fn, "dense", 32, 2, threshold, BOX)
    assert n_eval == n_mise
    assert mesh_dense.metadata["n_evaluated"] == 129**3
    ratio = n_eval / 129**3
    print(f"{name}: MISE evaluated {n_eval} of {129**3} points (ratio {ratio:.3f})")
    assert ratio < 0.5
    d_md = cKDTree(mesh_dense.vertices).query(v_mise)[0].max()
    d_dm = cKDTree(v_mise).query(mesh_dense.vertices)[0].max()
    assert max(d_md, d_dm) < 0.5 * FINE_VOXEL
    assert len(f_mise) == len(mesh_dense.faces)


def test_sphere_radius_orientation_and_volume() -> None:
    threshold = 0.2
    mesh = extract_mesh(field("sphere"), "mise", 32, 2, threshold, BOX)
    radius = 0.35 + surface_offset(threshold)
    r = np.linalg.norm(mesh.vertices, axis=1)
    print(f"sphere radius error max {np.abs(r - radius).max() / FINE_VOXEL:.3f} voxel")
    assert np.abs(r - radius).max() < 0.1 * FINE_VOXEL
    assert mesh.is_watertight
    # Outward winding: positive signed volume close to the ball's, normals along +radial.
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.01)
    centroids = mesh.triangles_center
    radial = (mesh.face_normals * centroids).sum(1) / np.linalg.norm(centroids, axis=1)
    assert radial.min() > 0.9


@pytest.mark.parametrize("name", ["box", "torus"])
def test_outward_normals_other_shapes(name: str) -> None:
    mesh = extract_mesh(field(name), "mise", 16, 2, 0.5, BOX)
    assert mesh.is_watertight
    assert mesh.volume > 0
    # Stepping a cell along the normal leaves the shape, stepping against it enters (a few faces
    # that bevel the box's sharp edges sit too deep inside for this).
    sdf = SHAPES[name]
    step = BOX / 64
    centres, normals = mesh.triangles_center, mesh.face_normals
    assert np.mean(sdf(centres + step * normals) > 0) > 0.98
    assert np.mean(sdf(centres - step * normals) < 0) > 0.98


def test_box_closed_form_volume() -> None:
    mesh = extract_mesh(field("box"), "dense", threshold=0.5, resolution=65)
    # Sharp edges are cut by marching cubes, so the volume is a little below 0.6 * 0.4 * 0.5.
    assert mesh.volume == pytest.approx(0.6 * 0.4 * 0.5, rel=0.03)


def test_marching_cubes_maps_lattice_to_world() -> None:
    # A linear field: the iso-surface is the plane x = 0.123 exactly, wherever it is sampled.
    n = 23
    index = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = lattice_to_world(index, n - 1, BOX)[:, 0].astype(np.float64).reshape(n, n, n)
    verts, faces = marching_cubes(0.123 - x, 0.0, BOX)  # occupied where x < 0.123
    interior = np.all(np.abs(verts) < BOX / 2 - 1e-6, axis=1)
    assert interior.sum() > 100
    assert np.allclose(verts[interior, 0], 0.123, atol=1e-5)
    # Caps from the padding close the slab on the box faces, and the solid is x in [-0.55, 0.123].
    mesh = trimesh.Trimesh(verts, faces, process=True)  # merging must not tear the box corners
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx((0.123 + BOX / 2) * BOX**2, rel=1e-3)
    cell = BOX / (n - 1)
    assert verts.min() >= -BOX / 2 - 1e-3 * cell and verts.max() <= BOX / 2 + 1e-3 * cell


def test_shape_cut_by_box_is_closed() -> None:
    # A ball bigger than the box: the box faces cap it, the mesh is the whole box.
    mesh = extract_mesh(lambda p: _prob(sphere_sdf(p, radius=2.0)), "mise", 8, 1, 0.5, BOX)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(BOX**3, rel=1e-3)


def test_empty_field_gives_empty_mesh() -> None:
    verts, faces, n_eval = mise(lambda p: np.zeros(len(p)), 8, 2, 0.5, BOX)
    assert verts.shape == (0, 3) and faces.shape == (0, 3)
    assert n_eval == 9**3  # nothing straddles, so only the coarse corners are evaluated
    assert len(extract_mesh(lambda p: np.zeros(len(p)), "dense", resolution=9).faces) == 0


def test_dense_grid_values_points_and_batching() -> None:
    n = 7
    values = dense_grid_values(lambda p: p[:, 0] + 10 * p[:, 1] + 100 * p[:, 2], n, 2.0, batch=50)
    axis = np.linspace(-1, 1, n)
    expected = axis[:, None, None] + 10 * axis[None, :, None] + 100 * axis[None, None, :]
    assert values.shape == (n, n, n)
    assert np.allclose(values, expected, atol=1e-4)


def test_mise_evaluates_each_point_once_and_counts_them() -> None:
    seen: list[np.ndarray] = []

    def fn(p: np.ndarray) -> np.ndarray:
        seen.append(p.copy())
        return _prob(torus_sdf(p))

    _, _, n_eval = mise(fn, 16, 2, 0.5, BOX, batch=777)
    points = np.concatenate(seen)
    assert len(points) == n_eval
    assert len(np.unique(points, axis=0)) == n_eval
    # Every evaluated point is a lattice point of the fine 64^3 grid.
    index = (points / BOX + 0.5) * 64
    assert np.allclose(index, np.round(index), atol=1e-3)


def test_mise_without_refinement_is_dense() -> None:
    fn = field("torus")
    grid, n_eval = mise_grid(fn, 24, 0, 0.5, BOX)
    assert n_eval == 25**3
    assert np.array_equal(grid, dense_grid_values(fn, 25, BOX))


def test_dilation_refines_more_and_agrees() -> None:
    fn = field("torus")
    grid0, n0 = mise_grid(fn, 16, 2, 0.5, BOX)
    grid1, n1 = mise_grid(fn, 16, 2, 0.5, BOX, dilation=1)
    assert n1 > n0
    assert np.array_equal(grid0 > 0.5, grid1 > 0.5)


def test_refinement_creeps_along_thin_parts() -> None:
    # A box with a fin thinner than a coarse cell (0.034) lying between two coarse lattice planes:
    # no coarse corner is inside the fin, so only the authors' rule (a leaf also splits when points
    # evaluated on its boundary for a refined neighbour disagree with its corners) can find it,
    # creeping out from the box one coarse cell per round.
    z0, half_thickness = 0.55 - 15.5 * BOX / 32, 0.01  # midway between coarse planes z = 0, 0.034

    def fin_box_sdf(p: np.ndarray) -> np.ndarray:
        fin = box_sdf(p - np.array([0.32, 0.0, z0]), (0.13, 0.15, half_thickness))
        return np.minimum(box_sdf(p, (0.2, 0.2, 0.2)), fin)

    def fn(p: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(1000.0 * fin_box_sdf(p)))

    dense = dense_grid_values(fn, 129, BOX) > 0.5
    coarse = dense[::4, ::4, ::4]
    fin_lattice = np.abs(np.linspace(-BOX / 2, BOX / 2, 129) - z0) < half_thickness
    assert not coarse[:, :, fin_lattice[::4]].any()  # the coarse lattice misses the fin ...
    assert dense[110, 64, fin_lattice].all()  # ... which the fine lattice sees at x = 0.395
    grid, n_eval = mise_grid(fn, 32, 2, 0.5, BOX)
    assert np.array_equal(grid > 0.5, dense)
    assert n_eval < 0.5 * 129**3
