"""Background work through the operators: start, poll and cancel a job (the process group is
gone afterwards), reconstruct-then-import with a stand-in for ``python -m core``, a real
``python -m datagen render`` of a tiny dataset, and rendering the selection into a dataset."""

from __future__ import annotations

import importlib
import json
import os
import stat
import sys
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from datagen import conventions as cv  # noqa: E402
from datagen.dataset import Dataset, read_depth, read_rgba  # noqa: E402

FAKE_CORE = r'''
import json, os, subprocess, sys, time
from pathlib import Path
args = sys.argv[1:]
state = Path(os.environ["FAKE_CORE_STATE"])
state.mkdir(parents=True, exist_ok=True)
(state / "argv.json").write_text(json.dumps({"argv": args, "pythonpath": os.environ.get("PYTHONPATH", ""),
                                             "protocol": os.environ.get("NS_PROGRESS_PROTOCOL")}))
mode = os.environ["FAKE_CORE_MODE"]
opt = {args[i]: args[i + 1] for i in range(3, len(args) - 1) if args[i].startswith("--") and not args[i + 1].startswith("--")}
if mode == "sleep":
    g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    (state / "pids").write_text(f"{os.getpid()} {g.pid}")
    print("NS_PROGRESS 1 4 loading checkpoint", flush=True)
    time.sleep(120)
elif mode == "fail":
    print("error: " + opt["--checkpoint"] + ": not a checkpoint of this project", file=sys.stderr, flush=True)
    sys.exit(1)
else:  # write a bundle like core would, with the datagen the add-on put on PYTHONPATH
    import numpy as np
    from datagen import conventions as cv
    from datagen.bundle import bundle_json, write_bundle_json
    from datagen.dataset import View, write_cameras
    out = Path(opt["--out"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "mesh.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    K = cv.K_from_fov(40, 32, 32)
    views = [View(K=K, c2w=cv.look_at(np.array([2.0, -1, 1]) * s, np.zeros(3)), width=32, height=32) for s in (1, 1.5)]
    write_cameras(out / "cameras.json", views)
    for i in range(3):
        print(f"NS_PROGRESS {i + 1} 3 extracting", flush=True)
    write_bundle_json(out, bundle_json(method="onet", files={"mesh": "mesh.ply", "cameras": "cameras.json"},
        source={"dataset": opt["--dataset"], "instance": opt["--instance"]}, config={}, metrics={}, versions={}, seed=0))
'''


@pytest.fixture
def fake_core(addon_prefs, tmp_path: Path, monkeypatch):
    """A 'Python for core' that runs FAKE_CORE whatever module it is asked for."""
    script = tmp_path / "fake_core.py"
    script.write_text(FAKE_CORE)
    exe = tmp_path / "fake-python"
    exe.write_text(f'#!/bin/sh\nexec "{sys.executable}" "{script}" "$@"\n')
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)
    addon_prefs.core_python_path = str(exe)
    addon_prefs.log_dir = str(tmp_path / "logs")
    state = tmp_path / "state"
    monkeypatch.setenv("FAKE_CORE_STATE", str(state))
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"not really")
    (tmp_path / "ds").mkdir()
    return {"state": state, "ckpt": ckpt, "dataset": tmp_path / "ds", "set_mode": lambda m: monkeypatch.setenv("FAKE_CORE_MODE", m)}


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


def test_start_poll_cancel_through_operators(addon, fake_core, tmp_path: Path) -> None:
    fake_core["set_mode"]("sleep")
    runner = _runner(addon)
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        checkpoint=str(fake_core["ckpt"]), dataset=str(fake_core["dataset"]), instance="chair/000000",
        out=str(out), mode="ASYNC",
    )  # fmt: skip
    assert r == {"FINISHED"}
    assert runner.is_running("reconstruct")
    deadline = time.monotonic() + 30
    pids = fake_core["state"] / "pids"
    while not (pids.exists() and _job_item("reconstruct").progress > 0):
        assert time.monotonic() < deadline, "no progress from the child"
        bpy.ops.ns.poll_jobs()  # what the timer does when Blender has an event loop
        time.sleep(0.05)
    item = _job_item("reconstruct")
    assert item.state == "RUNNING" and item.known_total
    assert item.progress == pytest.approx(0.25) and "loading checkpoint" in item.message
    child, grandchild = (int(x) for x in pids.read_text().split())
    assert _alive(child) and _alive(grandchild)

    called = json.loads((fake_core["state"] / "argv.json").read_text())
    assert called["argv"][:8] == ["-m", "core", "reconstruct", "--checkpoint", str(fake_core["ckpt"]), "--dataset", str(fake_core["dataset"]), "--instance"]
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


def test_reconstruct_then_import_the_bundle(addon, fake_core, tmp_path: Path) -> None:
    fake_core["set_mode"]("bundle")
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        checkpoint=str(fake_core["ckpt"]), dataset=str(fake_core["dataset"]), instance="chair/000003",
        out=str(out), method="onet", mode="WAIT", timeout=60,
    )  # fmt: skip
    assert r == {"FINISHED"}
    argv = json.loads((fake_core["state"] / "argv.json").read_text())["argv"]
    assert argv[argv.index("--method") + 1] == "onet"
    (coll,) = bpy.context.scene.collection.children
    assert coll.name.startswith("onet chair/000003")
    cams = [o for o in coll.all_objects if o.type == "CAMERA"]
    assert len(cams) == 2 and len([o for o in coll.all_objects if o.type == "MESH"]) == 1
    assert _job_item("reconstruct").state == "FINISHED" and "imported 2 camera" in _job_item("reconstruct").message


def test_failed_reconstruct_reports_the_childs_error(addon, fake_core, helpers, tmp_path: Path) -> None:
    fake_core["set_mode"]("fail")
    before = helpers.scene_fingerprint()
    with pytest.raises(RuntimeError, match=r"model\.pt: not a checkpoint of this project"):
        bpy.ops.ns.reconstruct(
            checkpoint=str(fake_core["ckpt"]), dataset=str(fake_core["dataset"]), instance="chair/000000",
            out=str(tmp_path / "b"), mode="WAIT", timeout=60,
        )  # fmt: skip
    assert helpers.scene_fingerprint() == before


def test_reconstruct_from_the_selection(addon, fake_core, tmp_path: Path) -> None:
    """Input 'selection': the selected objects become a temporary dataset instance (point cloud,
    no views) that core reconstructs from; the bundle is imported."""
    fake_core["set_mode"]("bundle")
    _cube_scene()
    out = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(checkpoint=str(fake_core["ckpt"]), source="SELECTION", out=str(out), mode="WAIT", timeout=60)
    assert r == {"FINISHED"}
    argv = json.loads((fake_core["state"] / "argv.json").read_text())["argv"]
    ds_root = Path(argv[argv.index("--dataset") + 1])
    assert argv[argv.index("--instance") + 1] == "selection/input"
    inst = Dataset(ds_root).instance("selection/input")
    pc = inst.load_pointcloud()
    np.testing.assert_allclose(pc.loc, [0.3, -0.2, 0.5], atol=1e-6)
    assert inst.views() == []
    assert any(c.name.startswith("onet selection/input") for c in bpy.context.scene.collection.children)


def test_reconstruct_refuses_a_missing_checkpoint(addon, addon_prefs, tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match=r"nope\.pt: checkpoint file is missing"):
        bpy.ops.ns.reconstruct(checkpoint=str(tmp_path / "nope.pt"), dataset=str(tmp_path), instance="a/b", mode="WAIT")


def _datagen_cli_available() -> bool:
    root = Path(__file__).resolve().parents[2]
    return (root / "datagen" / "cli.py").is_file()


@pytest.mark.skipif(not _datagen_cli_available(), reason="python -m datagen render is not in the repo yet")
def test_render_dataset_from_the_operator(addon, addon_prefs, tmp_path: Path) -> None:
    """The real datagen CLI, run by the operator as a child with the extension's datagen."""
    addon_prefs.log_dir = str(tmp_path / "logs")
    out = tmp_path / "ds"
    r = bpy.ops.ns.render_dataset(
        out=str(out), classes="chair", instances=1, views=2, resolution=32, samples=4, seed=3, mode="WAIT", timeout=80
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
    assert bpy.ops.ns.import_dataset_instance(directory=str(inst.root), images="BACKGROUND") == {"FINISHED"}
    cams = sorted((o for o in bpy.data.objects if o.type == "CAMERA"), key=lambda o: o.name)
    for cam, v in zip(cams, views, strict=True):
        np.testing.assert_allclose(np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-5)


def _cube_scene():
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.3, -0.2, 0.5))
    cube = bpy.context.active_object
    cube.scale = (2.0, 1.0, 1.0)  # 2 x 1 x 1, centred at (0.3, -0.2, 0.5)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.3, location=(5, 5, 5))  # not selected: not rendered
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
    settings_before = (r.engine, r.resolution_x, r.resolution_y, r.filepath, r.film_transparent, scene.camera)
    before = helpers.scene_fingerprint()
    out = tmp_path / "mine"
    res = bpy.ops.ns.render_selection(out=str(out), views=2, resolution=32, samples=4, mode="WAIT", timeout=80)
    assert res == {"FINISHED"}
    after = helpers.scene_fingerprint()
    after["images"].remove("Render Result")  # what any render leaves, as in Blender's UI
    assert after == before  # temporary camera/sun gone, settings back
    assert (r.engine, r.resolution_x, r.resolution_y, r.filepath, r.film_transparent, scene.camera) == settings_before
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


def test_cancel_selection_render_leaves_nothing(addon, addon_prefs, helpers, tmp_path: Path) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    _cube_scene()
    before = helpers.scene_fingerprint()
    out = tmp_path / "mine"
    runner = _runner(addon)
    assert bpy.ops.ns.render_selection(out=str(out), views=5, resolution=16, samples=1, mode="ASYNC") == {"FINISHED"}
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
