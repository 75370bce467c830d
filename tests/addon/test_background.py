"""Background work through the operators, with the real ``python -m core`` and ``python -m
datagen``: reconstruct-then-import, a failing core's error as the report, reconstructing the
*selection* end to end (render it, reconstruct it, import the bundle with its cameras, the
temporary dataset gone afterwards), rendering the selection into a dataset (under the manifest
lock), and start / poll / cancel of a job whose process tree must vanish."""

from __future__ import annotations

import importlib
import json
import os
import stat
import sys
import tempfile
import threading
import time
from pathlib import Path

import bpy
import numpy as np
import pytest

from datagen import conventions as cv
from datagen.bundle import read_bundle
from datagen.dataset import MANIFEST, Dataset, read_depth, read_json, read_rgba
from datagen.manifest import MANIFEST_LOCK, FileLock

# A child that starts a grandchild and sleeps, printing one progress line: what cancelling a job
# must clean up (its whole process group). The real core never forks, so this one test keeps a
# stand-in; every test of what core does runs the real one.
PROCESS_TREE = r"""
import json, os, subprocess, sys, time
from pathlib import Path
args = sys.argv[1:]
state = Path(os.environ["NS_TEST_STATE"])
state.mkdir(parents=True, exist_ok=True)
(state / "argv.json").write_text(json.dumps({"argv": args, "pythonpath": os.environ.get("PYTHONPATH", ""),
                                             "protocol": os.environ.get("NS_PROGRESS_PROTOCOL")}))
g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
(state / "pids").write_text(f"{os.getpid()} {g.pid}")
print("NS_PROGRESS 1 4 loading checkpoint", flush=True)
time.sleep(120)
"""


@pytest.fixture
def process_tree(addon_prefs, tmp_path: Path, monkeypatch):
    """A 'Python for core' that runs PROCESS_TREE whatever it is asked to run."""
    script = tmp_path / "process_tree.py"
    script.write_text(PROCESS_TREE)
    exe = tmp_path / "tree-python"
    exe.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{script}" "$@"\n')
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)
    addon_prefs.core_python_path = str(exe)
    addon_prefs.log_dir = str(tmp_path / "logs")
    state = tmp_path / "state"
    monkeypatch.setenv("NS_TEST_STATE", str(state))
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"not really")
    (tmp_path / "ds").mkdir()
    return {"state": state, "ckpt": ckpt, "dataset": tmp_path / "ds"}


def _runner(addon):
    return importlib.import_module(f"{addon.__name__}.runner")


def _job_item(slot: str):
    return next(it for it in bpy.context.window_manager.neural_scenes_jobs if it.slot == slot)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


def test_start_poll_cancel_through_operators(addon, process_tree, tmp_path: Path) -> None:
    runner = _runner(addon)
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        checkpoint=str(process_tree["ckpt"]), dataset=str(process_tree["dataset"]), instance="chair/000000",
        out=str(out), mode="ASYNC",
    )  # fmt: skip
    assert r == {"FINISHED"}
    assert runner.is_running("reconstruct")
    deadline = time.monotonic() + 30
    pids = process_tree["state"] / "pids"
    while not (pids.exists() and _job_item("reconstruct").progress > 0):
        assert time.monotonic() < deadline, "no progress from the child"
        bpy.ops.ns.poll_jobs()  # what the timer does when Blender has an event loop
        time.sleep(0.05)
    item = _job_item("reconstruct")
    assert item.state == "RUNNING" and item.known_total
    assert item.progress == pytest.approx(0.25) and "loading checkpoint" in item.message
    child, grandchild = (int(x) for x in pids.read_text().split())
    assert _alive(child) and _alive(grandchild)

    called = json.loads((process_tree["state"] / "argv.json").read_text())
    assert called["argv"][:8] == [
        "-m",
        "core",
        "reconstruct",
        "--checkpoint",
        str(process_tree["ckpt"]),
        "--dataset",
        str(process_tree["dataset"]),
        "--instance",
    ]
    assert called["argv"][called["argv"].index("--out") + 1] == str(out)
    assert "--progress-lines" in called["argv"]
    ext_dir = Path(addon.__file__).resolve().parents[1]
    assert str(ext_dir) in called["pythonpath"].split(os.pathsep)
    assert called["protocol"] == "1"

    assert bpy.ops.ns.cancel_job(slot="reconstruct") == {"FINISHED"}
    deadline = time.monotonic() + 10
    while (_alive(child) or _alive(grandchild)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child) and not _alive(grandchild)
    assert _job_item("reconstruct").state == "CANCELLED"
    assert not runner.is_running("reconstruct")
    assert not out.exists() or not (out / "bundle.json").exists()
    log = Path(_job_item("reconstruct").log_path)
    assert log.is_file() and "core reconstruct" in log.read_text().splitlines()[0]


def _cams(coll) -> list:
    return sorted((o for o in coll.all_objects if o.type == "CAMERA"), key=lambda o: o.name)


def test_reconstruct_then_import_the_bundle(addon, real_core, tmp_path: Path) -> None:
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(out=str(out), method="onet", **real_core["args"])
    assert r == {"FINISHED"}
    b = read_bundle(out)
    assert b.method == "onet" and b.source["instance"] == "sphere/000001"
    (coll,) = bpy.context.scene.collection.children
    assert coll.name.startswith("onet sphere/000001")
    cams = _cams(coll)
    assert len(cams) == len(real_core["views"]) == 2
    for cam, v in zip(cams, real_core["views"], strict=True):
        np.testing.assert_allclose(
            np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-5
        )
    item = _job_item("reconstruct")
    assert item.state == "FINISHED" and "imported 2 camera" in item.message
    log = Path(item.log_path).read_text()
    assert "--method onet" in log.splitlines()[0] and "NS_PROGRESS" in log


def test_failed_reconstruct_reports_the_childs_error(
    addon, real_core, helpers, tmp_path: Path
) -> None:
    """The real core refuses a file that is not a checkpoint; its ``error:`` line is the report."""
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not really")
    before = helpers.scene_fingerprint()
    args = {**real_core["args"], "checkpoint": str(bad)}
    with pytest.raises(
        RuntimeError,
        match=r"reconstruct: failed: exit code 1: .*model\.pt: not a readable checkpoint",
    ):
        bpy.ops.ns.reconstruct(out=str(tmp_path / "b"), **args)
    assert helpers.scene_fingerprint() == before
    assert not (tmp_path / "b").exists()


@pytest.fixture
def scratch(tmp_path: Path, monkeypatch) -> Path:
    """The temporary folder the operators make their ns-selection-* datasets in (tempfile's)."""
    folder = tmp_path / "scratch"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def test_reconstruct_from_the_selection(addon, real_core, scratch: Path, tmp_path: Path) -> None:
    """Issue 9, end to end with the real core: the selected objects become a temporary dataset
    instance (point cloud, mesh, two rendered views; no points.npz), the real ``python -m core
    reconstruct`` reconstructs it, the bundle is imported with its cameras (their images packed),
    and the temporary dataset is gone."""
    selection_dataset = importlib.import_module(f"{addon.__name__}.selection_dataset")
    _cube_scene()
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        checkpoint=real_core["args"]["checkpoint"], source="SELECTION", selection_views=2, out=str(out),
        device="cpu", images="BACKGROUND", mode="WAIT", timeout=240,
    )  # fmt: skip
    assert r == {"FINISHED"}, r
    b = read_bundle(out)
    assert b.method == "onet" and b.source["instance"] == "selection/input"
    tmp_ds = Path(b.source["dataset"])
    assert tmp_ds.parent == scratch and tmp_ds.name.startswith("ns-selection-")
    assert not tmp_ds.exists() and list(scratch.iterdir()) == []  # removed once imported
    # The bundle's cameras are the selection's views: looking at the cube's centre (0.3, -0.2,
    # 0.5) from where the add-on's sampler put them.
    lo, hi = np.array([-0.7, -0.7, 0.0]), np.array([1.3, 0.3, 1.0])
    settings = selection_dataset.SelectionRenderSettings(views=2, resolution=64, samples=8)
    expected = selection_dataset.sample_views(np.stack([lo, hi]), settings)
    views = b.views()
    assert len(views) == 2
    for v, e in zip(views, expected, strict=True):
        np.testing.assert_allclose(v.c2w, e.c2w, atol=1e-6)
        np.testing.assert_allclose(v.K, e.K, atol=1e-9)
    (coll,) = [
        c
        for c in bpy.context.scene.collection.children
        if c.name.startswith("onet selection/input")
    ]
    cams = _cams(coll)
    assert len(cams) == 2
    for cam, v in zip(cams, views, strict=True):
        np.testing.assert_allclose(
            np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-5
        )
        img = cam.data.background_images[0].image
        assert img.packed_file is not None and tuple(img.size) == (64, 64)  # survived the deletion
    # core took the frame from pointcloud.npz (the instance has no points.npz): the selection's
    # bounding-box centre and longest side. The reconstruction is in the world frame, inside the
    # selection's padded box (extraction pads the canonical cube by 0.1; a 2-iteration model may
    # also find nothing: then the bundle holds an empty mesh and only cameras come in).
    centre, longest = (lo + hi) / 2, float((hi - lo).max())
    np.testing.assert_allclose(b.source["loc"], centre, atol=1e-6)
    assert b.source["scale"] == pytest.approx(longest)
    meshes = [o for o in coll.all_objects if o.type == "MESH"]
    assert len(meshes) <= 1
    for m in meshes:
        co = np.array([tuple(m.matrix_world @ p.co) for p in m.data.vertices])
        assert np.all(np.abs(co - centre) <= 0.55 * longest + 1e-3)
    item = _job_item("reconstruct")
    assert item.state == "FINISHED" and "imported 2 camera" in item.message


def test_reconstruct_from_the_selection_cleans_up_on_failure_and_cancel(addon, real_core, scratch: Path,
                                                                       helpers, tmp_path: Path) -> None:  # fmt: skip
    _cube_scene()
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not really")
    before = helpers.scene_fingerprint()
    with pytest.raises(RuntimeError, match=r"model\.pt: not a readable checkpoint"):
        bpy.ops.ns.reconstruct(checkpoint=str(bad), source="SELECTION", out=str(tmp_path / "b"), device="cpu",
                               mode="WAIT", timeout=240)  # fmt: skip
    assert list(scratch.iterdir()) == []
    assert helpers.scene_fingerprint() == before
    runner = _runner(addon)
    r = bpy.ops.ns.reconstruct(checkpoint=real_core["args"]["checkpoint"], source="SELECTION", selection_views=3,
                               out=str(tmp_path / "c"), mode="ASYNC")  # fmt: skip
    assert r == {"FINISHED"}
    (tmp_ds,) = scratch.iterdir()
    for _ in range(3):  # prepared, mesh and point cloud written, one view rendered
        runner.poll("reconstruct")
    assert runner.is_running("reconstruct") and tmp_ds.is_dir()
    assert bpy.ops.ns.cancel_job(slot="reconstruct") == {"FINISHED"}
    assert list(scratch.iterdir()) == []


def test_reconstruct_refuses_a_missing_checkpoint(addon, addon_prefs, tmp_path: Path) -> None:
    # An interpreter is configured (the bpy 5.0 venv has no torch: without one, Reconstruct's poll
    # refuses first, saying so); the checkpoint is what is wrong here.
    addon_prefs.core_python_path = sys.executable
    with pytest.raises(RuntimeError, match=r"nope\.pt: checkpoint file is missing"):
        bpy.ops.ns.reconstruct(
            checkpoint=str(tmp_path / "nope.pt"), dataset=str(tmp_path), instance="a/b", mode="WAIT"
        )


def test_render_dataset_from_the_operator(addon, addon_prefs, tmp_path: Path) -> None:
    """The real datagen CLI, run by the operator as a child with the extension's datagen."""
    addon_prefs.log_dir = str(tmp_path / "logs")
    out = tmp_path / "ds"
    r = bpy.ops.ns.render_dataset(
        out=str(out),
        classes="chair",
        instances=1,
        views=2,
        resolution=32,
        samples=4,
        seed=3,
        mode="WAIT",
        timeout=80,
    )
    assert r == {"FINISHED"}
    item = _job_item("dataset")
    assert item.state == "FINISHED" and item.progress == 1.0
    # datagen spoke the protocol (the add-on asked for it) and the last line was parsed
    assert "NS_PROGRESS 1 1 chair/" in Path(item.log_path).read_text()
    p = _runner(addon).get("dataset").progress
    assert (p.done, p.total) == (1, 1) and p.message.startswith("chair/")
    ds = Dataset(out)
    (iid,) = ds.instance_ids()
    inst = ds.instance(iid)
    views = inst.views()
    assert len(views) == 2 and views[0].width == 32
    assert read_rgba(inst.path(views[0].rgb)).shape == (32, 32, 4)
    # and it imports back with exact cameras
    assert bpy.ops.ns.import_dataset_instance(directory=str(inst.root), images="BACKGROUND") == {
        "FINISHED"
    }
    cams = sorted((o for o in bpy.data.objects if o.type == "CAMERA"), key=lambda o: o.name)
    for cam, v in zip(cams, views, strict=True):
        np.testing.assert_allclose(
            np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-5
        )


def _cube_scene():
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.3, -0.2, 0.5))
    cube = bpy.context.active_object
    cube.scale = (2.0, 1.0, 1.0)  # 2 x 1 x 1, centred at (0.3, -0.2, 0.5)
    bpy.ops.mesh.primitive_uv_sphere_add(
        radius=0.3, location=(5, 5, 5)
    )  # not selected: not rendered
    other = bpy.context.active_object
    other.select_set(False)
    cube.select_set(True)
    bpy.context.view_layer.objects.active = cube
    return cube, other


def test_render_selection_into_a_dataset(addon, addon_prefs, helpers, tmp_path: Path) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    _cube, other = _cube_scene()
    scene = bpy.context.scene
    r = scene.render
    settings_before = (
        r.engine,
        r.resolution_x,
        r.resolution_y,
        r.filepath,
        r.film_transparent,
        scene.camera,
    )
    before = helpers.scene_fingerprint()
    out = tmp_path / "mine"
    res = bpy.ops.ns.render_selection(
        out=str(out), views=2, resolution=32, samples=4, mode="WAIT", timeout=80
    )
    assert res == {"FINISHED"}
    after = helpers.scene_fingerprint()
    after["images"].remove("Render Result")  # what any render leaves, as in Blender's UI
    assert after == before  # temporary camera/sun gone, settings back
    assert (
        r.engine,
        r.resolution_x,
        r.resolution_y,
        r.filepath,
        r.film_transparent,
        scene.camera,
    ) == settings_before
    assert not other.hide_render

    ds = Dataset(out)
    assert ds.instance_ids() == ["selection/Cube"]
    inst = ds.instance("selection/Cube")
    views = inst.views()
    assert len(views) == 2
    rgba = inst.load_rgba(0)
    assert rgba.shape == (32, 32, 4) and rgba[..., 3].max() == 255 and rgba[0, 0, 3] == 0
    # depth is exact planar depth at pixel centres: back-projected pixels lie on the box's faces
    lo, hi = np.array([-0.7, -0.7, 0.0]), np.array([1.3, 0.3, 1.0])
    for i, v in enumerate(views):
        depth = read_depth(inst.path(v.depth))
        assert (depth > 0).sum() > 50
        pts = cv.backproject(depth, v.K, v.c2w)
        dist_to_face = np.minimum(np.abs(pts - lo), np.abs(pts - hi)).min(axis=1)
        assert np.all(dist_to_face < 1e-4) and np.all((pts > lo - 1e-4) & (pts < hi + 1e-4))
        fg = depth > 0
        # the rendered silhouette agrees with the ray-cast one (same orientation, same camera);
        # only anti-aliased boundary pixels may differ
        alpha = inst.load_rgba(i)[..., 3] > 127
        iou = (fg & alpha).sum() / (fg | alpha).sum()
        assert iou > 0.9, iou
        n = inst.load_normal(i)
        np.testing.assert_allclose(np.linalg.norm(n[fg], axis=-1), 1.0, atol=1e-5)
    pc = inst.load_pointcloud()
    np.testing.assert_allclose(pc.loc, [0.3, -0.2, 0.5], atol=1e-6)
    assert pc.scale == pytest.approx(2.0)
    assert np.abs(pc.points).max() == pytest.approx(0.5, abs=1e-5)

    # importing the instance puts the mesh back where the cube is
    bpy.ops.ns.import_dataset_instance(directory=str(inst.root))
    coll = next(c for c in scene.collection.children if c.name.startswith("selection/Cube"))
    (mesh,) = [o for o in coll.all_objects if o.type == "MESH"]
    M = np.array(mesh.matrix_world)
    co = np.array([tuple(v.co) for v in mesh.data.vertices]) @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose([co.min(axis=0), co.max(axis=0)], [lo, hi], atol=1e-5)


def test_cancel_selection_render_leaves_nothing(
    addon, addon_prefs, helpers, tmp_path: Path
) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    _cube_scene()
    before = helpers.scene_fingerprint()
    out = tmp_path / "mine"
    runner = _runner(addon)
    assert bpy.ops.ns.render_selection(
        out=str(out), views=5, resolution=16, samples=1, mode="ASYNC"
    ) == {"FINISHED"}
    for _ in range(3):  # prepare, mesh files, first view
        runner.poll("selection")
    assert runner.is_running("selection")
    assert bpy.ops.ns.cancel_job(slot="selection") == {"FINISHED"}
    assert _job_item("selection").state == "CANCELLED"
    after = helpers.scene_fingerprint()
    after["images"].remove("Render Result")
    assert after == before
    assert not (out / "selection" / "Cube").exists()
    assert list((out / "selection").iterdir()) == []  # no .tmp- leftovers


def test_selection_manifest_update_takes_the_manifest_lock(
    addon, addon_prefs, tmp_path: Path
) -> None:
    """Adding the selection to a dataset whose manifest a render run is updating: the add-on waits
    for the run's manifest lock and re-reads the manifest under it, so neither record is lost.
    (Without the lock the run's write, from the copy it read before, would drop the selection's.)"""
    addon_prefs.log_dir = str(tmp_path / "logs")
    _cube_scene()
    out = tmp_path / "ds"
    assert bpy.ops.ns.render_selection(out=str(out), instance_name="first", views=1, resolution=16, samples=1,
                                       mode="WAIT", timeout=120) == {"FINISHED"}  # fmt: skip
    lock = FileLock(out / MANIFEST_LOCK)
    assert lock.acquire(
        blocking=False
    )  # a render run's read-modify-write, as datagen.manifest does it
    stale = read_json(out / MANIFEST)
    hold = 4.0

    def the_run_writes_and_releases() -> None:
        time.sleep(hold)
        stale["instances"]["chair/000000"] = {"seed": 1, "status": "failed", "error": "by the run"}
        (out / MANIFEST).write_text(json.dumps(stale))
        lock.release()

    t = threading.Thread(target=the_run_writes_and_releases, daemon=True)
    t0 = time.monotonic()
    t.start()
    try:
        assert bpy.ops.ns.render_selection(out=str(out), instance_name="second", views=1, resolution=16, samples=1,
                                           mode="WAIT", timeout=120) == {"FINISHED"}  # fmt: skip
    finally:
        t.join(hold + 5)
        lock.release()
    assert time.monotonic() - t0 >= hold  # it waited for the lock
    doc = read_json(out / MANIFEST)
    assert set(doc["instances"]) == {"selection/first", "selection/second", "chair/000000"}
    assert sorted(doc["classes"]) == ["selection"]
    rec = doc["instances"]["selection/second"]
    assert (
        rec["status"] == "complete"
        and "rgb/000000.png" in rec["sha256"]
        and "points.npz" not in rec["sha256"]
    )
    assert Dataset(out).instance_ids() == ["selection/first", "selection/second"]


def test_reconstruct_the_selection_with_the_shipped_convonet(
    addon, real_core, scratch: Path, tmp_path: Path
) -> None:
    """Issue 10: the Reconstruct panel's "Shipped model" runs the real core with the ConvONet that
    ships in models/ (no training, no checkpoint path) on the selected box, and the imported mesh
    is the box: a closed surface near the selection's faces."""
    _cube_scene()
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        model="convonet-objects", source="SELECTION", out=str(out), device="cpu", mode="WAIT",
        timeout=240,
    )  # fmt: skip
    assert r == {"FINISHED"}, r
    b = read_bundle(out)
    assert b.method == "convonet"
    (coll,) = [
        c for c in bpy.context.scene.collection.children if c.name.startswith("convonet selection")
    ]
    (mesh,) = [o for o in coll.all_objects if o.type == "MESH"]
    co = np.array([tuple(mesh.matrix_world @ p.co) for p in mesh.data.vertices])
    lo, hi = np.array([-0.7, -0.7, 0.0]), np.array([1.3, 0.3, 1.0])
    np.testing.assert_allclose(co.min(0), lo, atol=0.1)  # the box's extent, to 5 % of its length
    np.testing.assert_allclose(co.max(0), hi, atol=0.1)
    assert b.metrics["chamfer_l1"] < 0.03, b.metrics  # canonical units (the box's length is 1)
    assert list(scratch.iterdir()) == []


def test_reconstruct_reports_an_unknown_shipped_model(
    addon, real_core, helpers, tmp_path: Path
) -> None:
    before = helpers.scene_fingerprint()
    args = {k: v for k, v in real_core["args"].items() if k != "checkpoint"}
    with pytest.raises(RuntimeError, match=r"no shipped model 'nope'.*available: convonet-objects"):
        bpy.ops.ns.reconstruct(model="nope", out=str(tmp_path / "b"), **args)
    assert helpers.scene_fingerprint() == before
    assert not (tmp_path / "b").exists()


def test_surface_the_selection_with_sap(addon, real_core, scratch: Path, tmp_path: Path) -> None:
    """Issue 11: "Surface with SAP" (Reconstruct with method SAP, no checkpoint) runs the real
    core's optimisation on the selected box and imports a closed mesh where the box is; small
    grids through the Options field."""
    import bmesh

    _cube_scene()
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        method="sap", source="SELECTION", out=str(out), device="cpu", mode="WAIT", timeout=240,
        options="grids=24 steps=30 n_source=800 n_mesh_samples=800",
    )  # fmt: skip
    assert r == {"FINISHED"}, r
    b = read_bundle(out)
    assert b.method == "sap" and b.source["checkpoint"] is None
    (coll,) = [
        c for c in bpy.context.scene.collection.children if c.name.startswith("sap selection")
    ]
    (obj,) = [o for o in coll.all_objects if o.type == "MESH"]
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    assert len(bm.faces) > 0 and all(len(e.link_faces) == 2 for e in bm.edges)  # closed
    bm.free()
    co = np.array([tuple(obj.matrix_world @ p.co) for p in obj.data.vertices])
    centre = np.array([0.3, -0.2, 0.5])
    assert np.all(np.abs(co - centre) <= np.array([1.2, 0.7, 0.7]))  # around the 2 x 1 x 1 box
    # Beside the input with the input's transform: the cube's matrix, its name.
    cube = bpy.data.objects["Cube"]
    np.testing.assert_allclose(np.array(obj.matrix_world), np.array(cube.matrix_world), atol=1e-6)
    assert obj.name.startswith("Cube (")
    assert list(scratch.iterdir()) == []


def _vertex_cloud(with_normals: bool):
    """A mesh object of 1,500 loose vertices on a sphere of radius 0.4 (no faces), moved, turned
    and scaled, with a "normal" attribute when asked: a scan as Blender's PLY importer gives it."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(1500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    me = bpy.data.meshes.new("scan")
    me.from_pydata((0.4 * d).tolist(), [], [])
    if with_normals:
        me.attributes.new("normal", "FLOAT_VECTOR", "POINT").data.foreach_set("vector", d.ravel())
    obj = bpy.data.objects.new("scan", me)
    bpy.context.scene.collection.objects.link(obj)
    obj.location, obj.rotation_euler, obj.scale = (1.0, 2.0, 0.5), (0.3, 0.0, 0.7), (1.5, 1.5, 1.5)
    for o in bpy.context.selected_objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    bpy.context.view_layer.update()
    return obj


def test_surface_a_vertices_only_object_with_sap(
    addon, real_core, helpers, scratch: Path, tmp_path: Path
) -> None:
    """Issue 11: a point cloud (vertices only, here with a normal attribute; one without is
    refused for rendering below and read by core's tests) surfaced with SAP: a closed mesh on
    the sphere the points sample, with the cloud object's transform."""
    import bmesh

    scan = _vertex_cloud(with_normals=True)
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        method="sap", source="SELECTION", selection_views=0, out=str(out), device="cpu",
        mode="WAIT", timeout=240, options="grids=24 steps=60 lr=5e-3 n_source=800 n_mesh_samples=800",
    )  # fmt: skip
    assert r == {"FINISHED"}, r
    b = read_bundle(out)
    assert b.method == "sap" and b.metrics == {}  # a bare cloud has no ground truth
    assert b.views() == []
    (obj,) = [o for o in bpy.data.objects if o.name.startswith("scan (")]
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    assert len(bm.faces) > 0 and all(len(e.link_faces) == 2 for e in bm.edges)  # closed
    bm.free()
    np.testing.assert_allclose(np.array(obj.matrix_world), np.array(scan.matrix_world), atol=1e-6)
    world = np.array([tuple(obj.matrix_world @ p.co) for p in obj.data.vertices])
    radius = np.linalg.norm(world - np.array([1.0, 2.0, 0.5]), axis=1)  # 0.4 * 1.5 = 0.6
    assert abs(np.median(radius) - 0.6) < 0.06, np.median(radius)
    assert list(scratch.iterdir()) == []


def test_a_flat_vertex_cloud_is_refused_before_anything_runs(
    addon, real_core, helpers, scratch: Path, tmp_path: Path
) -> None:
    scan = _vertex_cloud(False)
    for v in scan.data.vertices:  # squash it onto the plane z = 0
        v.co.z = 0.0
    before = helpers.scene_fingerprint()
    with pytest.raises(RuntimeError, match="all lie on one plane"):
        bpy.ops.ns.reconstruct(
            method="sap", source="SELECTION", selection_views=0, out=str(tmp_path / "b"),
            device="cpu", mode="WAIT", timeout=60,
        )  # fmt: skip
    assert helpers.scene_fingerprint() == before
    assert list(scratch.iterdir()) == [] and not (tmp_path / "b").exists()


def test_rendering_a_vertices_only_selection_says_why_not(addon, helpers, tmp_path: Path) -> None:
    _vertex_cloud(False)
    before = helpers.scene_fingerprint()
    with pytest.raises(RuntimeError, match=r"point cloud \(1500 vertices, no faces\)"):
        bpy.ops.ns.render_selection(out=str(tmp_path / "ds"), views=2, mode="WAIT")
    assert helpers.scene_fingerprint() == before
    assert not (tmp_path / "ds").exists()


def test_sap_needs_no_checkpoint_but_other_methods_do(addon, real_core, tmp_path: Path) -> None:
    args = {k: v for k, v in real_core["args"].items() if k != "checkpoint"}
    with pytest.raises(RuntimeError, match="checkpoint file is missing"):
        bpy.ops.ns.reconstruct(method="onet", out=str(tmp_path / "b"), **args)
