"""core.bundle: reconstruction bundles in the world frame, previews, metrics, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from core import bundle as cb
from core.evaluate import mesh_scores
from datagen import dataset as ds
from datagen.bundle import read_bundle


def _canonical_box(inst: ds.Instance) -> trimesh.Trimesh:
    return inst.load_mesh()  # the ground truth: canonical frame, as a method would return it


def test_bundle_is_world_frame_with_source_cameras(synthetic_dataset: Path, tmp_path: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    inst = d.instance("box/000002")
    mesh = _canonical_box(inst)
    metrics = mesh_scores(mesh, inst, n_samples=20_000)
    out = cb.write_bundle(
        tmp_path / "b",
        method="onet",
        dataset=d,
        instance=inst,
        mesh=mesh,
        metrics=metrics,
        config={"threshold": 0.2},
        seed=3,
        extras={"n_evaluated": np.int64(12), "bad": float("nan")},
    )
    b = read_bundle(out)  # the add-on's reader validates files, conventions and cameras
    assert b.method == "onet" and b.source["instance"] == "box/000002"
    assert b.files == {"mesh": "mesh.ply", "cameras": "cameras.json", "preview": "preview.png"}
    pts = inst.load_points()
    world = trimesh.load(b.mesh_path, process=False, force="mesh")
    np.testing.assert_allclose(world.vertices, mesh.vertices * pts.scale + pts.loc, atol=1e-5)
    assert b.doc["frame"] == "world" and b.doc["seed"] == 3
    assert b.doc["source"]["scale"] == pytest.approx(pts.scale)
    src, got = inst.views(), b.views()
    assert len(got) == len(src)
    for s, g in zip(src, got, strict=True):
        np.testing.assert_allclose(g.c2w, s.c2w)
        np.testing.assert_allclose(g.K, s.K)
        assert g.rgb is None  # the images stay in the dataset
    # A perfect reconstruction scores as one, up to the sampling floor of 20,000 GT surface
    # points (mean spacing ~0.016 on this box).
    assert b.metrics["iou"] > 0.97
    assert b.metrics["chamfer_l1"] < 0.01 and b.metrics["fscore@0.02"] > 0.9
    assert b.metrics["normal_consistency"] > 0.97
    doc = json.loads((out / "bundle.json").read_text())  # strict JSON: NaN became null
    assert doc["reconstruction"] == {"n_evaluated": 12, "bad": None}
    assert "torch" in doc["versions"] or "numpy" in doc["versions"]


def test_preview_shows_the_mesh_where_the_view_sees_the_object(synthetic_dataset: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    inst = d.instance("sphere/000001")
    pts = inst.load_points()
    world = cb.to_world(_canonical_box(inst), pts.loc, pts.scale)
    img = cb.render_preview(world, inst, 0, min_size=1)
    v = inst.views()[0]
    gap = max(2, v.width // 32)
    assert img.shape == (v.height, 2 * v.width + gap, 3) and img.dtype == np.uint8
    left, right = img[:, : v.width], img[:, v.width + gap :]
    alpha = inst.load_rgba(0)[..., 3] > 0
    rendered = np.any(left < 250, axis=-1)
    # The ground truth mesh, rendered from the same camera, covers the same pixels.
    assert (rendered != alpha).mean() < 0.02
    assert np.all(right[~alpha] == 255)  # GT composited on white
    big = cb.render_preview(world, inst, 0, min_size=256)
    assert min(big.shape[:2]) >= 256


def test_failed_bundle_leaves_nothing_and_keeps_the_old_one(
    synthetic_dataset: Path, tmp_path: Path, monkeypatch
) -> None:
    d = ds.Dataset(synthetic_dataset)
    inst = d.instance("box/000002")
    mesh = _canonical_box(inst)
    target = tmp_path / "bundle"
    cb.write_bundle(
        target, method="onet", dataset=d, instance=inst, mesh=mesh, metrics={}, config={}, seed=0
    )
    before = (target / "bundle.json").read_bytes()

    def boom(*a, **k):
        raise RuntimeError("preview failed")

    monkeypatch.setattr(cb, "render_preview", boom)
    with pytest.raises(RuntimeError):
        cb.write_bundle(
            target,
            method="onet",
            dataset=d,
            instance=inst,
            mesh=mesh,
            metrics={"iou": 0.1},
            config={},
            seed=1,
        )
    assert (target / "bundle.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]  # no temporaries left
    with pytest.raises(RuntimeError):
        cb.write_bundle(
            tmp_path / "new",
            method="onet",
            dataset=d,
            instance=inst,
            mesh=mesh,
            metrics={},
            config={},
            seed=1,
        )
    assert not (tmp_path / "new").exists()


def test_empty_reconstruction_still_makes_a_valid_bundle(
    synthetic_dataset: Path, tmp_path: Path
) -> None:
    d = ds.Dataset(synthetic_dataset)
    inst = d.instance("box/000002")
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    metrics = mesh_scores(empty, inst, n_samples=1000)
    assert metrics["empty_mesh"] is True and metrics["iou"] == 0.0
    out = cb.write_bundle(
        tmp_path / "b",
        method="onet",
        dataset=d,
        instance=inst,
        mesh=empty,
        metrics=metrics,
        config={},
        seed=0,
    )
    assert read_bundle(out).metrics["empty_mesh"] is True
    preview = np.asarray(Image.open(out / "preview.png"))
    assert preview.shape[2] == 3


def test_textured_bundle_from_the_source_views(synthetic_dataset: Path, tmp_path: Path) -> None:
    d = ds.Dataset(synthetic_dataset)
    inst = d.instance("box/000002")
    src = cb.write_bundle(
        tmp_path / "b",
        method="onet",
        dataset=d,
        instance=inst,
        mesh=_canonical_box(inst),
        metrics={"iou": 1.0},
        config={},
        seed=0,
    )
    result = cb.write_textured_bundle(
        read_bundle(src), d, tmp_path / "t", max_faces=500, texture_size=128
    )
    t = read_bundle(tmp_path / "t")
    assert {"mesh", "cameras", "preview", "mesh_glb", "mesh_obj", "mesh_mtl", "texture"} == set(
        t.files
    )
    assert t.doc["texture"]["faces"] == result["faces"] <= 500
    assert t.doc["texture"]["faces_in"] == len(inst.load_mesh().faces)
    assert t.metrics == {"iou": 1.0}  # the source bundle's record is kept
    assert result["coverage"] > 0.5
    glb = trimesh.load(tmp_path / "t" / "mesh.glb", force="mesh", process=False)
    assert len(glb.faces) == result["faces"]
    # Exporting in place replaces the bundle once the new one is complete.
    cb.write_textured_bundle(read_bundle(src), d, src, max_faces=300, texture_size=64)
    assert read_bundle(src).doc["texture"]["faces"] <= 300
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "t"]
