"""core.registry: registration, discovery of new method modules, configs as plain dicts."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from core import registry
from core.registry import (
    MethodSpec,
    RegistryError,
    config_from_dict,
    config_to_dict,
    get_method,
    register_method,
)

ROOT = Path(__file__).resolve().parents[2]


def test_onet_is_registered_with_iou_model_selection() -> None:
    from core.methods.onet import ONet, ONetConfig

    spec = get_method("onet")
    assert "onet" in registry.available_methods()
    assert spec.name == "onet" and spec.config_cls is ONetConfig
    assert (spec.val_metric, spec.val_mode) == ("iou", "max")
    model = spec.build_model(
        registry.replace_paths(
            ONetConfig(), {"model.c_dim": 8, "model.encoder_hidden": 8, "model.decoder_hidden": 8}
        )
    )
    assert isinstance(model, ONet)
    # The trainer takes the optimiser from the method's defaults (the paper's values).
    assert spec.train_defaults == {"optimizer": "adam", "lr": 1e-4, "batch_size": 64}
    assert (spec.train_inputs, spec.reconstruct_inputs, spec.produces) == (
        ("points", "pointcloud"),
        ("pointcloud",),
        ("mesh",),
    )


def test_unknown_method_lists_the_known_ones() -> None:
    with pytest.raises(RegistryError, match=r"unknown method 'convonet-x'; available: .*onet"):
        get_method("convonet-x")


def test_register_rejects_bad_specs(monkeypatch) -> None:
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))

    class NotADataclass:
        pass

    with pytest.raises(RegistryError, match="config_cls must be a dataclass"):

        @register_method("bad-config")
        class Bad(MethodSpec):
            config_cls = NotADataclass

    with pytest.raises(RegistryError, match="val_mode"):

        @register_method("bad-mode")
        class BadMode(MethodSpec):
            val_mode = "up"

    with pytest.raises(RegistryError, match="already registered"):

        @register_method("onet")
        class Impostor(MethodSpec):
            pass


@dataclass
class _Cfg:
    a: int = 1
    b: float | None = None


def test_config_round_trip_and_strictness() -> None:
    cfg = _Cfg(a=3, b=0.5)
    d = config_to_dict(cfg)
    assert d == {"a": 3, "b": 0.5} and json.loads(json.dumps(d)) == d
    assert config_from_dict(_Cfg, d) == cfg
    assert config_from_dict(_Cfg, {"a": 2}) == _Cfg(a=2)  # saved before 'b' existed
    with pytest.raises(RegistryError, match=r"ckpt.pt method_config: unknown settings \['c'\]"):
        config_from_dict(_Cfg, {"a": 1, "c": 2}, "ckpt.pt method_config")


FAKE_METHOD = '''
"""A method added as one new module; registry, trainer and CLI are untouched."""
from dataclasses import dataclass

import torch
from torch import nn

from core.data import OccupancyDataset
from core.registry import MethodSpec, Reconstruction, register_method


@dataclass
class FakeConfig:
    gain: float = 1.0


class Fake(nn.Module):
    def __init__(self, config):
        super().__init__()
        self.config = config
        self.w = nn.Parameter(torch.zeros(3))

    def loss(self, batch):
        target = self.config.gain * batch["points"].mean(dim=(0, 1))
        return ((self.w - target) ** 2).sum(), {}


@register_method("fake-discovered")
class FakeSpec(MethodSpec):
    config_cls = FakeConfig
    val_metric = "neg_w"
    train_defaults = {"lr": 0.05, "batch_size": 2}

    def build_model(self, config):
        return Fake(config)

    def build_datasets(self, dataset, config, train):
        return {"train": OccupancyDataset(dataset, "train", n_points=16, n_inputs=4)}

    def validate(self, model, dataset, config, device):
        return {"neg_w": -float(model.w.abs().sum())}

    def reconstruct(self, model, instance, config, options, device):
        import trimesh
        return Reconstruction(trimesh.creation.icosphere(1, radius=0.4), {"fake": True})
'''


@pytest.fixture()
def fake_methods_package(tmp_path: Path, monkeypatch) -> str:
    """A stand-in for core/methods/ holding one new method module and one broken module."""
    pkg = tmp_path / "fake_methods_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "fakemethod.py").write_text(FAKE_METHOD)
    (pkg / "halfdone.py").write_text("import a_module_that_does_not_exist\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "METHODS_PACKAGE", "fake_methods_pkg")
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_IMPORT_ERRORS", {})
    monkeypatch.setattr(registry, "_discovered", False)
    yield "fake_methods_pkg"
    for name in list(sys.modules):
        if name.startswith("fake_methods_pkg"):
            del sys.modules[name]


def test_a_new_module_plugs_into_trainer_and_cli(
    fake_methods_package: str, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    from core.checkpoint import LAST, load_checkpoint
    from core.cli import main

    assert "fake-discovered" in registry.available_methods()
    with pytest.raises(RegistryError, match=r"halfdone \(ModuleNotFoundError"):
        get_method("missing")  # a broken module is reported, not fatal
    # asked for by name, a broken module is reported with its error (not argparse's "invalid choice")
    assert main(["train", "halfdone", "--dataset", str(synthetic_dataset)]) == 1
    err = capsys.readouterr().err
    assert (
        "method 'halfdone': its module fake_methods_pkg.halfdone failed to import: "
        "ModuleNotFoundError: No module named 'a_module_that_does_not_exist'" in err
    )
    out = tmp_path / "run"
    rc = main(
        [
            "train",
            "fake-discovered",
            "--dataset",
            str(synthetic_dataset),
            "--out",
            str(out),
            "--iterations",
            "6",
            "--gain",
            "2.5",
            "--no-progress-bar",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    doc = load_checkpoint(out / LAST, method="fake-discovered")
    assert doc["method_config"] == {"gain": 2.5}
    assert (doc["train_config"]["lr"], doc["train_config"]["batch_size"]) == (0.05, 2)
    assert doc["iteration"] == 6
    rc = main(
        [
            "reconstruct",
            "--checkpoint",
            str(out / LAST),
            "--instance",
            "box/000002",
            "--out",
            str(tmp_path / "bundle"),
            "--no-metrics",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    bundle = json.loads((tmp_path / "bundle" / "bundle.json").read_text())
    assert bundle["method"] == "fake-discovered" and bundle["reconstruction"] == {"fake": True}


def test_import_core_stays_cheap() -> None:
    code = (
        "import sys, core, core.registry, core.cli, core.device; "
        "print(sorted(m for m in ('torch', 'bpy', 'matplotlib', 'trimesh') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert out.stdout.strip() == "[]"


def test_help_of_every_command() -> None:
    for argv, needle in (
        (["--help"], "reconstruct"),
        (["train", "onet", "--help"], "--model.c-dim"),
        (["reconstruct", "--help"], "--instance"),
        (["eval", "--help"], "F-score"),
        (["export", "--help"], "--max-faces"),
        (["train", "--help"], "onet"),
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "core", *argv],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, (argv, proc.stderr)
        assert needle in proc.stdout, (argv, proc.stdout[:500])
