"""ConvONet for rooms: crops of the metric lattice, the training path agreeing with the
sliding-window inference path, and the method through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from core.cli import main
from core.methods.convonet import ConvONetModelConfig
from core.methods.convonet_scene import VolumeFrame, decode_volume, encode_volume
from core.methods.convonet_scene_spec import (
    LATTICE_MARGIN,
    ConvONetScene,
    ConvONetSceneConfig,
    RoomCropDataset,
    SceneDataConfig,
)
from core.registry import RegistryError
from datagen import dataset as ds


def _config(**data) -> ConvONetSceneConfig:
    model = ConvONetModelConfig(
        features="grid", grid_resolution=8, c_dim=8, encoder_hidden=8, unet3d_levels=2,
        unet3d_filters=8, unet3d_norm="none", decoder_hidden=8,
    )  # fmt: skip
    settings = {"voxel": 0.05, "n_inputs": 4000, "n_crop_inputs": 256, "n_points": 128, **data}
    return ConvONetSceneConfig(model=model, data=SceneDataConfig(**settings))


def test_scene_config_needs_a_local_grid() -> None:
    with pytest.raises(RegistryError, match="unet3d_norm=none"):
        ConvONetSceneConfig(model=ConvONetModelConfig(features="grid"))


def test_crops_hold_only_their_own_cells(synthetic_dataset: Path) -> None:
    cfg = _config()
    crops = RoomCropDataset(ds.Dataset(synthetic_dataset), "train", cfg, seed=3)
    r, v = cfg.model.grid_resolution, cfg.data.voxel
    for key in [(0, 0), (1, 0), (0, 1), (5, 2)]:
        item = crops[key]
        assert item["inputs"].shape == (256, 3) and item["points"].shape == (128, 3)
        for name in ("inputs", "points"):
            cells = np.floor(item[name] / v).astype(int) - item["start"]
            assert ((cells >= 0) & (cells < r)).all(), name
        assert item["empty"] == 0
        again = crops[key]
        np.testing.assert_array_equal(item["inputs"], again["inputs"])  # a function of the key
    assert not np.array_equal(crops[(0, 0)]["start"], crops[(1, 0)]["start"])


def test_training_crops_and_sliding_windows_compute_the_same_field(synthetic_dataset: Path) -> None:
    """The batched crop path the trainer runs equals the lattice path reconstruction runs, on the
    crop's own window (float64)."""
    torch.manual_seed(0)
    cfg = _config()
    model = ConvONetScene(cfg).double().eval()
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.2)
    crops = RoomCropDataset(ds.Dataset(synthetic_dataset), "train", cfg, seed=1)
    items = [crops[(0, i)] for i in range(2)]
    batch = {
        k: torch.as_tensor(np.stack([it[k] for it in items])) for k in ("inputs", "points", "start")
    }
    batch["inputs"], batch["points"] = batch["inputs"].double(), batch["points"].double()
    with torch.no_grad():
        logits = model.crop_logits(batch)
        for b, it in enumerate(items):
            r = cfg.model.grid_resolution
            frame = VolumeFrame(
                (0.0, 0.0, 0.0), cfg.data.voxel, (r, r, r), tuple(int(x) for x in it["start"])
            )
            vol = encode_volume(model, batch["inputs"][b], frame)
            torch.testing.assert_close(
                decode_volume(model, vol, frame, batch["points"][b]),
                logits[b],
                atol=1e-9,
                rtol=1e-9,
            )


def test_empty_crops_weigh_nothing() -> None:
    torch.manual_seed(0)
    model = ConvONetScene(_config())
    batch = {
        "inputs": torch.rand(2, 64, 3) * 0.4,
        "points": torch.rand(2, 32, 3) * 0.4,
        "occ": torch.ones(2, 32),
        "start": torch.zeros(2, 3, dtype=torch.long),
        "empty": torch.tensor([0, 1]),
    }
    loss, stats = model.loss(batch)
    alone, _ = model.loss({k: v[:1] for k, v in batch.items()})
    torch.testing.assert_close(loss, alone)
    assert stats["empty_crops"] == 1.0


TINY = [
    "--model.grid-resolution", "8", "--model.c-dim", "8", "--model.encoder-hidden", "8",
    "--model.unet3d-levels", "2", "--model.unet3d-filters", "8", "--model.decoder-hidden", "8",
    "--data.voxel", "0.05", "--data.n-inputs", "3000", "--data.n-crop-inputs", "256",
    "--data.n-points", "256", "--data.window-keep", "8", "--batch-size", "2", "--lr", "1e-3",
    "--extraction.resolution0", "16", "--extraction.upsampling-steps", "1",
]  # fmt: skip


def test_rooms_train_reconstruct_and_evaluate_through_the_cli(
    synthetic_dataset: Path, tmp_path: Path
) -> None:
    """The synthetic shapes stand in for rooms: each is larger than the 0.4 m crop (scale 0.8 to
    1.4 m), so reconstruction stitches several windows."""
    run = tmp_path / "run"
    argv = ["train", "convonet-scene", "--dataset", str(synthetic_dataset), "--out", str(run)]
    argv += ["--iterations", "3", "--validate-every", "3", "--checkpoint-every", "3"]
    assert main([*argv, "--val-points", "500", "--no-progress-bar", *TINY]) == 0
    bundles = tmp_path / "bundles"
    ckpt = str(run / "model_best.pt")
    assert (
        main(["reconstruct", "--checkpoint", ckpt, "--split", "test", "--out", str(bundles)]) == 0
    )
    for iid in ds.Dataset(synthetic_dataset).split("test"):
        doc = json.loads((bundles / iid / "bundle.json").read_text())
        assert doc["method"] == "convonet-scene" and doc["reconstruction"]["windows"] > 1
    assert (
        main(["eval", "--checkpoint", ckpt, "--split", "test", "--out", str(tmp_path / "ev")]) == 0
    )


#: A room no training room is: seed 904 draws a 3.87 m x 4.88 m floor with two walls.
HELD_OUT_ROOM = 904
#: Floors for the shipped model on it (measured: IoU 0.744, Chamfer-L1 0.0052, session 6).
ROOM_IOU_FLOOR = 0.65
ROOM_CHAMFER_CEILING = 0.01


def test_the_shipped_room_model_reconstructs_a_room_four_times_its_crop(
    make_dataset, synth, tmp_path: Path
) -> None:
    """Issue 10: the shipped room model (trained on 1.6 m crops) reconstructs a held-out room of
    more than four times a crop's footprint by sliding windows, through the real CLI; the mesh is
    watertight, a volume, and close to the room."""
    import trimesh

    from core.model_zoo import read_card
    from datagen.shapes import generate_room, to_canonical

    params, world, _ = generate_room(HELD_OUT_ROOM)
    card = read_card("convonet-rooms")
    model, data = card["method_config"]["model"], card["method_config"]["data"]
    crop = model["grid_resolution"] * data["voxel"]  # metres
    room = params["room"]
    assert room["size_x"] * room["size_y"] >= 4 * crop**2
    assert min(room["size_x"], room["size_y"]) > 2 * crop  # at least two crops on each side
    spec = synth.InstanceSpec(
        "room/000000",
        synth.Shape("mesh", solid=to_canonical(world, params["loc"], params["scale"])),
        loc=tuple(params["loc"]),
        scale=float(params["scale"]),
        split="test",
        seed=HELD_OUT_ROOM,
    )
    make_dataset(tmp_path / "rooms", [spec], n_points=50_000, n_surface=100_000, n_views=1,
                 image_size=32)  # fmt: skip
    out = tmp_path / "bundle"
    argv = ["reconstruct", "--model", "convonet-rooms", "--dataset", str(tmp_path / "rooms")]
    # Windows of 64 cells: 2 x 2 on the floor, each 3.2 m, so every seam crosses the room.
    argv += ["--instance", "room/000000", "--out", str(out), "-o", "window_keep=64"]
    assert main(argv) == 0
    doc = json.loads((out / "bundle.json").read_text())
    assert doc["method"] == "convonet-scene"
    assert doc["reconstruction"]["windows"] >= 4
    mesh = trimesh.load(out / "mesh.ply", process=True)
    assert mesh.is_watertight and mesh.is_volume
    # Nothing beyond the empty margin the lattice keeps around the input points, and little
    # surface outside the room's box (the floor's open front edge runs on a little; world frame,
    # metres). Measured: 1.2 % of the area more than 5 cm outside.
    lo, hi = world.bounds
    grow = LATTICE_MARGIN + 4 * data["voxel"]  # the lattice is a multiple of 4 cells
    assert (mesh.bounds[0] > lo - grow).all() and (mesh.bounds[1] < hi + grow).all()
    centres, areas = mesh.triangles_center, mesh.area_faces
    outside = ((centres < lo - 0.05) | (centres > hi + 0.05)).any(axis=1)
    assert areas[outside].sum() < 0.05 * areas.sum()
    assert 0.8 < mesh.area / world.area < 1.2
    metrics = doc["metrics"]
    assert metrics["iou"] >= ROOM_IOU_FLOOR, metrics
    assert metrics["chamfer_l1"] <= ROOM_CHAMFER_CEILING, metrics


def test_window_size_changes_time_not_the_field() -> None:
    """`-o window_keep=N` only changes how the lattice is cut: the probabilities at every query
    agree (to float32 rounding), and queries beyond the lattice's empty margin around the inputs are 0."""
    torch.manual_seed(0)
    cfg = _config()
    model = ConvONetScene(cfg)
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.2)
    rng = np.random.default_rng(0)
    inputs = rng.uniform(-0.3, 0.3, size=(3000, 3))  # canonical; scale 2 m: a 1.2 m cube of points
    queries = rng.uniform(-0.55, 0.55, size=(4000, 3))
    fields = []
    for keep in (8, 16, 1000):
        fn, n_windows = model.predict_scene_fn(inputs, 2.0, window_keep=keep)
        fields.append((fn(queries), n_windows))
    assert fields[0][1] > fields[1][1] > fields[2][1] == 1
    for probs, _ in fields[1:]:
        np.testing.assert_allclose(probs, fields[0][0], atol=1e-5)
    far = (np.abs(queries * 2.0) > 0.6 + LATTICE_MARGIN + 4 * cfg.data.voxel).any(axis=1)
    assert far.sum() > 100 and (fields[0][0][far] == 0).all()
    assert fields[0][0][~far].max() > 0.01  # a field, not zeros, where the inputs are
