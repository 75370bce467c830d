"""Metrics against closed-form answers on analytic shapes and images."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.metrics import (
    mesh_contains,
    mesh_iou,
    mesh_metrics,
    pointcloud_metrics,
    psnr,
    ssim,
    volumetric_iou,
)


def sphere_points(n: int, radius: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n points uniform on a sphere of the given radius, with outward unit normals."""
    normals = np.random.default_rng(seed).normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return radius * normals, normals


@pytest.fixture(scope="module")
def sphere_mesh() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=5, radius=0.3)


@pytest.mark.parametrize("gap", [0.015, -0.03])
def test_concentric_spheres(sphere_mesh: trimesh.Trimesh, gap: float) -> None:
    gt_points, gt_normals = sphere_points(50_000, 0.3 + gap, seed=1)
    m = mesh_metrics(sphere_mesh, gt_points, gt_normals, n_samples=50_000, seed=0)
    assert not m["empty_mesh"]
    for key in ("accuracy", "completeness", "chamfer_l1"):
        assert m[key] == pytest.approx(abs(gap), rel=0.03), key
    assert m["chamfer_l2"] == pytest.approx(gap**2, rel=0.06)
    assert m["normal_consistency"] > 0.995
    for tau in (0.005, 0.01, 0.02):
        expected = 1.0 if abs(gap) < tau else 0.0
        for key in ("precision", "recall", "fscore"):
            assert m[f"{key}@{tau:g}"] == pytest.approx(expected, abs=0.01), (key, tau)


def test_normal_consistency_sees_wrong_directions(sphere_mesh: trimesh.Trimesh) -> None:
    gt_points, gt_normals = sphere_points(20_000, 0.3, seed=2)
    flipped = mesh_metrics(sphere_mesh, gt_points, -gt_normals, n_samples=20_000)
    # Orientation does not count (|dot|), direction does: tangent normals score about 0.
    assert flipped["normal_consistency"] > 0.99
    tangent = np.cross(gt_normals, [0.0, 0.0, 1.0]) + 1e-9
    crossed = mesh_metrics(sphere_mesh, gt_points, tangent, n_samples=20_000)
    assert crossed["normal_consistency"] < 0.05
    without = mesh_metrics(sphere_mesh, gt_points, None, n_samples=1_000)
    assert np.isnan(without["normal_consistency"])


def test_accuracy_and_completeness_are_directional() -> None:
    # Prediction = half of the ground truth: perfectly accurate, half incomplete.
    gt, _ = sphere_points(20_000, 0.3, seed=3)
    pred = gt[gt[:, 2] > 0]
    m = pointcloud_metrics(pred, gt)
    assert m["accuracy"] == 0.0 and m["precision@0.01"] == 1.0
    assert m["completeness"] > 0.05
    assert m["recall@0.01"] == pytest.approx(0.5, abs=0.03)
    p, r = m["precision@0.01"], m["recall@0.01"]
    assert m["fscore@0.01"] == pytest.approx(2 * p * r / (p + r))


def test_empty_mesh_gives_worst_case() -> None:
    gt, normals = sphere_points(1_000, 0.3, seed=4)
    m = mesh_metrics(trimesh.Trimesh(), gt, normals)
    assert m["empty_mesh"] is True
    assert m["chamfer_l1"] == pytest.approx(np.sqrt(3))
    assert m["fscore@0.01"] == 0.0 and m["normal_consistency"] == 0.0
    assert mesh_iou(trimesh.Trimesh(), gt, np.ones(len(gt), bool)) == 0.0


def _box_volume_overlap(lo_a, hi_a, lo_b, hi_b) -> float:
    side = np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None)
    inter = np.prod(side)
    return inter / (np.prod(np.subtract(hi_a, lo_a)) + np.prod(np.subtract(hi_b, lo_b)) - inter)


LO_A, HI_A = np.array([-0.4, -0.3, -0.2]), np.array([0.2, 0.3, 0.25])
LO_B, HI_B = np.array([-0.1, -0.35, -0.3]), np.array([0.45, 0.2, 0.1])


def _inside(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((points > lo) & (points < hi), axis=1)


@pytest.fixture(scope="module")
def uniform_points() -> np.ndarray:
    return np.random.default_rng(5).uniform(-0.55, 0.55, size=(200_000, 3))


def test_volumetric_iou_of_boxes(uniform_points: np.ndarray) -> None:
    expected = _box_volume_overlap(LO_A, HI_A, LO_B, HI_B)
    iou = volumetric_iou(_inside(uniform_points, LO_A, HI_A), _inside(uniform_points, LO_B, HI_B))
    assert iou == pytest.approx(expected, abs=0.01)
    assert volumetric_iou(np.array([1, 0, 1]), np.array([1.0, 1.0, 0.0])) == pytest.approx(1 / 3)
    assert volumetric_iou(np.zeros(4, bool), np.zeros(4, bool)) == 1.0


def _box_mesh(lo: np.ndarray, hi: np.ndarray) -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=hi - lo, transform=trimesh.transformations.translation_matrix((hi + lo) / 2)
    )


@pytest.mark.parametrize("watertight", [True, False])
def test_mesh_iou_of_boxes(uniform_points: np.ndarray, watertight: bool) -> None:
    mesh = _box_mesh(LO_A, HI_A)
    if not watertight:
        # Open the box (drop one of its 12 triangles): the winding-number fallback must take over.
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[1:], process=False)
        assert not mesh.is_watertight
    occ_a = _inside(uniform_points, LO_A, HI_A)
    occ_b = _inside(uniform_points, LO_B, HI_B)
    inside = mesh_contains(mesh, uniform_points)
    assert np.mean(inside != occ_a) < 1e-3
    assert mesh_iou(mesh, uniform_points, occ_b) == pytest.approx(
        _box_volume_overlap(LO_A, HI_A, LO_B, HI_B), abs=0.01
    )


def test_psnr_closed_form() -> None:
    img = np.random.default_rng(6).uniform(0.0, 0.9, size=(32, 48, 3))
    for offset in (0.01, 0.05, 0.1):
        assert psnr(img, img + offset) == pytest.approx(20 * np.log10(1 / offset), abs=1e-6)


def test_ssim() -> None:
    rng = np.random.default_rng(7)
    img = rng.uniform(size=(40, 40, 3))
    assert ssim(img, img) == pytest.approx(1.0)
    noisy = np.clip(img + rng.normal(scale=0.2, size=img.shape), 0, 1)
    assert ssim(img, noisy) < 0.9
    assert ssim(img[..., 0], img[..., 0]) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        ssim(img, img[:-1])
