"""``reconstruct --input CLOUD``: point-cloud files (.ply, .npz, .xyz) read and checked, held as
a one-instance dataset, reconstructed into a bundle in the file's own frame (issue 11)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.cli import main
from core.cloud_input import cloud_dataset, read_cloud
from core.data import reconstruction_inputs
from datagen.bundle import read_bundle
from datagen.dataset import DatasetError

SMALL = [
    "-o",
    "grids=32",
    "-o",
    "steps=60",
    "-o",
    "lr=5e-3",
    "-o",
    "n_source=1500",
    "-o",
    "n_mesh_samples=1500",
]
# A 0.8 x 0.5 x 0.3 box, scaled 2x and moved: the bundle must come back in this frame.
CENTRE, SCALE = np.array([2.0, -3.0, 1.0]), 2.0


def _box(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.3))
    pts, face = trimesh.sample.sample_surface(box, n, seed=seed)
    return pts * SCALE + CENTRE, box.face_normals[face]


def _write_ascii_ply(path: Path, pts: np.ndarray, nrm: np.ndarray | None) -> None:
    props = "xyz" if nrm is None else ("x", "y", "z", "nx", "ny", "nz")
    rows = pts if nrm is None else np.hstack([pts, nrm])
    head = ["ply", "format ascii 1.0", f"element vertex {len(pts)}"]
    head += [f"property float {p}" for p in props] + ["end_header"]
    body = "\n".join(" ".join(f"{x:.7g}" for x in r) for r in rows)
    path.write_text("\n".join(head) + "\n" + body + "\n")


def test_every_format_reads_back_the_same_cloud(tmp_path: Path) -> None:
    pts, nrm = _box(200)
    _write_ascii_ply(tmp_path / "a.ply", pts, nrm)
    (tmp_path / "b.ply").write_bytes(trimesh.PointCloud(pts).export(file_type="ply"))
    np.savetxt(tmp_path / "c.xyz", np.hstack([pts, nrm]))
    np.savetxt(tmp_path / "d.txt", pts)
    canon = (pts - CENTRE) / SCALE  # an npz with loc/scale holds canonical points
    np.savez(tmp_path / "e.npz", points=canon, normals=nrm, loc=CENTRE, scale=SCALE)
    np.savez(tmp_path / "f.npz", points=pts)
    for name, has_normals in [
        ("a.ply", True),
        ("b.ply", False),
        ("c.xyz", True),
        ("d.txt", False),
        ("e.npz", True),
        ("f.npz", False),
    ]:
        p, n = read_cloud(tmp_path / name)
        np.testing.assert_allclose(p, pts, atol=1e-5, err_msg=name)
        assert (n is not None) == has_normals, name
        if n is not None:
            np.testing.assert_allclose(n, nrm, atol=1e-5, err_msg=name)


@pytest.mark.parametrize(
    ("name", "make", "problem"),
    [
        ("gone.ply", None, "file is missing"),
        ("c.obj", lambda p: p.write_text("v 0 0 0\n"), "unknown point-cloud format"),
        ("nan.xyz", lambda p: np.savetxt(p, np.r_[_box(40)[0], [[np.nan] * 3]]), "NaN"),
        ("few.xyz", lambda p: np.savetxt(p, _box(15)[0]), "at least 16"),
        ("one.xyz", lambda p: np.savetxt(p, np.ones((40, 3))), "one place"),
        ("cols.txt", lambda p: np.savetxt(p, np.ones((40, 4))), "3 columns"),
        ("junk.ply", lambda p: p.write_bytes(b"ply\nrubbish"), "PLY"),
        ("nop.npz", lambda p: np.savez(p, xyz=np.ones((40, 3))), "no 'points'"),
        (
            "badn.npz",
            lambda p: np.savez(p, points=_box(40)[0], normals=np.ones((39, 3))),
            "do not match",
        ),
        ("scale0.npz", lambda p: np.savez(p, points=_box(40)[0], scale=0.0), "scale"),
        ("empty.xyz", lambda p: p.write_text(""), "holds no points"),
        ("line.xyz", lambda p: np.savetxt(p, np.outer(np.linspace(0, 1, 50), [1, 2, 3])), "line"),
        (
            "plane.xyz",
            lambda p: np.savetxt(p, np.c_[np.random.default_rng(0).random((50, 2)), np.zeros(50)]),
            "plane",
        ),
    ],
)
def test_a_bad_cloud_file_is_named_with_its_problem(
    tmp_path: Path, capsys, name: str, make, problem: str
) -> None:
    path = tmp_path / name
    if make is not None:
        make(path)
    with pytest.raises(DatasetError, match=problem) as e:
        read_cloud(path)
    assert e.value.path == path
    out = tmp_path / "bundle"
    capsys.readouterr()
    assert main(["reconstruct", "--method", "sap", "--input", str(path), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert name in err and problem.split()[0] in err
    assert not out.exists()


def test_a_point_cloud_instance_is_fitted_as_given(tmp_path: Path) -> None:
    """No noise and no repeats for a user's cloud; the benchmark's noisy subsample otherwise."""
    pts, _ = _box(500)
    (tmp_path / "box.xyz").write_text("\n".join(" ".join(map(str, r)) for r in pts))
    with cloud_dataset(tmp_path / "box.xyz") as dataset:
        (inst,) = dataset.instances()
        assert inst.is_point_cloud() and not inst.has("mesh.ply")
        cloud = inst.load_pointcloud()
        assert np.all(cloud.normals == 0)  # an .xyz of 3 columns carries no normals
        few = reconstruction_inputs(inst, cloud.points, 300, 0.05, seed=0)
        assert len(np.unique(few, axis=0)) == 300
        assert np.isin(few.view("f4,f4,f4"), cloud.points.view("f4,f4,f4")).all()  # exact points
        everything = reconstruction_inputs(inst, cloud.points, 3000, 0.05, seed=0)
        assert len(everything) == 500  # never repeated to reach n
        root = dataset.root
    assert not root.exists()  # the temporary dataset is gone


def test_reconstruct_a_ply_with_sap_into_a_bundle_in_the_files_frame(
    tmp_path: Path, capsys
) -> None:
    pts, nrm = _box()
    cloud = tmp_path / "scan" / "box.ply"
    cloud.parent.mkdir()
    _write_ascii_ply(cloud, pts, nrm)
    out = tmp_path / "bundle"
    argv = ["reconstruct", "--method", "sap", "--input", str(cloud), "--out", str(out), *SMALL]
    assert main(argv) == 0
    b = read_bundle(out)
    assert b.method == "sap" and b.metrics == {}
    assert b.source["dataset"] is None and b.source["input"] == str(cloud.resolve())
    assert len(b.source["input_sha256"]) == 64
    doc = json.loads((out / "bundle.json").read_text())
    assert doc["reconstruction"]["watertight"] and doc["reconstruction"]["is_volume"]
    mesh = trimesh.load(out / "mesh.ply", process=False)
    lo, hi = mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, CENTRE, atol=0.1)  # world frame = the file's
    np.testing.assert_allclose(hi - lo, SCALE * np.array([0.8, 0.5, 0.3]), atol=0.2)
    # The file's folder and --dataset with --input are refused; the input is untouched.
    before = cloud.read_bytes()
    capsys.readouterr()
    assert main([*argv[:5], "--out", str(cloud.parent), *SMALL]) == 1
    assert "holds the input" in capsys.readouterr().err
    assert main([*argv, "--dataset", str(tmp_path)]) == 1
    assert "not both" in capsys.readouterr().err
    assert cloud.read_bytes() == before


def test_a_shipped_convonet_reconstructs_a_cloud_file(tmp_path: Path) -> None:
    """--input is not SAP's alone: any method that reads point clouds takes a file."""
    pts, _ = _box()
    np.savetxt(tmp_path / "box.xyz", pts)
    out = tmp_path / "bundle"
    argv = ["--model", "convonet-objects", "--input", str(tmp_path / "box.xyz")]
    assert main(["reconstruct", *argv, "--out", str(out), "--threads", "2"]) == 0
    mesh = trimesh.load(out / "mesh.ply", process=False)
    lo, hi = mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, CENTRE, atol=0.1)
    np.testing.assert_allclose(hi - lo, SCALE * np.array([0.8, 0.5, 0.3]), atol=0.2)
    assert read_bundle(out).source["checkpoint"].endswith("model.pt")
