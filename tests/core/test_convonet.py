"""ConvONet: the scatter and local pooling against plain loops, scatter and sampling agreeing on
where a point's feature lives, every variant's shapes and gradients, and the method end to end
through the real CLI (train -> reconstruct -> eval) with its bad-input errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from core.cli import main
from core.methods.convonet import (
    FEATURES,
    PLANES,
    VARIANTS,
    ConvONet,
    ConvONetConfig,
    ConvONetModelConfig,
    LocalPoolPointnet,
    UNet2d,
    UNet3d,
    coordinate_to_index,
    local_max,
    normalize_coordinate,
    sample_features,
    scatter_max,
    scatter_mean,
)
from core.methods.occupancy_spec import MIN_INPUT_POINTS
from core.registry import RegistryError, get_method
from datagen import dataset as ds

PAD = 0.1


def _small(features: str, **kw) -> ConvONetConfig:
    """A CPU-test-sized model of one feature layout."""
    settings = {
        "plane_resolution": 8,
        "grid_resolution": 8,
        "c_dim": 8,
        "encoder_hidden": 8,
        "unet_depth": 2,
        "unet_filters": 8,
        "unet3d_levels": 2,
        "unet3d_filters": 8,
        "decoder_hidden": 8,
    }
    return ConvONetConfig(model=ConvONetModelConfig(features=features, **{**settings, **kw}))


def test_default_config_is_the_papers() -> None:
    m = ConvONetConfig().model
    assert (m.features, m.plane_resolution, m.c_dim, m.encoder_hidden, m.encoder_blocks) == (
        "triplane",
        64,
        32,
        32,
        5,
    )
    assert (m.unet_depth, m.unet_filters, m.decoder_hidden, m.decoder_blocks, m.padding) == (
        4,
        32,
        32,
        5,
        0.1,
    )
    spec = get_method("convonet")
    assert spec.train_defaults == {"optimizer": "adam", "lr": 1e-4, "batch_size": 32}
    assert ConvONetConfig().data.n_inputs == 3000 and ConvONetConfig().data.input_noise == 0.005
    assert set(VARIANTS) == {"plane64", "triplane64", "grid32", "grid64"}


def test_config_errors_name_the_field() -> None:
    with pytest.raises(RegistryError, match=r"model\.features"):
        ConvONetModelConfig(features="planes")
    with pytest.raises(RegistryError, match="divisible by 2\\^3"):
        ConvONetModelConfig(plane_resolution=36)  # 4 levels halve it three times


# --- scatter, pooling and sampling against plain loops ---------------------------------------


def _loop_reduce(values: np.ndarray, index: np.ndarray, size: int, op) -> np.ndarray:
    b, c, t = values.shape
    out = np.zeros((b, c, size), dtype=np.float64)
    for i in range(b):
        for cell in range(size):
            members = [j for j in range(t) if index[i, j] == cell]
            if members:
                out[i, :, cell] = op(values[i][:, members], axis=1)
    return out


def test_scatter_mean_and_max_equal_a_loop() -> None:
    g = torch.Generator().manual_seed(0)
    values = torch.randn(2, 3, 40, generator=g, dtype=torch.float64)
    index = torch.randint(0, 12, (2, 40), generator=g)  # some cells empty, some crowded
    v, i = values.numpy(), index.numpy()
    np.testing.assert_allclose(
        scatter_mean(values, index, 16).numpy(), _loop_reduce(v, i, 16, np.mean)
    )
    np.testing.assert_allclose(
        scatter_max(values, index, 16).numpy(), _loop_reduce(v, i, 16, np.max)
    )


def test_local_pooling_equals_a_loop_and_its_gradient_goes_to_the_max() -> None:
    g = torch.Generator().manual_seed(1)
    values = torch.randn(2, 4, 30, generator=g, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 6, (2, 30), generator=g)
    pooled = local_max(values, index, 8)
    v, i = values.detach().numpy(), index.numpy()
    expected = np.empty_like(v)
    for b in range(2):
        for j in range(30):
            members = i[b] == i[b, j]
            expected[b, :, j] = v[b][:, members].max(axis=1)
    np.testing.assert_array_equal(pooled.detach().numpy(), expected)
    # Without ties, its gradient is autograd's for scatter_max followed by a gather.
    w = torch.randn(pooled.shape, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad((pooled * w).sum(), values)
    ref_pool = scatter_max(values, index, 8).gather(2, index[:, None, :].expand(-1, 4, -1))
    (ref,) = torch.autograd.grad((ref_pool * w).sum(), values)
    np.testing.assert_allclose(grad.numpy(), ref.numpy())


def test_encoder_pooling_sums_the_per_map_maxima() -> None:
    cfg = _small("triplane").model
    enc = LocalPoolPointnet(cfg)
    p = torch.rand(1, 50, 3) - 0.5
    net = torch.randn(1, 50, 5)
    index = enc.cell_indices(p)
    pooled = enc.pool_local(index, net)
    for j in (0, 17, 49):
        want = sum(net[0, (idx[0] == idx[0, j])].max(0).values for idx in index.values())
        torch.testing.assert_close(pooled[0, j], want)


@pytest.mark.parametrize("key", ["xy", "xz", "yz", "grid"])
def test_a_feature_written_at_a_point_is_read_back_there(key: str) -> None:
    """Scatter and grid_sample share one coordinate normalisation: nearest-neighbour sampling at
    any point reads the cell the scatter wrote that point into, and bilinear sampling at a cell's
    centre reads exactly that cell's value."""
    r = 8
    dims = 3 if key == "grid" else 2
    g = torch.Generator().manual_seed(2)
    p = (torch.rand(1, 200, 3, generator=g) - 0.5) * (1 + PAD)
    values = torch.randn(1, 1, r**dims, generator=g)  # a random field, one value per cell
    fea = values.reshape((1, 1) + (r,) * dims)
    index = coordinate_to_index(normalize_coordinate(p, PAD, key), r)
    q = 2 * normalize_coordinate(p, PAD, key) - 1
    grid = q[:, :, None, None] if key == "grid" else q[:, :, None]
    nearest = torch.nn.functional.grid_sample(
        fea, grid, mode="nearest", padding_mode="border", align_corners=False
    ).reshape(-1)
    torch.testing.assert_close(nearest, values[0, 0, index[0]])
    # Cell centres: the point written into a cell reads that cell's value bilinearly too.
    cells = torch.stack(torch.meshgrid(*[torch.arange(r)] * dims, indexing="ij"), -1).reshape(
        -1, dims
    )
    centres01 = (cells.float() + 0.5) / r
    centres = torch.zeros(1, len(cells), 3)
    axes = [0, 1, 2] if key == "grid" else list(PLANES[key])
    centres[0][:, axes] = (centres01 - 0.5) * (1 + PAD)
    written = scatter_mean(
        torch.randn(1, 3, len(cells), generator=g),
        coordinate_to_index(normalize_coordinate(centres, PAD, key), r),
        r**dims,
    )
    read = sample_features(written.reshape((1, 3) + (r,) * dims), centres, PAD, key)
    torch.testing.assert_close(
        read,
        written.gather(
            2,
            coordinate_to_index(normalize_coordinate(centres, PAD, key), r)[:, None, :].expand(
                -1, 3, -1
            ),
        ),
    )


def test_unets_keep_shape() -> None:
    x = torch.randn(2, 8, 16, 16)
    assert UNet2d(8, 5, depth=3, filters=8)(x).shape == (2, 5, 16, 16)
    v = torch.randn(1, 8, 8, 8, 8)
    assert UNet3d(8, 5, levels=3, filters=8)(v).shape == (1, 5, 8, 8, 8)


@pytest.mark.parametrize("features", sorted(FEATURES))
def test_shapes_and_gradients_of_every_layout(features: str) -> None:
    torch.manual_seed(0)
    model = ConvONet(_small(features))
    inputs = torch.rand(2, 64, 3) - 0.5
    points = torch.rand(2, 40, 3) - 0.5
    occ = (points.norm(dim=-1) < 0.3).float()
    # ResnetBlockFC starts with a zero second layer, so give every layer weights before checking
    # that gradients reach all of them.
    for prm in model.parameters():
        torch.nn.init.normal_(prm, std=0.1)
    loss, stats = model.loss({"inputs": inputs, "points": points, "occ": occ})
    assert model(points, inputs).shape == (2, 40) and np.isfinite(stats["loss"])
    loss.backward()
    for name, prm in model.named_parameters():
        assert prm.grad is not None and prm.grad.abs().sum() > 0, name
    fea = model.encode(inputs)
    r = 8
    assert set(fea) == set(FEATURES[features])
    for key, f in fea.items():
        assert f.shape == ((2, 8, r, r, r) if key == "grid" else (2, 8, r, r))


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_published_variants_forward(variant: str) -> None:
    model = ConvONet(ConvONetConfig(model=ConvONetModelConfig(**VARIANTS[variant])))
    with torch.no_grad():
        fea = model.encode(torch.rand(1, 300, 3) - 0.5)
        out = model.decode(torch.rand(1, 50, 3) - 0.5, fea)
    assert out.shape == (1, 50)
    r = model.config.model.resolution
    assert all(f.shape[-1] == r and f.shape[1] == 32 for f in fea.values())


def test_features_are_local() -> None:
    """Moving input points in one corner changes predictions there, not in the far corner (the
    property a global latent lacks)."""
    torch.manual_seed(0)
    model = ConvONet(_small("grid", unet3d_levels=1))
    for prm in model.parameters():
        torch.nn.init.normal_(prm, std=0.1)
    inputs = torch.rand(1, 200, 3) - 0.5
    moved = inputs.clone()
    corner = (inputs > 0.2).all(-1)
    moved[corner] = moved[corner] - 0.05
    near = torch.full((1, 1, 3), 0.4)
    far = torch.full((1, 1, 3), -0.4)
    with torch.no_grad():
        assert (model(near, inputs) - model(near, moved)).abs().item() > 0
        torch.testing.assert_close(model(far, inputs), model(far, moved))


# --- the method through the real CLI -------------------------------------------------------

TINY = {
    "model.features": "triplane",
    "model.plane_resolution": 8,
    "model.c_dim": 8,
    "model.encoder_hidden": 8,
    "model.unet_depth": 2,
    "model.unet_filters": 8,
    "model.decoder_hidden": 8,
    "data.n_points": 256,
    "data.n_inputs": 256,
    "batch_size": 2,
    "lr": 1e-3,
    "extraction.resolution0": 8,
    "extraction.upsampling_steps": 1,
}


def _flags(values: dict[str, object]) -> list[str]:
    out: list[str] = []
    for k, v in values.items():
        out += [f"--{k.replace('_', '-')}", str(v)]
    return out


@pytest.fixture(scope="module")
def trained(synthetic_dataset: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("convonet") / "run"
    argv = ["train", "convonet", "--dataset", str(synthetic_dataset), "--out", str(out)]
    argv += ["--iterations", "4", "--validate-every", "2", "--checkpoint-every", "2"]
    argv += ["--val-points", "500", "--no-progress-bar", *_flags(TINY)]
    assert main(argv) == 0
    return out


def test_train_reconstruct_eval_through_the_cli(
    trained: Path, synthetic_dataset: Path, tmp_path: Path
) -> None:
    log = [json.loads(line) for line in (trained / "log.jsonl").read_text().splitlines()]
    assert any("val_iou" in rec or "val" in rec for rec in log)
    test_ids = ds.Dataset(synthetic_dataset).split("test")
    bundles = tmp_path / "bundles"
    ckpt = str(trained / "model_best.pt")
    argv = ["reconstruct", "--checkpoint", ckpt, "--split", "test", "--out", str(bundles)]
    assert main(argv) == 0
    for iid in test_ids:
        doc = json.loads((bundles / iid / "bundle.json").read_text())
        assert doc["method"] == "convonet"
        assert set(doc["reconstruction"]["seconds_by_stage"]) >= {
            "encode",
            "evaluate",
            "marching_cubes",
        }
    ev = tmp_path / "eval"
    assert main(["eval", "--checkpoint", ckpt, "--split", "test", "--out", str(ev)]) == 0
    metrics = json.loads((ev / "metrics.json").read_text())
    assert metrics["method"] == "convonet"
    assert len(metrics["instances"]) == len(test_ids)


def _break_cloud(root: Path, iid: str, points: np.ndarray) -> Path:
    path = root / iid / "pointcloud.npz"
    with np.load(path) as z:
        arrays = dict(z)
    arrays["points"] = points.astype(arrays["points"].dtype)
    arrays["normals"] = np.tile(np.array([[0, 0, 1]], arrays["normals"].dtype), (len(points), 1))
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "case, points, message",
    [
        ("nan", np.full((500, 3), np.nan), "NaN"),
        ("few", np.zeros((MIN_INPUT_POINTS - 1, 3)), f"at least {MIN_INPUT_POINTS}"),
        ("outside", np.full((500, 3), 3.0), "no input point lies inside"),
    ],
)
def test_bad_input_cloud_names_the_file(
    case: str, points: np.ndarray, message: str, trained: Path, copy_dataset, tmp_path: Path, capsys
) -> None:
    root = copy_dataset()
    iid = ds.Dataset(root).split("test")[0]
    path = _break_cloud(root, iid, points)
    out = tmp_path / "bundles"
    argv = ["reconstruct", "--checkpoint", str(trained / "model_best.pt"), "--dataset", str(root)]
    rc = main([*argv, "--instance", iid, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc != 0
    assert str(path) in err and message in err, err
    assert not (out / iid).exists()
