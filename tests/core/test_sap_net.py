"""Learning-based SAP (issue 11): offsets and normals from ConvONet features, DPSR, MSE to the
ground truth's indicator grid (made by DPSR of the dense surface samples and cached by sha256),
trained, reconstructed and evaluated through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from core.cli import main
from core.methods.sap_net import (
    IndicatorCache,
    SAPNet,
    SAPNetConfig,
    SAPNetModelConfig,
    indicator_grid,
)
from datagen import dataset as ds

SMALL = SAPNetModelConfig(
    features="triplane",
    plane_resolution=8,
    c_dim=8,
    encoder_hidden=8,
    unet_depth=2,
    unet_filters=8,
    decoder_hidden=8,
    decoder_blocks=2,
    n_offsets=3,
    psr_resolution=32,
)


@pytest.fixture(autouse=True)
def _cache_in_tmp(tmp_path: Path, monkeypatch) -> Path:
    monkeypatch.setenv("NS_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _sphere(n: int, radius: float = 0.35, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (radius * d).astype(np.float32), d.astype(np.float32)


def test_every_parameter_gets_a_gradient_and_offsets_stay_local() -> None:
    torch.manual_seed(0)
    model = SAPNet(SAPNetConfig(model=SMALL))
    pts, _ = _sphere(200)
    inputs = torch.as_tensor(np.stack([pts, 0.8 * pts]))  # (2, 200, 3)
    points, normals = model.oriented_points(inputs)
    assert points.shape == normals.shape == (2, 600, 3)
    moved = points.view(2, 200, 3, 3) - inputs[:, :, None]
    assert moved.abs().max() <= SMALL.offset_scale + 1e-7
    torch.testing.assert_close(normals.norm(dim=-1), torch.ones(2, 600))
    chi = model(inputs)
    assert chi.shape == (2, 32, 32, 32)
    gt = torch.as_tensor(np.stack([indicator_grid(*_sphere(5000), 32)] * 2))
    loss, stats = model.loss({"inputs": inputs, "chi": gt})
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert stats["loss"] == pytest.approx(float(loss.detach()))


def test_the_ground_truth_grid_is_negative_inside_and_half_at_the_corner() -> None:
    from core.dpsr import interpolate, unit_from_canonical

    chi = indicator_grid(*_sphere(20_000), 64)
    assert chi[0, 0, 0] == pytest.approx(0.5)
    q = np.random.default_rng(1).uniform(-0.5, 0.5, size=(4000, 3)).astype(np.float32)
    at = interpolate(torch.as_tensor(chi)[None], unit_from_canonical(torch.as_tensor(q))[None])[0]
    inside = np.linalg.norm(q, axis=1) < 0.35
    agree = ((at.numpy() < 0) == inside).mean()
    assert agree > 0.97, agree


def test_the_indicator_cache_is_keyed_by_the_files_content(tmp_path: Path) -> None:
    pts, nrm = _sphere(3000)
    f = tmp_path / "pointcloud.npz"
    np.savez(f, points=pts, normals=nrm)
    cache = IndicatorCache(16, tmp_path / "c")
    a = cache.get(f, pts, nrm)
    (stored,) = (tmp_path / "c").iterdir()
    np.testing.assert_array_equal(np.load(stored), a)
    fresh = IndicatorCache(16, tmp_path / "c")  # a new process reads the file, not the points
    np.testing.assert_array_equal(fresh.get(f, pts * 0, nrm), a)
    stored.write_bytes(b"damaged")  # made again
    np.testing.assert_array_equal(IndicatorCache(16, tmp_path / "c").get(f, pts, nrm), a)
    np.savez(f, points=0.5 * pts, normals=nrm)  # new content, new grid
    b = IndicatorCache(16, tmp_path / "c").get(f, 0.5 * pts, nrm)
    assert not np.array_equal(a, b) and len(list((tmp_path / "c").iterdir())) == 2


def test_training_fits_one_shape() -> None:
    """Forty Adam steps on one noisy sphere cut the indicator MSE by more than half."""
    torch.manual_seed(0)
    model = SAPNet(SAPNetConfig(model=SMALL))
    dense, normals = _sphere(20_000)
    gt = torch.as_tensor(indicator_grid(dense, normals, 32))[None]
    rng = np.random.default_rng(0)
    inputs = dense[rng.choice(len(dense), 500)] + rng.normal(0, 0.005, (500, 3))
    batch = {"inputs": torch.as_tensor(inputs, dtype=torch.float32)[None], "chi": gt}
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], (losses[0], losses[-1])


def test_train_reconstruct_eval_through_the_cli(
    synthetic_dataset: Path, tmp_path: Path, _cache_in_tmp: Path
) -> None:
    out = tmp_path / "run"
    flags = [
        "--model.features", "triplane", "--model.plane-resolution", "8", "--model.c-dim", "8",
        "--model.encoder-hidden", "8", "--model.unet-depth", "2", "--model.unet-filters", "8",
        "--model.decoder-hidden", "8", "--model.n-offsets", "2", "--model.psr-resolution", "32",
        "--data.n-inputs", "256", "--batch-size", "2",
    ]  # fmt: skip
    argv = ["train", "sap-learned", "--dataset", str(synthetic_dataset), "--out", str(out)]
    argv += ["--iterations", "4", "--validate-every", "2", "--checkpoint-every", "2"]
    assert main([*argv, "--val-points", "500", "--no-progress-bar", *flags]) == 0
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert any("val_iou" in rec for rec in log), log
    n_train = len(ds.Dataset(synthetic_dataset).split("train"))
    n_val = len(ds.Dataset(synthetic_dataset).split("val"))
    assert len(list(_cache_in_tmp.glob("psr/*-32.npy"))) == n_train + n_val
    ckpt = str(out / "model_best.pt")
    bundles = tmp_path / "bundles"
    assert (
        main(["reconstruct", "--checkpoint", ckpt, "--split", "test", "--out", str(bundles)]) == 0
    )
    for iid in ds.Dataset(synthetic_dataset).split("test"):
        doc = json.loads((bundles / iid / "bundle.json").read_text())
        assert doc["method"] == "sap-learned"
        assert doc["reconstruction"]["watertight"] and doc["reconstruction"]["is_volume"]
        stages = doc["reconstruction"]["seconds_by_stage"]  # network, DPSR, marching cubes
        assert set(stages) == {"encode", "evaluate", "marching_cubes"}
        assert 0 < sum(stages.values()) <= doc["reconstruction"]["seconds"]
    ev = tmp_path / "eval"
    assert main(["eval", "--checkpoint", ckpt, "--split", "test", "--out", str(ev)]) == 0
    assert json.loads((ev / "metrics.json").read_text())["method"] == "sap-learned"
