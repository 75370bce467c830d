"""Scene Representation Networks (issue 12): the published pieces and their initialisation,
gradients everywhere, a single scene that learns, and class mode trained, rendered (a training
instance with its latent, an unseen one fitted few-shot) and scored through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from core.cli import main
from core.methods.srn import SRN, SRNConfig, SRNModelConfig
from core.rays import resample_view
from datagen import dataset as ds

TINY = SRNModelConfig(
    latent_dim=8,
    phi_hidden=16,
    phi_layers=3,
    hyper_hidden=16,
    lstm_hidden=8,
    tracing_steps=4,
    generator_hidden=16,
    generator_layers=2,
    n_latents=3,
)
FLAGS = [
    "--model.latent-dim", "8", "--model.phi-hidden", "16", "--model.phi-layers", "3",
    "--model.hyper-hidden", "16", "--model.lstm-hidden", "8", "--model.tracing-steps", "4",
    "--model.generator-hidden", "16", "--model.generator-layers", "2",
    "--data.resolution", "24", "--data.n-rays", "128", "--data.holdout", "3", "--batch-size", "2",
]  # fmt: skip


def test_published_initialisation_and_gradients_everywhere() -> None:
    torch.manual_seed(0)
    model = SRN(SRNConfig(model=TINY))
    h = TINY.lstm_hidden
    lstm = model.marcher.lstm
    forget = lstm.bias_ih[h : 2 * h] + lstm.bias_hh[h : 2 * h]
    torch.testing.assert_close(forget, torch.ones(h))
    assert model.latents.weight.std().item() == pytest.approx(0.01, rel=0.5)
    last = model.hyper[1].net[-1].weight  # kaiming fan-in std sqrt(2 / 16), scaled by 0.1
    assert last.std().item() == pytest.approx(0.1 * np.sqrt(2 / 16), rel=0.2)
    o = torch.tensor([[[0.0, 0.0, -2.0]]]).expand(2, 10, 3).contiguous()
    d = torch.nn.functional.normalize(
        torch.randn(2, 10, 3) * 0.1 + torch.tensor([0, 0, 1.0]), dim=-1
    )
    batch = {
        "idx": torch.tensor([0, 2]),
        "origins": o,
        "directions": d,
        "rgb": torch.zeros(2, 10, 3),
    }
    loss, stats = model.loss(batch)
    assert np.isfinite(stats["psnr"]) and stats["loss"] == pytest.approx(float(loss.detach()))
    loss.backward()
    for name, p in model.named_parameters():
        if name.startswith("latents"):
            assert p.grad[[0, 2]].abs().sum() > 0 and p.grad[1].abs().sum() == 0  # only theirs
        else:
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    model.eval()
    out = model.render(model.latent(torch.tensor([0])), o[:1], d[:1])
    assert len(out["steps"]) == TINY.tracing_steps + 1
    torch.testing.assert_close(out["steps"][0], torch.full((1, 10), 0.05))  # the mean start


def test_positional_encoding_is_off_by_default_and_widens_phi_when_on() -> None:
    """phi_frequencies 0 (the paper's phi) feeds raw coordinates; L > 0 feeds x, sin and cos of
    2^k pi x (k < L), in class and single-scene mode alike."""
    from core.methods.srn import positional_encoding

    x = torch.tensor([[0.25, -0.5, 0.125]])
    assert positional_encoding(x, 0) is x
    enc = positional_encoding(x, 2)
    assert enc.shape == (1, 15)
    torch.testing.assert_close(enc[0, :3], x[0])
    torch.testing.assert_close(enc[0, 3:9], torch.sin(torch.pi * torch.cat([x[0], 2 * x[0]])))
    torch.testing.assert_close(enc[0, 9:], torch.cos(torch.pi * torch.cat([x[0], 2 * x[0]])))
    o = torch.zeros(1, 5, 3)
    d = torch.nn.functional.normalize(torch.randn(1, 5, 3), dim=-1)
    for single in (False, True):
        m = SRNModelConfig(**{**TINY.__dict__, "phi_frequencies": 3, "single_scene": single})
        model = SRN(SRNConfig(model=m))
        first = model.phi_layers[0].weight if single else model.hyper[0].n_in
        assert (first.shape[1] if single else first) == 3 + 18
        out = model.render(model.latent(torch.tensor([0])), o, d)
        assert out["rgb"].shape == (1, 5, 3) and torch.isfinite(out["rgb"]).all()


def test_resampling_keeps_the_pixel_centre_convention() -> None:
    """A 2 x 2 block's mean sits at the block's centre: K' = K / 2 in its first two rows."""
    K = np.array([[50.0, 0, 24.3], [0, 52.0, 23.9], [0, 0, 1]])
    img = np.random.default_rng(0).random((48, 48, 3))
    small, K2 = resample_view(img, K, 2)
    assert small.shape == (24, 24, 3)
    np.testing.assert_allclose(small[3, 5], img[6:8, 10:12].mean((0, 1)))
    # The point the block's centre sees: (u, v) = (2 * 5 + 1, 2 * 3 + 1) in the full image.
    ray_full = np.linalg.solve(K, [11.0, 7.0, 1.0])
    ray_small = np.linalg.solve(K2, [5.5, 3.5, 1.0])
    np.testing.assert_allclose(ray_small, ray_full)
    with pytest.raises(ValueError, match="cannot be reduced"):
        resample_view(img[:47], K, 2)


@pytest.fixture(scope="module")
def trained(synthetic_dataset: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("srn") / "run"
    argv = ["train", "srn", "--dataset", str(synthetic_dataset), "--out", str(out)]
    argv += ["--iterations", "30", "--validate-every", "15", "--checkpoint-every", "15"]
    assert main([*argv, "--lr", "1e-3", "--no-progress-bar", *FLAGS]) == 0
    return out


def test_class_mode_trains_renders_and_fits_unseen_instances(
    trained: Path, synthetic_dataset: Path, tmp_path: Path
) -> None:
    log = [json.loads(line) for line in (trained / "log.jsonl").read_text().splitlines()]
    val = [r["val_psnr"] for r in log if "val_psnr" in r]
    assert len(val) == 2 and all(np.isfinite(val))
    data = ds.Dataset(synthetic_dataset)
    ckpt = str(trained / "model_best.pt")
    bundles = tmp_path / "bundles"
    train_id, test_id = data.split("train")[0], data.split("test")[0]
    opts = ["-o", "fit_steps=5", "-o", "fit_rays=64", "-o", "shots=2"]
    for iid in (train_id, test_id):
        argv = ["reconstruct", "--checkpoint", ckpt, "--instance", iid, "--out", str(bundles / iid)]
        assert main([*argv, *opts]) == 0
    seen = json.loads((bundles / train_id / "bundle.json").read_text())
    unseen = json.loads((bundles / test_id / "bundle.json").read_text())
    assert seen["reconstruction"]["srn_mode"] == "training instance"
    # Pictures: a snapshot strip per validation, the marcher's per-step depths, a turntable.
    assert sorted(p.name for p in (trained / "renders").iterdir()) == [
        "iter_000015.png",
        "iter_000030.png",
    ]
    from PIL import Image

    snap = Image.open(trained / "renders" / "iter_000030.png")
    assert snap.size[1] == 2 * 24 + 2  # ground truth above render, 24 px views
    steps = Image.open(bundles / train_id / "views" / "marcher_steps.png")
    assert steps.size == (5 * 48 + 4 * 2, 48)  # 4 steps + the start, at the view's 48 px
    turn = tmp_path / "turn"
    argv = ["reconstruct", "--checkpoint", ckpt, "--instance", train_id, "--out", str(turn)]
    assert main([*argv, "-o", "turntable=3"]) == 0
    frames = sorted(p.name for p in (turn / "views").glob("turntable_*.png"))
    assert frames == ["turntable_000.png", "turntable_001.png", "turntable_002.png"]
    assert unseen["reconstruction"]["srn_mode"] == "2-shot"

    def rendered(doc):
        return sorted(f for f in doc["files"] if f.startswith("view_0"))

    # Novel views of a training instance: its held-out views (every third: 2 and 5).
    assert rendered(seen) == ["view_000002", "view_000005"]
    # Two-shot: views 0 and 1 fit the latent; only the other four are rendered and scored.
    assert rendered(unseen) == [f"view_{i:06d}" for i in range(2, 6)]
    assert 0 < unseen["metrics"]["psnr"] < 60 and unseen["metrics"]["views_scored"] == 4
    # A mesh from the rendered depth (DPSR), scored with the mesh metrics beside PSNR/SSIM.
    assert seen["files"]["mesh"] == "mesh.ply" and "chamfer_l1" in seen["metrics"]
    assert seen["reconstruction"]["mesh_from"].startswith("rendered depth")
    ev = tmp_path / "eval"
    assert main(["eval", "--checkpoint", ckpt, "--split", "test", "--out", str(ev), *opts]) == 0
    metrics = json.loads((ev / "metrics.json").read_text())
    assert metrics["method"] == "srn" and "psnr" in metrics["mean"]
    # The paper's baselines on the same views, in the same table.
    for key in ("psnr_mean_colour", "ssim_mean_colour", "psnr_nearest_view", "ssim_nearest_view"):
        assert np.isfinite(metrics["mean"][key]), key
    assert "PSNR nearest view" in (ev / "metrics.md").read_text()


def test_an_instance_of_another_dataset_with_a_training_id_is_unseen(
    trained: Path, copy_dataset, tmp_path: Path
) -> None:
    """Ids repeat across datasets (mug/000001 of every render): the checkpoint records its
    latents' seeds, and an instance whose id matches but whose seed does not is fitted few-shot,
    not rendered with a training latent."""
    doc = torch.load(trained / "model_best.pt", weights_only=True, map_location="cpu")
    root = copy_dataset()
    manifest = json.loads((root / ds.MANIFEST).read_text())
    train_id = ds.Dataset(root).split("train")[0]
    seeds = doc["method_config"]["model"]["latent_seeds"].split(",")
    ids = doc["method_config"]["model"]["latent_ids"].split(",")
    assert seeds[ids.index(train_id)] == str(manifest["instances"][train_id]["seed"])
    manifest["instances"][train_id]["seed"] += 1  # the same id in another dataset
    (root / ds.MANIFEST).write_text(json.dumps(manifest))
    out = tmp_path / "other"
    argv = ["reconstruct", "--checkpoint", str(trained / "model_best.pt"), "--dataset", str(root)]
    argv += ["--instance", train_id, "--out", str(out), "-o", "fit_steps=3", "-o", "fit_rays=32"]
    assert main(argv) == 0
    assert json.loads((out / "bundle.json").read_text())["reconstruction"]["srn_mode"] == "2-shot"


def test_single_scene_mode_learns_its_scene(make_dataset, synth, tmp_path: Path) -> None:
    """One instance, no hypernetwork: 150 steps at 1e-3 raise the held-out views' PSNR by 3 dB
    over the first validation (a white-background image of a coloured object)."""
    spec = synth.DEFAULT_INSTANCES[0]
    root = tmp_path / "one"
    make_dataset(root, [spec], n_views=6, image_size=24)
    out = tmp_path / "run"
    argv = ["train", "srn", "--dataset", str(root), "--out", str(out), "--iterations", "150"]
    argv += ["--validate-every", "1", "--checkpoint-every", "150", "--lr", "1e-3"]
    assert main([*argv, "--no-progress-bar", "--model.single-scene", *FLAGS]) == 0
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    val = [r["val_psnr"] for r in log if "val_psnr" in r]
    assert max(val[-10:]) > val[0] + 3.0, (val[0], max(val[-10:]))


def test_curriculum_switches_resolution_at_its_iteration(
    synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    """``--data.curriculum 12:4`` with ``--data.resolution 24``: items of the epochs that start
    before iteration 4 are rays of 12 px views (block means of the 48 px renders), later ones of
    24 px views; validation stays at 24 px; a malformed schedule is refused by name."""
    from core.methods.srn import SRNDataConfig
    from core.methods.srn_spec import RayDataset, SRNMethodConfig

    data = ds.Dataset(synthetic_dataset)
    instances = [data.instance(i) for i in data.split("train")]
    config = SRNMethodConfig(data=SRNDataConfig(resolution=24, n_rays=64, curriculum="12:4"))
    rays = RayDataset(instances, config, seed=0, global_batch=2)
    n = len(instances)
    assert config.data.stages() == [(4, 12)]
    for epoch in range(6):
        want = 12 if epoch * n // 2 < 4 else 24
        assert rays.resolution_for_epoch(epoch) == want
        pixels = {
            tuple(d)
            for i in range(len(instances[0].views()))
            if (0, i, want) in rays.views
            for d in rays.views[(0, i, want)].directions
        }
        item = rays[(epoch, 0)]
        assert {tuple(d) for d in item["directions"]} <= pixels  # rays of that resolution
    assert {key[2] for key in rays.views} == {12, 24}
    # The run: trains through the switch and validates at 24 px.
    out = tmp_path / "run"
    argv = ["train", "srn", "--dataset", str(synthetic_dataset), "--out", str(out)]
    argv += ["--iterations", "8", "--validate-every", "8", "--no-progress-bar", *FLAGS]
    assert main([*argv, "--data.curriculum", "12:4"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method_config"]["data"]["curriculum"] == "12:4"
    for bad in ("12", "12:0", "12:4,8:2", "x:4"):
        assert main([*argv, "--data.curriculum", bad, "--out", str(tmp_path / "bad")]) != 0
        assert "data.curriculum" in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()


def test_bad_inputs_are_named(
    synthetic_dataset: Path, copy_dataset, tmp_path: Path, capsys
) -> None:
    # A resolution that does not divide the views' width.
    argv = ["train", "srn", "--dataset", str(synthetic_dataset), "--out", str(tmp_path / "a")]
    assert main([*argv, *FLAGS, "--data.resolution", "20"]) == 1
    assert "must divide it" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    # Single-scene mode on a dataset of several instances.
    argv = ["train", "srn", "--dataset", str(synthetic_dataset), "--out", str(tmp_path / "b")]
    assert main([*argv, *FLAGS, "--model.single-scene"]) == 1
    assert "single-scene SRN trains on one instance" in capsys.readouterr().err
    # An image whose size disagrees with its camera.
    root = copy_dataset()
    iid = ds.Dataset(root).split("train")[0]
    from PIL import Image

    Image.new("RGBA", (40, 48)).save(root / iid / "rgb" / "000000.png")
    argv = ["train", "srn", "--dataset", str(root), "--out", str(tmp_path / "c")]
    assert main([*argv, *FLAGS]) == 1
    err = capsys.readouterr().err
    assert "000000.png" in err and "cameras.json says 48 x 48" in err
    assert not (tmp_path / "c").exists()
