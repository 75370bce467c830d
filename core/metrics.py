"""Evaluation metrics as in the ONet / ConvONet evaluation code (`im2mesh/eval.py`).

Meshes and points are in the canonical object frame (longest side 1), so distances are in units
of that frame; papers report Chamfer-L1 x 10. Images are float (H, W, 3) (or (H, W)) in [0, 1].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from skimage import metrics as skmetrics

# The worst-case values an empty prediction gets here: the diagonal of the unit cube as the distance,
# squared for the L2 variants; normal consistency and F-scores their worst valid value, 0. `core
# eval` reports means over the non-empty meshes and, separately, a penalised mean that counts
# empty meshes at these values (this project's convention, not a published one).
_EMPTY_DISTANCE = float(np.sqrt(3.0))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _nearest(
    src: np.ndarray, src_normals: np.ndarray | None, tgt: np.ndarray, tgt_normals: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None]:
    """For each src point: Euclidean distance to its nearest tgt point and |n_src . n_tgt| there."""
    dist, idx = cKDTree(tgt).query(src, k=1)
    if src_normals is None or tgt_normals is None:
        return dist, None
    # |dot|: a method may orient its normals either way; consistency measures the surface direction.
    return dist, np.abs((_unit(src_normals) * _unit(tgt_normals)[idx]).sum(-1))


def pointcloud_metrics(
    pred_points: np.ndarray,
    gt_points: np.ndarray,
    pred_normals: np.ndarray | None = None,
    gt_normals: np.ndarray | None = None,
    thresholds: Sequence[float] = (0.005, 0.01, 0.02),
) -> dict[str, float]:
    """Accuracy, completeness, Chamfer, normal consistency, precision/recall/F-score of two clouds.

    pred_points (P, 3), gt_points (N, 3), optional unit-free normals of the same lengths.
    Keys: accuracy (mean pred -> gt nearest distance), completeness (gt -> pred), chamfer_l1 =
    (accuracy + completeness) / 2, accuracy_l2 / completeness_l2 / chamfer_l2 (squared distances),
    normal_accuracy / normal_completeness / normal_consistency (their mean; NaN without normals),
    and for each tau: precision@tau (share of pred within tau of gt, distance <= tau), recall@tau
    (the other way), fscore@tau = 2PR / (P + R) (0 when P + R = 0). tau is printed with %g, e.g.
    "fscore@0.01".
    """
    pred_points = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    gt_points = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if len(gt_points) == 0:
        raise ValueError("ground-truth point cloud is empty")
    if len(pred_points) == 0:
        out = {
            "accuracy": _EMPTY_DISTANCE,
            "completeness": _EMPTY_DISTANCE,
            "chamfer_l1": _EMPTY_DISTANCE,
            "accuracy_l2": 3.0,
            "completeness_l2": 3.0,
            "chamfer_l2": 3.0,
            "normal_accuracy": 0.0,
            "normal_completeness": 0.0,
            "normal_consistency": 0.0,
        }
        for tau in thresholds:
            out.update({f"precision@{tau:g}": 0.0, f"recall@{tau:g}": 0.0, f"fscore@{tau:g}": 0.0})
        return out

    completeness, normals_comp = _nearest(gt_points, gt_normals, pred_points, pred_normals)
    accuracy, normals_acc = _nearest(pred_points, pred_normals, gt_points, gt_normals)
    out = {
        "accuracy": float(accuracy.mean()),
        "completeness": float(completeness.mean()),
        "accuracy_l2": float((accuracy**2).mean()),
        "completeness_l2": float((completeness**2).mean()),
    }
    out["chamfer_l1"] = 0.5 * (out["accuracy"] + out["completeness"])
    out["chamfer_l2"] = 0.5 * (out["accuracy_l2"] + out["completeness_l2"])
    if normals_acc is not None and normals_comp is not None:
        out["normal_accuracy"] = float(normals_acc.mean())
        out["normal_completeness"] = float(normals_comp.mean())
        out["normal_consistency"] = 0.5 * (out["normal_accuracy"] + out["normal_completeness"])
    else:
        out["normal_accuracy"] = out["normal_completeness"] = out["normal_consistency"] = np.nan
    for tau in thresholds:
        precision = float((accuracy <= tau).mean())
        recall = float((completeness <= tau).mean())
        fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
        out[f"precision@{tau:g}"] = precision
        out[f"recall@{tau:g}"] = recall
        out[f"fscore@{tau:g}"] = fscore
    return out


def mesh_metrics(
    pred_mesh: trimesh.Trimesh,
    gt_points: np.ndarray,
    gt_normals: np.ndarray | None,
    n_samples: int = 100_000,
    thresholds: Sequence[float] = (0.005, 0.01, 0.02),
    seed: int = 0,
) -> dict[str, float | bool]:
    """Surface metrics of a predicted mesh against a ground-truth oriented point cloud.

    Samples n_samples points uniformly by area on pred_mesh (seeded), with the normals of the
    faces they lie on, then calls pointcloud_metrics (see there for the keys). gt_points (N, 3)
    and gt_normals (N, 3) come from the dataset's surface point cloud (`pointcloud.npz`).
    "empty_mesh" is True when pred_mesh has no faces of positive area; the values are then the
    worst-case ones (distances sqrt(3), scores 0) instead of an exception.
    """
    empty = len(pred_mesh.faces) == 0 or not float(pred_mesh.area) > 0
    if empty:
        points, normals = np.zeros((0, 3)), np.zeros((0, 3))
    else:
        points, face_index = trimesh.sample.sample_surface(pred_mesh, n_samples, seed=seed)
        normals = pred_mesh.face_normals[face_index]
    out: dict[str, float | bool] = dict(
        pointcloud_metrics(points, gt_points, normals, gt_normals, thresholds)
    )
    out["empty_mesh"] = bool(empty)
    return out


def volumetric_iou(occ_pred: np.ndarray, occ_gt: np.ndarray) -> float:
    """|pred & gt| / |pred | gt| over the same query points; (N,) bool (or {0, 1}, cut at 0.5).

    Two empty sets agree perfectly: IoU 1.
    """
    pred = np.asarray(occ_pred) >= 0.5
    gt = np.asarray(occ_gt) >= 0.5
    if pred.shape != gt.shape:
        raise ValueError(f"shapes differ: {pred.shape} vs {gt.shape}")
    union = np.count_nonzero(pred | gt)
    return 1.0 if union == 0 else np.count_nonzero(pred & gt) / union


def mesh_contains(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Inside test of points (N, 3) against a mesh -> (N,) bool.

    Watertight meshes: trimesh's ray-parity `contains`. Otherwise (holes, self-intersections,
    unmerged vertices): generalised winding number > 0.5 via libigl's fast winding number, which
    degrades gracefully on open surfaces where parity tests break.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(mesh.faces) == 0:
        return np.zeros(len(points), dtype=bool)
    if mesh.is_watertight:
        return np.asarray(mesh.contains(points), dtype=bool)
    import igl  # only needed for open meshes; keeps `import core.metrics` light

    winding = igl.fast_winding_number(
        np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        np.ascontiguousarray(mesh.faces, dtype=np.int64),
        np.ascontiguousarray(points),
    )
    return winding > 0.5


def mesh_iou(pred_mesh: trimesh.Trimesh, points: np.ndarray, occ_gt: np.ndarray) -> float:
    """Volumetric IoU of the inside of pred_mesh vs ground-truth labels at points (N, 3).

    points and occ_gt (N,) are the dataset's uniform occupancy samples (`points.npz`). An empty
    mesh contains nothing, so it scores 0 unless the ground truth is empty too.
    """
    return volumetric_iou(mesh_contains(pred_mesh, points), occ_gt)


def _check_images(img_a: np.ndarray, img_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(img_a, dtype=np.float64)
    b = np.asarray(img_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise ValueError(f"expected two (H, W[, C]) images of one shape, got {a.shape}, {b.shape}")
    return a, b


def psnr(img_a: np.ndarray, img_b: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB of two [0, 1] images: 10 log10(1 / MSE)."""
    a, b = _check_images(img_a, img_b)
    return float(skmetrics.peak_signal_noise_ratio(a, b, data_range=1.0))


def ssim(img_a: np.ndarray, img_b: np.ndarray) -> float:
    """Structural similarity of two [0, 1] images (scikit-image defaults: 7x7 uniform window)."""
    a, b = _check_images(img_a, img_b)
    channel_axis = -1 if a.ndim == 3 else None
    return float(skmetrics.structural_similarity(a, b, data_range=1.0, channel_axis=channel_axis))
