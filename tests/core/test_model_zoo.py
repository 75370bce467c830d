"""The trained models that ship in models/: their cards match their checkpoints, the card's own
training command reproduces the configuration, and ``--model NAME`` reconstructs without training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from core.cli import main
from core.model_zoo import (
    CARD_KIND,
    MODELS_DIR,
    ModelZooError,
    available_models,
    model_path,
    read_card,
    training_data_sha256,
)
from core.registry import config_from_dict, config_to_dict, get_method
from datagen import dataset as ds

SHIPPED = "convonet-objects"
#: Settings the retraining test changes on purpose (where and how long it runs).
RUN_SETTINGS = {"iterations", "out", "validate_every", "checkpoint_every", "val_points"}


def test_the_shipped_models_are_listed_with_cards() -> None:
    assert SHIPPED in available_models()
    total = sum(p.stat().st_size for p in MODELS_DIR.rglob("*") if p.is_file())
    assert total <= 30e6, f"models/ holds {total / 1e6:.1f} MB (issue 10 allows 30 MB)"
    for name in available_models():
        card = read_card(name)
        assert card["kind"] == CARD_KIND and card["name"] == name
        doc = torch.load(model_path(name), weights_only=True, map_location="cpu")
        assert doc["kind"] == "best" and doc["method"] == card["method"]
        assert doc["method_config"] == card["method_config"]
        assert doc["train_config"] == card["train_config"]
        assert doc["iteration"] == card["best_iteration"]
        for key in ("render", "train"):
            assert card["commands"][key][:3] == [
                ".venv/bin/python",
                "-m",
                {"render": "datagen", "train": "core"}[key],
            ]
        held = card["evaluation"]["heldout"]
        assert held["n_instances"] == card["training_data"]["splits"]["test"]
        assert (MODELS_DIR / name / "README.md").read_text().startswith(f"# Model card: {name}")


def test_unknown_model_names_are_refused() -> None:
    with pytest.raises(ModelZooError, match=f"available: .*{SHIPPED}"):
        model_path("nope")
    with pytest.raises(ModelZooError):
        model_path("../models")


def _replace(argv: list[str], flag: str, value: str) -> list[str]:
    i = argv.index(flag)
    return [*argv[: i + 1], value, *argv[i + 2 :]]


@pytest.mark.parametrize("name", available_models())
def test_the_cards_command_retrains_the_same_configuration(
    name: str, synthetic_dataset: Path, tmp_path: Path
) -> None:
    """Issues 10, 11: rerun each card's training command for two iterations (on a small dataset,
    into a fresh folder) and its checkpoint holds the shipped model's configuration."""
    card = read_card(name)
    argv = card["commands"]["train"][3:]  # after ".venv/bin/python -m core"
    argv = _replace(argv, "--dataset", str(synthetic_dataset))
    argv = _replace(argv, "--out", str(tmp_path / "run"))
    argv = _replace(argv, "--iterations", "2")
    argv = _replace(argv, "--validate-every", "1")
    argv = _replace(argv, "--checkpoint-every", "1")
    argv = _replace(argv, "--val-points", "500")
    if "--data.resolution" in argv:  # an image method: the synthetic views are 48 px across
        argv = _replace(argv, "--data.resolution", "24")
    assert main(argv) == 0
    # The last checkpoint (SRN on the synthetic views has no held-out view, so no "best" one).
    doc = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True, map_location="cpu")
    assert doc["method"] == card["method"]
    # Compared in their canonical form: a field added after the model was trained (with a
    # default that reproduces the old behaviour) is filled in the way loading fills it.
    cls = get_method(card["method"]).config_cls
    canonical = config_to_dict(config_from_dict(cls, card["method_config"]))
    mine_config = doc["method_config"]
    if "--data.resolution" in argv:  # what the test changed, and the latents of its dataset
        mine_config["data"]["resolution"] = canonical["data"]["resolution"]
        for key in ("latent_ids", "latent_seeds", "n_latents"):
            mine_config["model"][key] = canonical["model"][key]
    assert mine_config == canonical
    mine = {k: v for k, v in doc["train_config"].items() if k not in RUN_SETTINGS}
    shipped = {k: v for k, v in card["train_config"].items() if k not in RUN_SETTINGS}
    assert mine == shipped


def test_reconstruct_and_eval_with_a_shipped_model(
    synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    iid = ds.Dataset(synthetic_dataset).split("test")[0]
    out = tmp_path / "bundle"
    argv = ["--model", SHIPPED, "--dataset", str(synthetic_dataset)]
    assert main(["reconstruct", *argv, "--instance", iid, "--out", str(out), "--no-metrics"]) == 0
    doc = json.loads((out / "bundle.json").read_text())
    assert doc["method"] == "convonet"
    assert Path(doc["source"]["checkpoint"]) == model_path(SHIPPED)
    capsys.readouterr()
    assert (
        main(["reconstruct", "--model", SHIPPED, "--instance", iid, "--out", str(tmp_path / "x")])
        == 1
    )
    assert "--dataset is required" in capsys.readouterr().err
    assert (
        main(
            [
                "reconstruct",
                "--model",
                "nope",
                *argv[2:],
                "--instance",
                iid,
                "--out",
                str(tmp_path / "y"),
            ]
        )
        == 1
    )
    assert "no shipped model 'nope'" in capsys.readouterr().err
    assert main(["models"]) == 0
    assert capsys.readouterr().out.startswith(f"{SHIPPED}: convonet")


def test_training_data_hash_covers_what_training_reads(copy_dataset) -> None:
    from datagen.manifest import directory_sha256

    root = copy_dataset()
    doc = json.loads((root / "manifest.json").read_text())
    for rec_id in doc["instances"]:
        doc["instances"][rec_id]["sha256"] = directory_sha256(root / rec_id)
    (root / "manifest.json").write_text(json.dumps(doc))
    before = training_data_sha256(ds.Dataset(root))
    assert before == training_data_sha256(ds.Dataset(root))
    iid = ds.Dataset(root).split("train")[0]
    doc["instances"][iid]["sha256"]["points.npz"] = "0" * 64
    doc["instances"][iid].setdefault("timings", {})["build"] = 123.0  # not covered
    (root / "manifest.json").write_text(json.dumps(doc))
    assert training_data_sha256(ds.Dataset(root)) != before
    # An image method's hash (SRN: cameras and RGB images of the training instances) ignores the
    # occupancy samples and changes with any one image.
    from core.model_zoo import training_files

    files = training_files(get_method("srn").train_inputs)
    assert files == ("cameras.json", "rgb/*")
    images = training_data_sha256(ds.Dataset(root), ("train",), files)
    doc["instances"][iid]["sha256"]["pointcloud.npz"] = "1" * 64
    (root / "manifest.json").write_text(json.dumps(doc))
    assert training_data_sha256(ds.Dataset(root), ("train",), files) == images
    rgb = sorted(k for k in doc["instances"][iid]["sha256"] if k.startswith("rgb/"))
    assert len(rgb) > 1
    doc["instances"][iid]["sha256"][rgb[-1]] = "2" * 64
    (root / "manifest.json").write_text(json.dumps(doc))
    assert training_data_sha256(ds.Dataset(root), ("train",), files) != images
    del doc["instances"][iid]["sha256"]["cameras.json"]
    (root / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(ds.DatasetError, match=r"no sha256 for cameras\.json"):
        training_data_sha256(ds.Dataset(root), ("train",), files)
