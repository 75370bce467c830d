"""core.trainer and core.checkpoint: training, model selection, logs, and exact resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import ClassVar

import pytest
import torch
from torch import nn

from core import checkpoint as ck
from core.data import OccupancyDataset
from core.methods.onet import ONetConfig
from core.registry import MethodSpec, register_method, replace_paths
from core.trainer import KILL_ENV, TrainConfig, Trainer, TrainingError, load_trained
from datagen import dataset as ds

ROOT = Path(__file__).resolve().parents[2]


def _train(dataset: ds.Dataset, out: Path, config, iterations: int, **kw) -> Trainer:
    base = {
        "validate_every": 4,
        "checkpoint_every": 4,
        "log_every": 2,
        "val_points": 500,
        "progress_bar": False,
        "lr": 1e-3,
        "batch_size": 2,
    }
    base.update(kw)
    trainer = Trainer(
        "onet", dataset, TrainConfig(iterations=iterations, out=str(out), **base), config
    )
    trainer.fit()
    return trainer


def _assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"tensors differ after resume: {different[:5]}"


def test_resume_reaches_the_uninterrupted_state(
    synthetic_dataset: Path, tmp_path: Path, tiny_onet_config
) -> None:
    d = ds.Dataset(synthetic_dataset)
    straight = _train(d, tmp_path / "straight", tiny_onet_config, 8)
    half = _train(d, tmp_path / "half", tiny_onet_config, 4)
    assert not all(
        torch.equal(v, straight.model.state_dict()[k]) for k, v in half.model.state_dict().items()
    )
    torch.rand(10)  # move the global RNG: resume must restore it from the checkpoint
    resumed = Trainer.resume(tmp_path / "half" / ck.LAST, d, {"iterations": 8})
    assert resumed.iteration == 4
    resumed.fit()
    _assert_same_state(straight.model.state_dict(), resumed.model.state_dict())
    # Optimizer moments too, and the log (apart from wall time) is the same log.
    sa, sb = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert all(torch.equal(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"]) for k in sa)

    def strip(path: Path) -> list[dict]:
        return [
            {k: v for k, v in json.loads(line).items() if k != "time"}
            for line in path.read_text().splitlines()
        ]

    assert strip(tmp_path / "straight" / "log.jsonl") == strip(tmp_path / "half" / "log.jsonl")


def test_sigkill_after_checkpoint_then_resume_matches(
    synthetic_dataset: Path, tmp_path: Path, tiny_onet_flags: list[str], synth
) -> None:
    """A real kill: the training process SIGKILLs itself right after writing its checkpoint at
    iteration 4 (and after logging steps 5.. would have been lost), then --resume runs to 8."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    common = [
        sys.executable,
        "-m",
        "core",
        "train",
        "onet",
        "--dataset",
        str(synthetic_dataset),
        "--iterations",
        "8",
        "--checkpoint-every",
        "4",
        "--validate-every",
        "4",
        "--log-every",
        "1",
        "--val-points",
        "500",
        "--threads",
        "1",
        "--no-progress-bar",
        *tiny_onet_flags,
    ]
    run = lambda out, extra=(), e=env: subprocess.run(  # noqa: E731
        [*common, "--out", str(out), *extra],
        env=e,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    killed = run(tmp_path / "killed", e={**env, KILL_ENV: "4"})
    assert killed.returncode == -9, killed.stderr
    doc = ck.load_checkpoint(tmp_path / "killed" / ck.LAST)
    assert doc["iteration"] == 4
    # What a kill during a save leaves (a .tmp-*.pt) goes on resume; the user's files stay.
    (tmp_path / "killed" / ".tmp-abc.pt").write_bytes(b"\0" * 1000)
    (tmp_path / "killed" / "notes.txt").write_bytes(b"mine\n")
    resumed = run(tmp_path / "killed", ["--resume"])
    assert resumed.returncode == 0, resumed.stderr
    assert not (tmp_path / "killed" / ".tmp-abc.pt").exists()
    assert (tmp_path / "killed" / "notes.txt").read_bytes() == b"mine\n"
    # The uninterrupted run, in this process (one thread, as the subprocesses).
    d = ds.Dataset(synthetic_dataset)
    _train(
        d,
        tmp_path / "straight",
        replace_paths(ONetConfig(), synth.TINY_ONET),
        8,
        log_every=1,
        threads=1,
    )
    a = ck.load_checkpoint(tmp_path / "straight" / ck.LAST)
    b = ck.load_checkpoint(tmp_path / "killed" / ck.LAST)
    assert a["iteration"] == b["iteration"] == 8
    _assert_same_state(a["model"], b["model"])
    log = [
        json.loads(line) for line in (tmp_path / "killed" / "log.jsonl").read_text().splitlines()
    ]
    assert [r["iteration"] for r in log] == list(range(1, 9))


def test_checkpoint_holds_plain_data_and_loads_weights_only(
    synthetic_dataset: Path, tmp_path: Path, tiny_onet_config
) -> None:
    d = ds.Dataset(synthetic_dataset)
    _train(d, tmp_path / "run", tiny_onet_config, 4)
    doc = torch.load(tmp_path / "run" / ck.LAST, weights_only=True)  # raises on foreign objects
    assert doc["format"] == ck.CHECKPOINT_FORMAT and doc["format_version"] == ck.CHECKPOINT_VERSION
    assert doc["method"] == "onet" and doc["iteration"] == 4 and doc["kind"] == "last"
    assert doc["method_config"]["model"]["c_dim"] == tiny_onet_config.model.c_dim
    assert doc["train_config"]["iterations"] == 4 and doc["train_config"]["seed"] == 0
    assert doc["sampler"] == {"kind": "stream", "iteration": 4, "batch_size": 2, "seed": 0}
    assert set(doc["rng"]) == {"torch", "cuda", "numpy", "python"}
    assert doc["versions"]["torch"] == torch.__version__
    assert "neural_scenes" in doc["versions"]
    assert {"optimizer", "model", "best"} <= set(doc)
    best = torch.load(tmp_path / "run" / ck.BEST, weights_only=True)
    assert best["kind"] == "best" and "optimizer" not in best
    assert best["iteration"] == doc["best"]["iteration"]
    assert not list((tmp_path / "run").glob(".tmp-*"))
    trained = load_trained(tmp_path / "run" / ck.BEST, "cpu")
    assert not trained.model.training
    _assert_same_state(trained.model.state_dict(), best["model"])


def test_torn_write_keeps_the_previous_checkpoint(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / ck.LAST
    ck.save_checkpoint(
        path, {"method": "x", "iteration": 1, "model": {}, "train_config": {}, "method_config": {}}
    )

    def explode(obj, f, *a, **k):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", explode)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(
            path,
            {"method": "x", "iteration": 2, "model": {}, "train_config": {}, "method_config": {}},
        )
    monkeypatch.undo()
    assert ck.load_checkpoint(path)["iteration"] == 1
    assert [p.name for p in tmp_path.iterdir()] == [ck.LAST]


def test_load_checkpoint_rejects_other_methods_versions_and_junk(tmp_path: Path) -> None:
    good = {"method": "onet", "iteration": 1, "model": {}, "train_config": {}, "method_config": {}}
    ck.save_checkpoint(tmp_path / "a.pt", good)
    with pytest.raises(ck.CheckpointError, match="method 'onet', not 'srn'"):
        ck.load_checkpoint(tmp_path / "a.pt", method="srn")
    torch.save({**good, "format": ck.CHECKPOINT_FORMAT, "format_version": 99}, tmp_path / "b.pt")
    with pytest.raises(ck.CheckpointError, match="format_version 99 is not supported") as err:
        ck.load_checkpoint(tmp_path / "b.pt")
    assert err.value.path == tmp_path / "b.pt"
    (tmp_path / "c.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(ck.CheckpointError, match="not a readable checkpoint"):
        ck.load_checkpoint(tmp_path / "c.pt")
    torch.save({"state_dict": {}}, tmp_path / "d.pt")  # someone else's checkpoint
    with pytest.raises(ck.CheckpointError, match="not a neural-scenes checkpoint"):
        ck.load_checkpoint(tmp_path / "d.pt")

    # Any pickled object that is not a tensor or plain container (here a Fraction).
    torch.save(
        {**good, "format": ck.CHECKPOINT_FORMAT, "format_version": 1, "x": Fraction(1, 3)},
        tmp_path / "e.pt",
    )
    with pytest.raises(ck.CheckpointError, match="not a readable checkpoint"):
        ck.load_checkpoint(tmp_path / "e.pt")  # weights_only refuses pickled objects


def test_log_curve_and_learning(synthetic_dataset: Path, tmp_path: Path, tiny_onet_config) -> None:
    d = ds.Dataset(synthetic_dataset)
    trainer = _train(
        d,
        tmp_path / "run",
        tiny_onet_config,
        40,
        validate_every=20,
        checkpoint_every=20,
        log_every=5,
    )
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log] == list(range(5, 41, 5))
    for r in log:
        assert {"iteration", "loss", "lr", "time"} <= set(r)
        assert r["lr"] == pytest.approx(1e-3)
    assert [r["iteration"] for r in log if "val_iou" in r] == [20, 40]
    assert log[-1]["loss"] < 0.8 * log[0]["loss"], "training does not reduce the loss"
    times = [r["time"] for r in log]
    assert times == sorted(times)
    png = (tmp_path / "run" / "training_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert (
        config["method"] == "onet"
        and config["method_config"]["model"]["c_dim"] == tiny_onet_config.model.c_dim
    )
    assert trainer.best["value"] == max(r["val_iou"] for r in log if "val_iou" in r)


def test_busy_out_dir_and_changed_settings_on_resume(
    synthetic_dataset: Path, tmp_path: Path, tiny_onet_config
) -> None:
    d = ds.Dataset(synthetic_dataset)
    _train(d, tmp_path / "run", tiny_onet_config, 2)
    with pytest.raises(TrainingError, match="already lives here"):
        _train(d, tmp_path / "run", tiny_onet_config, 2)
    with pytest.raises(ck.CheckpointError, match="'lr' cannot change"):
        Trainer.resume(tmp_path / "run" / ck.LAST, d, {"lr": 1.0})
    with pytest.raises(ck.CheckpointError, match="beyond the 1 asked for"):
        Trainer.resume(tmp_path / "run" / ck.LAST, d, {"iterations": 1})
    with pytest.raises(ck.CheckpointError, match="resuming needs"):
        Trainer.resume(tmp_path / "run" / ck.BEST, d, {"iterations": 4})


# ----------------------------------------------------------------------------------------------
# A scripted method: model selection must pick the iteration whose validation was best.


@dataclass
class ScriptedConfig:
    peak: int = 6  # the iteration at which validation peaks


class Scripted(nn.Module):
    def __init__(self, config: ScriptedConfig) -> None:
        super().__init__()
        self.config = config
        self.w = nn.Parameter(torch.zeros(3))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))

    def loss(self, batch):
        self.steps += 1
        target = batch["points"].mean(dim=(0, 1))
        loss = ((self.w - target) ** 2).sum()
        return loss, {"w0": float(self.w[0].detach())}


@register_method("scripted-test")
class ScriptedSpec(MethodSpec):
    config_cls = ScriptedConfig
    val_metric = "score"
    val_mode = "max"
    train_defaults: ClassVar[dict] = {"optimizer": "sgd", "lr": 0.1, "batch_size": 2}

    def build_model(self, config):
        return Scripted(config)

    def build_datasets(self, dataset, config, train):
        return {
            "train": OccupancyDataset(dataset, "train", n_points=8, n_inputs=4),
            "val": OccupancyDataset(dataset, "val", n_points=8, n_inputs=4),
        }

    def validate(self, model, dataset, config, device):
        return {"score": -abs(int(model.steps) - config.peak)}


def test_model_selection_keeps_the_best_validation(synthetic_dataset: Path, tmp_path: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    t = Trainer(
        "scripted-test",
        d,
        TrainConfig(
            iterations=10,
            validate_every=2,
            checkpoint_every=5,
            out=str(tmp_path),
            progress_bar=False,
        ),
        ScriptedConfig(peak=6),
    )
    summary = t.fit()
    assert summary["best"] == {"metric": "score", "mode": "max", "value": 0.0, "iteration": 6}
    best = ck.load_checkpoint(tmp_path / ck.BEST, method="scripted-test")
    assert best["iteration"] == 6 and int(best["model"]["steps"]) == 6
    last = ck.load_checkpoint(tmp_path / ck.LAST)
    assert last["iteration"] == 10 and last["best"]["iteration"] == 6
    # the optimiser settings come from the method's train_defaults, resolved into the train config
    assert (t.train_config.optimizer, t.train_config.lr, t.train_config.batch_size) == (
        "sgd",
        0.1,
        2,
    )
    assert isinstance(t.optimizer, torch.optim.SGD) and last["train_config"]["lr"] == 0.1


def test_non_finite_loss_stops_training(synthetic_dataset: Path, tmp_path: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    t = Trainer(
        "scripted-test",
        d,
        TrainConfig(iterations=5, out=str(tmp_path), progress_bar=False),
        ScriptedConfig(),
    )
    with torch.no_grad():
        t.model.w.fill_(float("nan"))
    with pytest.raises(TrainingError, match="loss became nan at iteration 1"):
        t.fit()
    assert not (tmp_path / ck.LAST).exists()


def test_time_budget_stops_with_a_checkpoint(synthetic_dataset: Path, tmp_path: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    t = Trainer(
        "scripted-test",
        d,
        TrainConfig(
            iterations=1000,
            max_seconds=1e-9,
            out=str(tmp_path),
            progress_bar=False,
            validate_every=0,
        ),
        ScriptedConfig(),
    )
    summary = t.fit()
    assert summary["iterations"] == 1  # one step, then the (tiny) budget is spent
    assert ck.load_checkpoint(tmp_path / ck.LAST)["iteration"] == 1
    assert t.fit()["iterations"] == 1  # a spent budget trains no further
