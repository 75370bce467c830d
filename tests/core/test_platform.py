"""The method platform: a method declares what it reads and produces, and one that renders images
only or one that makes meshes only trains, evaluates and writes bundles through the unchanged
trainer and CLI (docs/CORE.md "Adding a method")."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from torch import nn

from core.checkpoint import BEST, LAST
from core.cli import main
from core.data import PosedViewsDataset
from core.registry import MethodSpec, Reconstruction, RegistryError, register_method
from core.trainer import TrainConfig, lr_at
from datagen import dataset as ds
from datagen.bundle import read_bundle

# ---------------------------------------------------------------------------------------------
# An image-only method: one learned colour per scene, "rendered" into every view.


@dataclass
class FlatModelConfig:
    init: float = 0.5


@dataclass
class FlatConfig:
    model: FlatModelConfig = field(default_factory=FlatModelConfig)


class FlatColour(nn.Module):
    def __init__(self, config: FlatConfig) -> None:
        super().__init__()
        self.colour = nn.Parameter(torch.full((3,), config.model.init))

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        return ((batch["rgb"] - self.colour) ** 2).mean(), {}


@register_method("flat-colour-test")
class FlatColourSpec(MethodSpec):
    config_cls = FlatConfig
    val_metric = "psnr"
    val_mode = "max"
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 0.05, "batch_size": 4}
    train_inputs = ("views",)
    reconstruct_inputs = ("views",)
    produces = ("images",)

    def build_model(self, config: FlatConfig) -> FlatColour:
        return FlatColour(config)

    def build_datasets(self, dataset, config, train):
        return {
            "train": PosedViewsDataset(dataset, "train"),
            "val": PosedViewsDataset(dataset, "val"),
        }

    def validate(self, model, dataset, config, device):
        from core.metrics import psnr

        colour = model.colour.detach().cpu().numpy()
        return {
            "psnr": float(
                np.mean(
                    [
                        psnr(np.broadcast_to(colour, item["rgb"].shape), item["rgb"])
                        for item in (dataset[i] for i in range(len(dataset)))
                    ]
                )
            )
        }

    def reconstruct(self, model, instance, config, options, device):
        colour = np.clip(model.colour.detach().cpu().numpy(), 0, 1)
        views = {
            f"{i:06d}": np.broadcast_to(colour, (v.height, v.width, 3)).copy()
            for i, v in enumerate(instance.views())
        }
        return Reconstruction(mesh=None, views=views, extras={"colour": colour.tolist()})


# ---------------------------------------------------------------------------------------------
# A mesh-only method that reads only pointcloud.npz: a sphere of the learned mean radius.


@dataclass
class SphereConfig:
    subdivisions: int = 2


class MeanRadius(nn.Module):
    def __init__(self, config: SphereConfig) -> None:
        super().__init__()
        self.radius = nn.Parameter(torch.tensor(0.1))

    def loss(self, batch):
        r = batch["surface"].norm(dim=-1)
        return ((r - self.radius) ** 2).mean(), {"radius": float(self.radius.detach())}


class SurfaceDataset(torch.utils.data.Dataset):
    def __init__(self, dataset: ds.Dataset, split: str) -> None:
        self.clouds = [
            dataset.instance(i).load_pointcloud().points[:512] for i in dataset.split(split)
        ]

    def __len__(self) -> int:
        return len(self.clouds)

    def __getitem__(self, key):
        index = key[1] if isinstance(key, tuple) else key
        return {"surface": torch.from_numpy(self.clouds[index])}


@register_method("mean-sphere-test")
class MeanSphereSpec(MethodSpec):
    config_cls = SphereConfig
    val_metric = "radius_error"
    val_mode = "min"
    train_defaults: ClassVar[dict[str, Any]] = {
        "optimizer": "sgd",
        "lr": 0.5,
        "batch_size": 2,
        "lr_schedule": "step",
        "lr_step": 3,
        "lr_gamma": 0.5,
    }
    train_inputs = ("pointcloud",)
    reconstruct_inputs = ("pointcloud",)
    produces = ("mesh",)

    def build_model(self, config):
        return MeanRadius(config)

    def build_datasets(self, dataset, config, train):
        return {"train": SurfaceDataset(dataset, "train")}

    def validate(self, model, dataset, config, device):
        return {"radius_error": 0.0}

    def reconstruct(self, model, instance, config, options, device):
        import trimesh

        radius = float(model.radius.detach())
        return Reconstruction(trimesh.creation.icosphere(config.subdivisions, radius=radius))


def _train(method: str, dataset: Path, out: Path, *extra: str) -> int:
    return main(
        [
            "train",
            method,
            "--dataset",
            str(dataset),
            "--out",
            str(out),
            "--iterations",
            "6",
            "--validate-every",
            "3",
            "--checkpoint-every",
            "3",
            "--no-progress-bar",
            *extra,
        ]
    )


def test_an_image_only_method_trains_evaluates_and_bundles(
    synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    assert (
        _train("flat-colour-test", synthetic_dataset, tmp_path / "run", "--model.init", "0.2") == 0
    )
    capsys.readouterr()
    doc = torch.load(tmp_path / "run" / LAST, weights_only=True)
    assert doc["method_config"] == {"model": {"init": 0.2}}
    assert doc["train_config"]["lr"] == 0.05 and doc["train_config"]["optimizer"] == "adam"
    assert (tmp_path / "run" / BEST).is_file()  # selected on validation PSNR

    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(tmp_path / "run" / BEST),
                "--split",
                "test",
                "--out",
                str(tmp_path / "eval"),
                "--bundles",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "PSNR (dB)" in out and "SSIM" in out and "Chamfer" not in out
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["produces"] == ["images"]
    m = metrics["instances"]["box/000002"]
    assert m["views_scored"] == 6 and 0 < m["ssim"] <= 1 and m["psnr"] > 5
    assert "chamfer_l1" not in m and "iou" not in m
    md = (tmp_path / "eval" / "metrics.md").read_text()
    assert "| instance | PSNR (dB) | SSIM |" in md

    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(tmp_path / "run" / BEST),
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "bundle"),
            ]
        )
        == 0
    )
    bundle = read_bundle(tmp_path / "bundle")
    assert bundle.mesh_path is None and not (tmp_path / "bundle" / "mesh.ply").exists()
    assert sorted(bundle.view_images()) == [f"{i:06d}" for i in range(6)]
    assert bundle.metrics["views_scored"] == 6 and (tmp_path / "bundle" / "preview.png").is_file()
    assert len(bundle.views()) == 6  # the cameras come along


def test_a_mesh_only_method_needs_no_occupancy(copy_dataset, tmp_path: Path, capsys) -> None:
    """It reads pointcloud.npz only, so a dataset without points.npz serves it (and the bundle
    takes loc/scale from pointcloud.npz); its metrics are the mesh ones without IoU."""
    data = copy_dataset()
    for p in data.glob("*/*/points.npz"):
        p.unlink()
    assert _train("mean-sphere-test", data, tmp_path / "run", "--log-every", "1") == 0
    doc = torch.load(tmp_path / "run" / LAST, weights_only=True)
    assert doc["train_config"]["lr_schedule"] == "step"
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["lr"] for r in log] == [0.5, 0.5, 0.5, 0.25, 0.25, 0.25]  # the step schedule
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(tmp_path / "run" / LAST),
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "bundle"),
            ]
        )
        == 0
    )
    bundle = read_bundle(tmp_path / "bundle")
    assert (
        bundle.mesh_path.is_file()
        and "chamfer_l1" in bundle.metrics
        and "iou" not in bundle.metrics
    )
    pc = ds.read_pointcloud(data / "box" / "000002" / "pointcloud.npz")
    assert bundle.source["scale"] == pytest.approx(float(pc.scale))
    # ONet, which trains on points.npz, is refused on the same dataset before anything is written.
    capsys.readouterr()
    assert _train("onet", data, tmp_path / "onet") == 1
    err = capsys.readouterr().err
    assert "points.npz: file is missing; onet training reads points" in err
    assert not (tmp_path / "onet").exists()


def test_reconstruct_checks_the_declared_inputs(copy_dataset, tmp_path: Path, capsys) -> None:
    data = copy_dataset()
    assert _train("flat-colour-test", data, tmp_path / "run") == 0
    shutil.rmtree(data / "box" / "000002" / "rgb")
    capsys.readouterr()
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(tmp_path / "run" / LAST),
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "b"),
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert "rgb/000000.png: file is missing" in err and not (tmp_path / "b").exists()


def test_registration_checks_the_declarations() -> None:
    with pytest.raises(RegistryError, match=r"produces \['voxels'\] not in"):

        @register_method("bad-produces-test")
        class BadProduces(MethodSpec):
            produces = ("voxels",)

    with pytest.raises(RegistryError, match=r"train_inputs \['depth'\] not in"):

        @register_method("bad-inputs-test")
        class BadInputs(MethodSpec):
            train_inputs = ("depth",)

    with pytest.raises(
        RegistryError, match=r"train_defaults \['gain'\] are not optimiser settings"
    ):

        @register_method("bad-defaults-test")
        class BadDefaults(MethodSpec):
            train_defaults: ClassVar[dict[str, Any]] = {"gain": 2}


def test_learning_rate_schedules() -> None:
    step = TrainConfig(lr=1.0, lr_schedule="step", lr_step=10, lr_gamma=0.1, iterations=100)
    assert [lr_at(step, i) for i in (0, 9, 10, 25)] == pytest.approx([1.0, 1.0, 0.1, 0.01])
    cos = TrainConfig(lr=2.0, lr_schedule="cosine", iterations=100)
    assert [lr_at(cos, i) for i in (0, 50, 100)] == pytest.approx([2.0, 1.0, 0.0])
    assert lr_at(TrainConfig(lr=0.3), 10**6) == 0.3  # constant
    with pytest.raises(RegistryError, match="optimizer must be one of"):
        TrainConfig(optimizer="lbfgs")
