"""End to end with the real CLIs, driven from the add-on: ``python -m datagen render`` (operator)
-> ``python -m core train`` (a 2-iteration ONet, plain subprocess) -> ``python -m core
reconstruct`` (operator) -> the bundle imported, its cameras exact and its images found in the
source instance. core runs in an interpreter with torch: the test interpreter itself (the main
venv) or, under bpy 5.0 (whose venv has no torch), the one named by ``NS_TORCH_PYTHON``, which
scripts/test.sh sets to the main venv, as a user points the add-on's "core Python" preference at
a torch environment."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from datagen import conventions as cv  # noqa: E402
from datagen.bundle import read_bundle  # noqa: E402
from datagen.dataset import Dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def torch_python() -> str:
    if importlib.util.find_spec("torch") is not None:
        return sys.executable
    named = os.environ.get("NS_TORCH_PYTHON")
    if not named:
        pytest.fail("no torch here: set NS_TORCH_PYTHON to a Python with torch (scripts/test.sh does)")
    return named

TINY_ONET = [
    "--c-dim", "16", "--encoder-hidden", "16", "--decoder-hidden", "16", "--n-points", "256",
    "--n-inputs", "128", "--batch-size", "1", "--resolution0", "8", "--upsampling-steps", "1",
]  # fmt: skip


def test_render_train_reconstruct_import(addon, addon_prefs, tmp_path: Path) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    addon_prefs.project_root = str(ROOT)  # core is not in the extension: the checkout provides it
    core_py = torch_python()
    addon_prefs.core_python_path = core_py
    ds_dir = tmp_path / "ds"
    assert bpy.ops.ns.render_dataset(
        out=str(ds_dir), classes="chair", instances=1, views=2, resolution=32, samples=1, mode="WAIT", timeout=80
    ) == {"FINISHED"}
    (iid,) = Dataset(ds_dir).instance_ids()

    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    train = subprocess.run(
        [core_py, "-m", "core", "train", "onet", "--dataset", str(ds_dir), "--out", str(run),
         "--iterations", "2", "--validate-every", "2", "--checkpoint-every", "2", "--val-points", "500",
         "--no-progress-bar", *TINY_ONET],
        capture_output=True, text=True, timeout=80, env=env,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-2000:]

    bundle = tmp_path / "bundle"
    r = bpy.ops.ns.reconstruct(
        checkpoint=str(run / "checkpoint.pt"), dataset=str(ds_dir), instance=iid, out=str(bundle),
        method="onet", device="cpu", images="BACKGROUND", mode="WAIT", timeout=80,
    )  # fmt: skip
    assert r == {"FINISHED"}
    b = read_bundle(bundle)
    (coll,) = [c for c in bpy.context.scene.collection.children if c.name.startswith(f"onet {iid}")]
    cams = sorted((o for o in coll.all_objects if o.type == "CAMERA"), key=lambda o: o.name)
    views = b.views()
    assert len(cams) == len(views) == 2
    inst = Dataset(ds_dir).instance(iid)
    for cam, v, src in zip(cams, views, inst.views(), strict=True):
        np.testing.assert_allclose(np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-5)
        # core's bundle lists no image paths; the add-on found the source instance's
        assert Path(cam.data.background_images[0].image.filepath).resolve() == inst.path(src.rgb).resolve()
    log = Path(next(it for it in bpy.context.window_manager.neural_scenes_jobs if it.slot == "reconstruct").log_path)
    assert "NS_PROGRESS 1 1 reconstructed" in log.read_text()
