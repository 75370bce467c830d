"""python -m core against an adversarial user: nothing the user had is lost, no id or path leaves
its root, and every bad input is one ``error: <file>: <problem>`` line with a non-zero exit,
before any work and with no output written (docs/FAULTS.md lists the cases)."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from core.cli import main
from datagen import dataset as ds


def snapshot(root: Path) -> dict[str, str]:
    """Every file and link under ``root`` (and ``root`` itself if a file): relative path ->
    sha256 of the bytes, or the link target. Compared before/after to prove nothing changed."""
    root = Path(root)
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "link:" + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = "dir"
    return out


@pytest.fixture(scope="module")
def checkpoint(synthetic_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ONet trained by the CLI on the shared synthetic dataset."""
    from core.methods.onet import ONetConfig  # noqa: F401

    out = tmp_path_factory.mktemp("untrusted") / "run"
    flags = [
        "--model.c-dim",
        "16",
        "--model.encoder-hidden",
        "16",
        "--model.decoder-hidden",
        "16",
        "--data.n-points",
        "256",
        "--data.n-inputs",
        "128",
        "--batch-size",
        "2",
        "--lr",
        "1e-3",
        "--extraction.resolution0",
        "8",
        "--extraction.upsampling-steps",
        "1",
    ]
    assert (
        main(
            [
                "train",
                "onet",
                "--dataset",
                str(synthetic_dataset),
                "--out",
                str(out),
                "--iterations",
                "2",
                "--validate-every",
                "0",
                "--val-points",
                "500",
                "--no-progress-bar",
                *flags,
            ]
        )
        == 0
    )
    return out / "checkpoint.pt"


def _reconstruct(checkpoint: Path, dataset: Path, *args: str) -> int:
    return main(
        [
            "reconstruct",
            "--checkpoint",
            str(checkpoint),
            "--dataset",
            str(dataset),
            "--no-metrics",
            *args,
        ]
    )


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "no error printed"
    assert err[-1].startswith("error: "), err
    return err[-1]


# ---------------------------------------------------------------------------------------------
# Data loss: a command replaces only an output it recognises as its own


def test_reconstruct_refuses_a_user_folder(
    checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("years of work")
    before = snapshot(user)
    assert _reconstruct(checkpoint, data, "--instance", "box/000002", "--out", str(user)) == 1
    err = _error(capsys)
    assert str(user) in err and "is not a reconstruction bundle" in err
    assert snapshot(user) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset-copy", "mine"]


def test_reconstruct_replaces_its_own_bundle(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "bundle"
    assert (
        _reconstruct(checkpoint, synthetic_dataset, "--instance", "box/000002", "--out", str(out))
        == 0
    )
    (out / "preview.png").write_bytes(b"stale")
    assert (
        _reconstruct(checkpoint, synthetic_dataset, "--instance", "box/000002", "--out", str(out))
        == 0
    )
    assert (out / "preview.png").read_bytes() != b"stale"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]


@pytest.mark.parametrize("where", ["root", "inside", "instance", "parent"])
def test_reconstruct_refuses_out_in_or_around_the_dataset(
    where: str, checkpoint: Path, copy_dataset: Callable[[], Path], capsys
) -> None:
    data = copy_dataset()
    before = snapshot(data.parent)
    out = {
        "root": data,
        "inside": data / "bundles",
        "instance": data / "box" / "000002",
        "parent": data.parent,
    }[where]
    args = ("--split", "test") if where != "instance" else ("--instance", "box/000002")
    assert _reconstruct(checkpoint, data, *args, "--out", str(out)) == 1
    err = _error(capsys)
    assert "the input" in err and str(out) in err
    assert snapshot(data.parent) == before


def test_reconstruct_refuses_a_file_as_out(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    assert (
        _reconstruct(
            checkpoint, synthetic_dataset, "--instance", "box/000002", "--out", str(target)
        )
        == 1
    )
    assert "exists and is not a folder" in _error(capsys)
    assert target.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]  # no .tmp-old-*


def test_split_reconstruct_keeps_user_folders_beside_bundles(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "bundles"
    (out / "box" / "000002").mkdir(parents=True)
    (out / "box" / "000002" / "mine.txt").write_text("not a bundle")
    (out / "readme.txt").write_text("my folder of results")
    before = snapshot(out)
    assert _reconstruct(checkpoint, synthetic_dataset, "--split", "test", "--out", str(out)) == 1
    assert "box/000002" in _error(capsys)
    assert snapshot(out) == before
    # Without the clash the bundles go in beside the user's file.
    (out / "box" / "000002" / "mine.txt").unlink()
    assert _reconstruct(checkpoint, synthetic_dataset, "--split", "test", "--out", str(out)) == 0
    assert (out / "readme.txt").read_text() == "my folder of results"
    assert (out / "box" / "000002" / "bundle.json").is_file()


def test_export_refuses_a_user_folder(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    bundle = tmp_path / "bundle"
    assert (
        _reconstruct(
            checkpoint, synthetic_dataset, "--instance", "box/000002", "--out", str(bundle)
        )
        == 0
    )
    user = tmp_path / "mine"
    user.mkdir()
    (user / "a.txt").write_text("mine")
    before = snapshot(user)
    assert (
        main(
            [
                "export",
                "--bundle",
                str(bundle),
                "--out",
                str(user),
                "--max-faces",
                "200",
                "--texture-size",
                "64",
            ]
        )
        == 1
    )
    assert "is not a reconstruction bundle" in _error(capsys)
    assert snapshot(user) == before


def test_train_refuses_a_user_folder_and_the_dataset(
    synthetic_dataset: Path, tmp_path: Path, tiny_onet_flags: list[str], capsys
) -> None:
    user = tmp_path / "mine"
    user.mkdir()
    (user / "log.txt").write_text("mine")
    before = snapshot(user)
    base = [
        "train",
        "onet",
        "--dataset",
        str(synthetic_dataset),
        "--iterations",
        "1",
        "--no-progress-bar",
        *tiny_onet_flags,
    ]
    assert main([*base, "--out", str(user)]) == 1
    assert "holds files a training run did not write (log.txt)" in _error(capsys)
    assert snapshot(user) == before
    data_before = snapshot(synthetic_dataset)
    assert main([*base, "--out", str(synthetic_dataset / "run")]) == 1
    assert "is inside the input" in _error(capsys)
    assert snapshot(synthetic_dataset) == data_before


def test_eval_refuses_foreign_metrics(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "paper"
    out.mkdir()
    (out / "metrics.md").write_text("# my hand-written table")
    before = snapshot(out)
    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(checkpoint),
                "--dataset",
                str(synthetic_dataset),
                "--out",
                str(out),
                "--n-samples",
                "500",
            ]
        )
        == 1
    )
    assert "metrics.md: exists and is not an evaluation" in _error(capsys)
    assert snapshot(out) == before


# ---------------------------------------------------------------------------------------------
# Ids and paths that would escape their root


def _with_manifest_id(data: Path, bad: str) -> None:
    """Rename the test instance's manifest record (and split entry) to ``bad``."""
    doc = json.loads((data / ds.MANIFEST).read_text())
    doc["instances"][bad] = doc["instances"].pop("box/000002")
    (data / ds.MANIFEST).write_text(json.dumps(doc))
    (data / "splits" / "test.lst").write_text(f"{bad}\n")


@pytest.mark.parametrize(
    "bad", ["../outside", "box/../../outside", "/etc", "box/.hidden", "box/a/b"]
)
def test_unsafe_manifest_ids_are_refused(
    bad: str, checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    _with_manifest_id(data, bad)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "points.npz").write_bytes(b"victim")
    before = snapshot(tmp_path)
    out = tmp_path / "bundles"
    assert _reconstruct(checkpoint, data, "--split", "test", "--out", str(out)) == 1
    err = _error(capsys)
    assert str(data / ds.MANIFEST) in err and repr(bad) in err
    assert snapshot(tmp_path) == before


def test_split_list_cannot_reach_outside(
    checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    (data / "splits" / "test.lst").write_text("../victim\n")
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "photos.txt").write_text("irreplaceable")
    before = snapshot(tmp_path)
    assert _reconstruct(checkpoint, data, "--split", "test", "--out", str(tmp_path / "out")) == 1
    err = _error(capsys)
    assert "test.lst" in err and "'../victim'" in err
    assert snapshot(tmp_path) == before


def test_symlinked_instance_file_outside_is_refused(
    checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    inst = data / "box" / "000002"
    secret = tmp_path / "secret.npz"
    os.replace(inst / ds.POINTS, secret)
    (inst / ds.POINTS).symlink_to(secret)
    assert (
        _reconstruct(checkpoint, data, "--instance", "box/000002", "--out", str(tmp_path / "b"))
        == 1
    )
    err = _error(capsys)
    assert "points.npz" in err and "outside" in err
    assert not (tmp_path / "b").exists()


def test_symlinked_instance_folder_outside_is_refused(
    checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    elsewhere = tmp_path / "elsewhere"
    os.replace(data / "box" / "000002", elsewhere)
    (data / "box" / "000002").symlink_to(elsewhere, target_is_directory=True)
    assert (
        _reconstruct(checkpoint, data, "--instance", "box/000002", "--out", str(tmp_path / "b"))
        == 1
    )
    assert "outside" in _error(capsys)


# ---------------------------------------------------------------------------------------------
# Wrong results with exit 0, now errors


def test_eval_without_split_lists_is_an_error(
    checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    for p in (data / "splits").iterdir():
        p.unlink()
    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(checkpoint),
                "--dataset",
                str(data),
                "--split",
                "test",
                "--out",
                str(tmp_path / "eval"),
            ]
        )
        == 1
    )
    err = _error(capsys)
    assert "test.lst" in err and "no 'test' split list" in err
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("scale", np.float32(0.0), "scale must be one finite positive number"),
        ("scale", np.float32(-2.0), "scale must be one finite positive number"),
        ("scale", np.ones(3, np.float32), "scale must be one finite positive number"),
        ("loc", np.zeros(2, np.float32), "loc must be 3 finite numbers"),
        ("loc", np.array([0, np.nan, 0], np.float32), "loc must be 3 finite numbers"),
    ],
)
def test_bad_loc_and_scale_are_refused(
    key: str,
    value: np.ndarray,
    message: str,
    checkpoint: Path,
    copy_dataset: Callable[[], Path],
    tmp_path: Path,
    capsys,
) -> None:
    data = copy_dataset()
    path = data / "box" / "000002" / ds.POINTS
    with np.load(path) as z:
        arrays = dict(z)
    arrays[key] = value
    np.savez(path, **arrays)
    assert (
        _reconstruct(checkpoint, data, "--instance", "box/000002", "--out", str(tmp_path / "b"))
        == 1
    )
    err = _error(capsys)
    assert str(path) in err and message in err
    assert not (tmp_path / "b").exists()


def test_unknown_manifest_status_is_an_error(
    checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    doc = json.loads((data / ds.MANIFEST).read_text())
    doc["instances"]["box/000002"]["status"] = "done"
    (data / ds.MANIFEST).write_text(json.dumps(doc))
    assert _reconstruct(checkpoint, data, "--split", "test", "--out", str(tmp_path / "b")) == 1
    assert "status is 'done'" in _error(capsys)


# ---------------------------------------------------------------------------------------------
# Clear errors instead of tracebacks, before the work starts


@pytest.mark.parametrize("near", ["close", None, -1.0, [1]])
def test_bad_near_names_cameras_json(
    near, checkpoint: Path, copy_dataset: Callable[[], Path], tmp_path: Path, capsys
) -> None:
    data = copy_dataset()
    path = data / "box" / "000002" / ds.CAMERAS
    doc = json.loads(path.read_text())
    doc["views"][1]["near"] = near
    path.write_text(json.dumps(doc))
    assert (
        _reconstruct(checkpoint, data, "--instance", "box/000002", "--out", str(tmp_path / "b"))
        == 1
    )
    err = _error(capsys)
    assert str(path) in err and "views[1]" in err and "near" in err


def test_preview_view_out_of_range_fails_before_work(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    t0 = time.perf_counter()
    assert (
        _reconstruct(
            checkpoint,
            synthetic_dataset,
            "--split",
            "test",
            "--preview-view",
            "99",
            "--out",
            str(tmp_path / "b"),
        )
        == 1
    )
    err = _error(capsys)
    assert "cameras.json" in err and "--preview-view 99 does not exist (0 to 5)" in err
    assert not (tmp_path / "b").exists()
    assert time.perf_counter() - t0 < 20


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--lr", "nan", "is not a finite number"),
        ("--lr", "-1e-3", "must be > 0"),
        ("--iterations", "-5", "must be >= 1"),
        ("--batch-size", "0", "must be >= 1"),
        ("--extraction.threshold", "1.5", "must be < 1"),
        ("--val-points", "inf", "is not a valid int"),
    ],
)
def test_bad_training_numbers_are_refused_at_parse_time(
    flag: str, value: str, message: str, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    assert (
        main(
            [
                "train",
                "onet",
                "--dataset",
                str(synthetic_dataset),
                "--out",
                str(tmp_path / "run"),
                f"{flag}={value}",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert f"argument {flag}: " in err and message in err
    assert not (tmp_path / "run").exists()


def test_extraction_grid_that_cannot_fit_is_refused(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    t0 = time.perf_counter()
    assert (
        _reconstruct(
            checkpoint,
            synthetic_dataset,
            "--instance",
            "box/000002",
            "-o",
            "extraction=dense",
            "-o",
            "resolution=100000",
            "--out",
            str(tmp_path / "b"),
        )
        == 1
    )
    err = _error(capsys)
    assert "100000^3 extraction grid needs about" in err and "GiB are available" in err
    assert time.perf_counter() - t0 < 20
    assert (
        main(
            [
                "reconstruct",
                "--checkpoint",
                str(checkpoint),
                "--instance",
                "box/000002",
                "-o",
                "resolution=-3",
                "--out",
                str(tmp_path / "b"),
            ]
        )
        == 1
    )
    assert "resolution: must be >= 2" in _error(capsys)
    assert not (tmp_path / "b").exists()


def test_errors_reach_the_addon_as_ns_error(
    checkpoint: Path, synthetic_dataset: Path, tmp_path: Path, capsys
) -> None:
    """With --progress-lines (the add-on's jobs), the error line is followed by the protocol's
    NS_ERROR line carrying the same message (datagen.progress, one implementation)."""
    from datagen.progress import parse_error_tag

    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    assert (
        _reconstruct(
            checkpoint,
            synthetic_dataset,
            "--instance",
            "box/000002",
            "--out",
            str(target),
            "--progress-lines",
        )
        == 1
    )
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-2].startswith("error: ") and lines[-1].startswith("NS_ERROR ")
    assert parse_error_tag(lines[-1]) == lines[-2].removeprefix("error: ")
