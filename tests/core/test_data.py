"""core.data: occupancy and posed-view datasets, and the deterministic batch sampler."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from core.data import OccupancyDataset, PosedViewsDataset, StreamBatchSampler
from datagen import dataset as ds


def test_occupancy_item_shapes_and_labels(synthetic_dataset: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    occ = OccupancyDataset(d, "train", n_points=512, n_inputs=300, seed=3)
    assert len(occ) == 3 and occ.instance_ids == d.split("train")
    item = occ[0]
    assert item["inputs"].shape == (300, 3) and item["inputs"].dtype == np.float32
    assert item["points"].shape == (512, 3) and item["points"].dtype == np.float32
    assert item["occ"].shape == (512,) and item["occ"].dtype == np.float32
    assert item["idx"] == 0
    # The labels travel with their points (the sphere has radius 0.5 in the canonical frame).
    sphere = occ.instance_ids.index("sphere/000000")
    it = occ[sphere]
    inside = np.linalg.norm(it["points"], axis=1) < 0.5
    np.testing.assert_array_equal(it["occ"], inside.astype(np.float32))
    assert 0.2 < it["occ"].mean() < 0.6  # the sphere fills ~39% of the padded cube


def test_input_noise_has_the_configured_std(synthetic_dataset: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    sphere = ["sphere/000000"]
    clean = OccupancyDataset(d, None, instance_ids=sphere, n_inputs=3000, input_noise=0.0)[0]
    np.testing.assert_allclose(np.linalg.norm(clean["inputs"], axis=1), 0.5, atol=1e-6)
    noisy = OccupancyDataset(d, None, instance_ids=sphere, n_inputs=3000, input_noise=0.005)[0]
    # Isotropic noise of std s moves a point off a large sphere by ~N(0, s^2) along the normal.
    radial = np.linalg.norm(noisy["inputs"], axis=1) - 0.5
    assert abs(radial.mean()) < 5e-4
    assert 0.0045 < radial.std() < 0.0055


def test_items_are_a_function_of_seed_epoch_index(synthetic_dataset: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    a = OccupancyDataset(d, "train", n_points=256, n_inputs=100, seed=5)
    b = OccupancyDataset(d, "train", n_points=256, n_inputs=100, seed=5, cache=False)
    for key in [(0, 1), (3, 2), (7, 0)]:
        x, y = a[key], b[key]
        for k in ("inputs", "points", "occ"):
            np.testing.assert_array_equal(x[k], y[k])
    assert not np.array_equal(a[(0, 1)]["points"], a[(1, 1)]["points"])  # new epoch, new sample
    c = OccupancyDataset(d, "train", n_points=256, n_inputs=100, seed=6)
    assert not np.array_equal(a[(0, 1)]["inputs"], c[(0, 1)]["inputs"])  # new seed, new sample
    fixed = OccupancyDataset(d, "val", n_points=256, n_inputs=100, seed=5, fixed=True)
    np.testing.assert_array_equal(fixed[(0, 0)]["points"], fixed[(9, 0)]["points"])


def test_all_points_when_n_points_is_none(synthetic_dataset: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    full = OccupancyDataset(d, "val", n_points=None, n_inputs=None, input_noise=0.0)
    item = full[0]
    pts = d.instance("sphere/000001").load_points()
    np.testing.assert_array_equal(item["points"], pts.points)
    np.testing.assert_array_equal(item["occ"] > 0.5, pts.occupancies)
    assert len(item["inputs"]) == len(d.instance("sphere/000001").load_pointcloud().points)


def test_default_collate_builds_the_batch_the_models_take(synthetic_dataset: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    occ = OccupancyDataset(d, "train", n_points=64, n_inputs=32)
    sampler = StreamBatchSampler(len(occ), 2, seed=0, start=0, stop=3)
    batches = list(DataLoader(occ, batch_sampler=sampler))
    assert len(batches) == 3
    b = batches[0]
    assert b["inputs"].shape == (2, 32, 3) and b["points"].shape == (2, 64, 3)
    assert b["occ"].shape == (2, 64) and b["occ"].dtype == torch.float32
    assert b["idx"].tolist() == [k for _, k in sampler.batch(0)]


@pytest.mark.parametrize("n,batch", [(5, 2), (3, 3), (3, 7)])
def test_sampler_covers_every_item_once_per_epoch(n: int, batch: int) -> None:
    s = StreamBatchSampler(n, batch, seed=1, start=0, stop=12)
    keys = [k for b in s for k in b]
    assert all(len(b) == batch for b in s)
    per_epoch: dict[int, Counter] = {}
    for epoch, idx in keys:
        per_epoch.setdefault(epoch, Counter())[idx] += 1
    complete = [e for e in per_epoch if e < len(keys) // n]
    assert complete, "the test draws at least one full epoch"
    for e in complete:
        assert per_epoch[e] == Counter(range(n)), f"epoch {e} is not a permutation"
    # Orders differ between epochs (with overwhelming probability for n = 5; trivially for 3 the
    # check is skipped since 3! is small).
    if n >= 5:
        orders = [tuple(i for ep, i in keys if ep == e) for e in complete]
        assert len(set(orders)) > 1


def test_sampler_batches_depend_on_iteration_only() -> None:
    full = list(StreamBatchSampler(7, 3, seed=2, start=0, stop=10))
    tail = list(StreamBatchSampler(7, 3, seed=2, start=6, stop=10))
    assert tail == full[6:]
    other = list(StreamBatchSampler(7, 3, seed=3, start=0, stop=10))
    assert other != full


def test_posed_views(synthetic_dataset: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    views = PosedViewsDataset(d, "train")
    n_views = len(d.instance("box/000000").views())
    assert len(views) == 3 * n_views
    item = views[n_views + 1]
    inst = views.instances[item["instance"]]
    v = inst.views()[item["view"]]
    assert item["view"] == 1 and item["rgb"].shape == (v.height, v.width, 3)
    np.testing.assert_allclose(item["K"], v.K, rtol=1e-6)
    np.testing.assert_allclose(item["c2w"], v.c2w, atol=1e-6)
    rgba = inst.load_rgba(1)
    background = rgba[..., 3] == 0
    assert background.any() and (~background).any()
    np.testing.assert_array_equal(item["rgb"][background], 1.0)  # white where transparent
    np.testing.assert_allclose(
        item["rgb"][~background], rgba[~background][:, :3] / 255.0, atol=1e-6
    )
    few = PosedViewsDataset(d, "test", views=[0, 2])
    assert [it["view"] for it in few] == [0, 2]
    with pytest.raises(ds.DatasetError, match="has no view 99"):
        PosedViewsDataset(d, "test", views=[99])


def _write_cloud(root: Path, iid: str, points: np.ndarray) -> Path:
    path = root / iid / ds.POINTCLOUD
    normals = np.zeros_like(points)
    if len(points):
        normals[:, 2] = 1.0
    np.savez(
        path,
        points=points.astype(np.float32),
        normals=normals.astype(np.float32),
        loc=np.zeros(3, np.float32),
        scale=np.float32(1.0),
    )
    return path


def test_nan_or_empty_point_cloud_fails_at_construction_naming_the_file(copy_dataset) -> None:
    root = copy_dataset()
    bad = np.full((10, 3), np.nan)
    path = _write_cloud(root, "box/000001", bad)
    with pytest.raises(ds.DatasetError, match="NaN") as err:
        OccupancyDataset(ds.Dataset(root), "train")
    assert err.value.path == path
    path = _write_cloud(root, "box/000001", np.zeros((0, 3)))
    with pytest.raises(ds.DatasetError, match="empty") as err:
        OccupancyDataset(ds.Dataset(root), "train")
    assert err.value.path == path


def test_empty_points_npz_is_rejected(copy_dataset) -> None:
    root = copy_dataset()
    ds.write_points(root / "box/000000" / ds.POINTS, ds.Points(np.zeros((0, 3)), np.zeros(0, bool)))
    with pytest.raises(ds.DatasetError, match="no query points"):
        OccupancyDataset(ds.Dataset(root), "train")
