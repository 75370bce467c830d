"""python -m core: train -> reconstruct -> eval -> export, progress lines, and bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from core.checkpoint import LAST, save_checkpoint
from core.cli import main
from datagen import dataset as ds
from datagen.bundle import read_bundle

PROGRESS = re.compile(r"^NS_PROGRESS (\d+) (\d+) (.+)$")


def _train(dataset: Path, out: Path, flags: list[str], *extra: str) -> int:
    return main(
        [
            "train",
            "onet",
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
            "--val-points",
            "1000",
            "--no-progress-bar",
            *flags,
            *extra,
        ]
    )


def _progress(err: str) -> list[tuple[int, int, str]]:
    lines = [PROGRESS.match(line) for line in err.splitlines() if line.startswith("NS_PROGRESS")]
    assert all(lines), err
    return [(int(m.group(1)), int(m.group(2)), m.group(3)) for m in lines if m]


@pytest.fixture(scope="module")
def trained(synthetic_dataset: Path, tmp_path_factory) -> Path:
    """A tiny ONet trained for a few iterations by the CLI (shared by this module)."""
    from core.methods.onet import ONetConfig  # noqa: F401  (fails early if ONet is missing)

    out = tmp_path_factory.mktemp("cli") / "run"
    flags = []
    for k, v in {
        "model.c_dim": 16,
        "model.encoder_hidden": 16,
        "model.decoder_hidden": 16,
        "data.n_points": 256,
        "data.n_inputs": 128,
        "batch_size": 2,
        "lr": 1e-3,
        "extraction.resolution0": 8,
        "extraction.upsampling_steps": 1,
    }.items():
        flags += [f"--{k.replace('_', '-')}", str(v)]
    assert _train(synthetic_dataset, out, flags, "--log-every", "2") == 0
    return out


def test_train_writes_the_run_and_progress_lines(
    synthetic_dataset: Path, tmp_path: Path, capsys, tiny_onet_flags: list[str]
) -> None:
    out = tmp_path / "run"
    assert (
        _train(synthetic_dataset, out, tiny_onet_flags, "--progress-lines", "--log-every", "2") == 0
    )
    cap = capsys.readouterr()
    steps = _progress(cap.err)
    assert [s[:2] for s in steps] == [(2, 6), (3, 6), (4, 6), (6, 6)]  # log and val steps
    assert "val_iou" in steps[-1][2]
    assert "trained onet to iteration 6" in cap.out
    assert {p.name for p in out.iterdir()} == {
        "checkpoint.pt",
        "model_best.pt",
        "log.jsonl",
        "training_curve.png",
        "config.json",
    }
    # --resume with the same command and more iterations continues the run.
    assert _train(synthetic_dataset, out, tiny_onet_flags, "--resume", "--iterations", "8") == 0
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert log[-1]["iteration"] == 8
    # ... but changing a setting of the run is refused.
    capsys.readouterr()
    assert (
        _train(synthetic_dataset, out, [*tiny_onet_flags, "--model.c-dim", "32"], "--resume") == 1
    )
    assert "cannot change model.c_dim" in capsys.readouterr().err


def test_reconstruct_single_instance_and_split(
    trained: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    ckpt = trained / "model_best.pt"
    rc = main(
        [
            "reconstruct",
            "--checkpoint",
            str(ckpt),
            "--instance",
            "box/000002",
            "--out",
            str(tmp_path / "one"),
            "--progress-lines",
            "--n-samples",
            "5000",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    b = read_bundle(tmp_path / "one")
    assert b.source["instance"] == "box/000002" and b.source["checkpoint"] == str(ckpt.resolve())
    assert {"iou", "chamfer_l1", "normal_consistency", "fscore@0.01"} <= set(b.metrics)
    assert b.doc["reconstruction"]["extraction"] == "mise"
    assert _progress(capsys.readouterr().err)[-1][:2] == (1, 1)
    # A split: one bundle per instance under OUT/<class>/<instance>; options override the config.
    rc = main(
        [
            "reconstruct",
            "--checkpoint",
            str(ckpt),
            "--dataset",
            str(synthetic_dataset),
            "--split",
            "val",
            "--out",
            str(tmp_path / "split"),
            "-o",
            "extraction=dense",
            "-o",
            "threshold=0.3",
            "--no-metrics",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    b = read_bundle(tmp_path / "split" / "sphere" / "000001")
    assert b.doc["reconstruction"]["extraction"] == "dense"
    assert b.doc["reconstruction"]["n_evaluated"] == (8 * 2 + 1) ** 3  # the full fine lattice
    assert b.config["method"]["extraction"]["threshold"] == 0.3 and b.metrics == {}


def test_eval_writes_markdown_and_json(
    trained: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    rc = main(
        [
            "eval",
            "--checkpoint",
            str(trained / LAST),
            "--split",
            "train",
            "--out",
            str(tmp_path / "eval"),
            "--n-samples",
            "5000",
            "--bundles",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    ids = ds.Dataset(synthetic_dataset).split("train")
    assert sorted(doc["instances"]) == sorted(ids) and doc["split"] == "train"
    keys = {
        "iou",
        "chamfer_l1",
        "accuracy",
        "completeness",
        "normal_consistency",
        "fscore@0.005",
        "fscore@0.01",
        "fscore@0.02",
    }
    for m in doc["instances"].values():
        assert keys <= set(m)
        assert m["chamfer_l1"] == pytest.approx((m["accuracy"] + m["completeness"]) / 2)
    kept = [m for m in doc["instances"].values() if not m["empty_mesh"]]
    assert doc["n_empty"] == len(ids) - len(kept) and doc["n_instances"] == len(ids)
    for k in keys:
        assert doc["mean_penalised"][k] == pytest.approx(
            np.mean([m[k] for m in doc["instances"].values()])
        )
        if kept:
            assert doc["mean"][k] == pytest.approx(np.mean([m[k] for m in kept]))
    md = (tmp_path / "eval" / "metrics.md").read_text()
    assert (
        "| instance | IoU | Chamfer-L1 | Accuracy | Completeness | NC | F@0.5% | F@1% | F@2% |"
        in md
    )
    # header, instances, mean, penalised mean (the rule lines start "|---"); then the per-class
    # table: its header and one row per class
    classes = sorted({iid.split("/")[0] for iid in ids})
    assert md.count("\n| ") == len(ids) + 3 + (1 + len(classes) if len(classes) > 1 else 0)
    assert sorted(doc["per_class"]) == classes
    assert f"{doc['mean_penalised']['iou']:.4f}" in md.split("penalised mean")[1]
    for iid in ids:
        read_bundle(tmp_path / "eval" / "bundles" / iid)


def test_eval_summary_keeps_empty_meshes_apart() -> None:
    """One empty mesh must not move the mean: it is counted, and only the penalised mean has it."""
    from core.evaluate import metrics_markdown, summarise

    per = {
        "a/0": {"iou": 0.8, "chamfer_l1": 0.06, "empty_mesh": False},
        "a/1": {"iou": 0.6, "chamfer_l1": 0.07, "empty_mesh": False},
        "b/0": {"iou": 0.0, "chamfer_l1": 3**0.5, "empty_mesh": True},
    }
    s = summarise(per)
    assert s["n_empty"] == 1 and s["n_instances"] == 3
    assert s["mean"]["chamfer_l1"] == pytest.approx(0.065)
    assert s["mean_penalised"]["chamfer_l1"] == pytest.approx((0.13 + 3**0.5) / 3)
    md = metrics_markdown(
        {
            "method": "m",
            "split": "test",
            "checkpoint": "c",
            "dataset": "d",
            "checkpoint_iteration": 1,
            "instances": per,
            **s,
        }
    )
    assert "| b/0 (empty) |" in md and "| **mean** (2 non-empty) | 0.7000 | 0.0650 |" in md
    assert "(3 instances, 1 empty)" in md and "| penalised mean (all 3) | 0.4667 |" in md
    # Per class: class a's mean over its two, class b with no non-empty mesh has no values.
    assert s["per_class"]["a"]["iou"] == pytest.approx(0.7) and s["per_class"]["a"]["n_empty"] == 0
    assert s["per_class"]["b"]["n_empty"] == 1 and s["per_class"]["b"].get("iou") is None
    assert "| a (2 non-empty) | 0.7000 | 0.0650 |" in md and "| b (0 non-empty) | n/a |" in md


def test_export_textures_a_bundle(trained: Path, tmp_path: Path, capsys) -> None:
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(trained / LAST),
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "b"),
                "--no-metrics",
            ]
        )
        == 0
    )
    rc = main(
        [
            "export",
            "--bundle",
            str(tmp_path / "b"),
            "--out",
            str(tmp_path / "t"),
            "--max-faces",
            "800",
            "--texture-size",
            "128",
            "--progress-lines",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    t = read_bundle(tmp_path / "t")
    assert {"mesh_glb", "mesh_obj", "mesh_mtl", "texture"} <= set(t.files)
    assert t.doc["texture"]["faces"] <= 800
    assert _progress(capsys.readouterr().err)[-1][:2] == (3, 3)


# ----------------------------------------------------------------------------------------------
# Bad input: one clear line on stderr naming the file, exit status 1, nothing written


def _error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert err[0].startswith("error: ")
    return err[0]


def test_invalid_dataset(copy_dataset, tmp_path: Path, capsys, tiny_onet_flags) -> None:
    root = copy_dataset()
    manifest = json.loads((root / ds.MANIFEST).read_text())
    manifest["format_version"] = 99
    (root / ds.MANIFEST).write_text(json.dumps(manifest))
    assert _train(root, tmp_path / "run", tiny_onet_flags) == 1
    line = _error_line(capsys)
    assert str(root / ds.MANIFEST) in line and "format_version 99" in line
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("cloud", ["nan", "empty"])
def test_bad_point_cloud_at_train_reconstruct_eval(
    copy_dataset, trained: Path, tmp_path: Path, capsys, tiny_onet_flags, cloud: str
) -> None:
    root = copy_dataset()
    path = root / "box" / "000002" / ds.POINTCLOUD  # the test instance
    pts = np.full((50, 3), np.nan) if cloud == "nan" else np.zeros((0, 3))
    np.savez(path, points=pts.astype(np.float32), normals=pts.astype(np.float32))
    problem = "NaN" if cloud == "nan" else "empty"
    # Training reads the test split only through validation if it is listed: move it to train.
    (root / "splits" / "train.lst").write_text("box/000002\nbox/000000\n")
    assert _train(root, tmp_path / "run", tiny_onet_flags) == 1
    line = _error_line(capsys)
    assert str(path) in line and problem in line
    assert not (tmp_path / "run").exists()
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(trained / LAST),
                "--dataset",
                str(root),
                "--split",
                "test",
                "--out",
                str(tmp_path / "rec"),
            ]
        )
        == 1
    )
    line = _error_line(capsys)
    assert str(path) in line and problem in line
    assert not (tmp_path / "rec").exists()
    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(trained / LAST),
                "--dataset",
                str(root),
                "--out",
                str(tmp_path / "eval"),
            ]
        )
        == 1
    )
    assert str(path) in _error_line(capsys)
    assert not (tmp_path / "eval").exists()


def test_checkpoint_of_another_method_or_version(
    trained: Path, synthetic_dataset: Path, tmp_path: Path, capsys, tiny_onet_flags
) -> None:
    run = tmp_path / "run"
    doc = torch.load(trained / LAST, weights_only=True)
    save_checkpoint(run / LAST, {**doc, "method": "ngp"})
    before = sorted(p.name for p in run.iterdir())
    assert _train(synthetic_dataset, run, tiny_onet_flags, "--resume") == 1
    line = _error_line(capsys)
    assert str(run / LAST) in line and "method 'ngp', not 'onet'" in line
    assert sorted(p.name for p in run.iterdir()) == before
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(run / LAST),
                "--method",
                "onet",
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "rec"),
            ]
        )
        == 1
    )
    assert "method 'ngp', not 'onet'" in _error_line(capsys)
    torch.save({**doc, "format_version": 7}, tmp_path / "future.pt")
    assert (
        main(["eval", "--checkpoint", str(tmp_path / "future.pt"), "--out", str(tmp_path / "eval")])
        == 1
    )
    line = _error_line(capsys)
    assert "future.pt" in line and "format_version 7 is not supported" in line
    assert not (tmp_path / "rec").exists() and not (tmp_path / "eval").exists()
    # Without --method, an unregistered method name in the checkpoint is also a clear error.
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(run / LAST),
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "rec"),
            ]
        )
        == 1
    )
    assert "unknown method 'ngp'" in _error_line(capsys)


def test_bad_options(trained: Path, tmp_path: Path, capsys) -> None:
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(trained / LAST),
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "r"),
                "-o",
                "nonsense=1",
            ]
        )
        == 1
    )
    assert "'nonsense' is unknown: method 'onet' knows" in _error_line(capsys)
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(trained / LAST),
                "--instance",
                "box/000002",
                "--out",
                str(tmp_path / "r"),
                "-o",
                "threshold=high",
            ]
        )
        == 1
    )
    assert "not a valid float" in _error_line(capsys)
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(trained / LAST),
                "--instance",
                "nope/000000",
                "--out",
                str(tmp_path / "r"),
            ]
        )
        == 1
    )
    assert "no instance 'nope/000000'" in _error_line(capsys)
    if not torch.cuda.is_available():
        assert (
            main(
                [
                    "reconstruct",
                    "--checkpoint",
                    str(trained / LAST),
                    "--device",
                    "cuda",
                    "--instance",
                    "box/000002",
                    "--out",
                    str(tmp_path / "r"),
                ]
            )
            == 1
        )
        assert "sees no CUDA device" in _error_line(capsys)
    assert not (tmp_path / "r").exists()
