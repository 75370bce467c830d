"""SAP, optimisation-based: the fit converges from a sphere to the input, and its meshes are
closed volumes whatever the input (noisy, partial, a different shape each run)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from core.sap_optim import SAPOptimConfig, chamfer, reconstruct_cloud


def test_chamfer_equals_the_dense_one_with_its_gradient() -> None:
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(300, 3, generator=g), torch.rand(200, 3, generator=g)
    a.requires_grad_()
    d = torch.cdist(a, b)
    dense = 0.5 * (d.min(1).values.mean() + d.min(0).values.mean())
    fast = chamfer(a, b, chunk=7)
    torch.testing.assert_close(fast, dense)
    (g_dense,) = torch.autograd.grad(dense, a)
    (g_fast,) = torch.autograd.grad(fast, a)
    torch.testing.assert_close(g_fast, g_dense)


def _box_cloud(n: int, noise: float, seed: int) -> np.ndarray:
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.3))
    pts = trimesh.sample.sample_surface(box, n, seed=seed)[0]
    return pts + np.random.default_rng(seed).normal(0, noise, pts.shape)


def test_fits_a_noisy_box_from_a_sphere() -> None:
    torch.manual_seed(0)
    cloud = _box_cloud(4000, 0.005, 0)
    cfg = SAPOptimConfig(grids=(32,), steps=(80,), n_source=1500, n_mesh_samples=1500)
    losses: list[float] = []
    result = reconstruct_cloud(cloud, cfg, progress=lambda s, t, loss: losses.append(loss))
    assert len(losses) == 80 and losses[-1] < 0.4 * losses[0]
    assert result.stats["watertight"] and result.stats["is_volume"]
    assert result.stats["chamfer_final"] < 0.03  # canonical units; the box is 0.8 long
    lo, hi = result.mesh.bounds
    np.testing.assert_allclose(hi - lo, [0.8, 0.5, 0.3], atol=0.1)


@pytest.mark.parametrize("case", ["partial", "noisy", "sphere"])
def test_meshes_are_always_closed_volumes(case: str) -> None:
    rng = np.random.default_rng(1)
    if case == "partial":  # the box without its top half
        cloud = _box_cloud(3000, 0.0, 1)
        cloud = cloud[cloud[:, 2] < 0.05]
    elif case == "noisy":
        cloud = _box_cloud(3000, 0.03, 2)
    else:
        d = rng.normal(size=(3000, 3))
        cloud = 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)
    cfg = SAPOptimConfig(grids=(24,), steps=(25,), n_source=800, n_mesh_samples=800, seed=3)
    result = reconstruct_cloud(cloud, cfg)
    assert result.mesh.is_watertight and result.mesh.is_volume, case


SMALL = ["-o", "grids=24", "-o", "steps=20", "-o", "n_source=600", "-o", "n_mesh_samples=600"]


def test_reconstruct_and_eval_with_method_sap_through_the_cli(
    synthetic_dataset, tmp_path, capsys
) -> None:
    """SAP needs no checkpoint: ``reconstruct --method sap`` writes watertight bundles and
    ``eval --method sap`` scores them; ``train sap`` says there is nothing to train."""
    import json

    from core.cli import main
    from datagen import dataset as ds
    from datagen.bundle import read_bundle

    out = tmp_path / "bundles"
    argv = ["--method", "sap", "--dataset", str(synthetic_dataset), "--split", "test", *SMALL]
    assert main(["reconstruct", *argv, "--out", str(out)]) == 0
    for iid in ds.Dataset(synthetic_dataset).split("test"):
        b = read_bundle(out / iid)
        assert b.method == "sap" and b.source["checkpoint"] is None
        doc = json.loads((out / iid / "bundle.json").read_text())
        assert doc["reconstruction"]["watertight"] and doc["reconstruction"]["is_volume"]
    assert main(["eval", *argv, "--out", str(tmp_path / "ev")]) == 0
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["method"] == "sap" and metrics["n_empty"] == 0
    capsys.readouterr()
    assert main(["train", "sap", "--dataset", str(synthetic_dataset)]) == 1
    assert "needs no training" in capsys.readouterr().err
    assert (
        main(
            [
                "reconstruct",
                "--method",
                "onet",
                "--dataset",
                str(synthetic_dataset),
                "--split",
                "test",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 1
    )
    assert "needs a trained model" in capsys.readouterr().err
    assert main(["reconstruct", *argv[:6], "-o", "grids=24,48", "--out", str(tmp_path / "y")]) == 1
    assert "differ in length" in capsys.readouterr().err


def test_same_seed_same_mesh_on_two_threads() -> None:
    """With two CPU threads, the accumulating backward pass of indexing adds in thread order
    unless torch's deterministic kernels are on; the fit turns them on (and restores the
    setting), so two fits give the same mesh bit for bit."""
    cloud = _box_cloud(3000, 0.01, 5)  # sizes at which the threaded kernels split the work
    cfg = SAPOptimConfig(grids=(32, 48), steps=(20, 10), seed=1)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        a, b = reconstruct_cloud(cloud, cfg), reconstruct_cloud(cloud, cfg)
    finally:
        torch.set_num_threads(threads)
    assert not torch.are_deterministic_algorithms_enabled()
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
