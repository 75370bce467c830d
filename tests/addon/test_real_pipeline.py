"""End to end with the real CLIs, driven from the add-on: ``python -m datagen render`` (operator)
-> ``python -m core train`` (a 2-iteration ONet, plain subprocess) -> ``python -m core
reconstruct`` (operator) -> the bundle imported, its cameras exact and its images found in the
source instance. core runs in an interpreter with torch: the test interpreter itself (the main
venv) or, under bpy 5.0 (whose venv has no torch), the one named by ``NS_TORCH_PYTHON``, which
scripts/test.sh sets to the main venv, as a user points the add-on's "core Python" preference at
a torch environment."""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from datagen import conventions as cv
from datagen.bundle import read_bundle
from datagen.dataset import Dataset

ROOT = Path(__file__).resolve().parents[2]


def test_render_train_reconstruct_import(addon, addon_prefs, helpers, tmp_path: Path) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    addon_prefs.project_root = str(ROOT)  # core is not in the extension: the checkout provides it
    addon_prefs.core_python_path = helpers.torch_python()
    ds_dir = tmp_path / "ds"
    assert bpy.ops.ns.render_dataset(
        out=str(ds_dir),
        classes="chair",
        instances=1,
        views=2,
        resolution=32,
        samples=1,
        mode="WAIT",
        timeout=80,
    ) == {"FINISHED"}
    (iid,) = Dataset(ds_dir).instance_ids()

    run = tmp_path / "run"
    helpers.train_tiny_onet(ds_dir, run, timeout=300)

    bundle = tmp_path / "bundle"
    # core's metrics of a 2-iteration model's mesh (a box around the chair) take tens of seconds
    # on two busy cores: nearest-neighbour queries far from the surface.
    r = bpy.ops.ns.reconstruct(
        checkpoint=str(run / "checkpoint.pt"), dataset=str(ds_dir), instance=iid, out=str(bundle),
        method="onet", device="cpu", images="BACKGROUND", mode="WAIT", timeout=300,
    )  # fmt: skip
    assert r == {"FINISHED"}
    b = read_bundle(bundle)
    (coll,) = [c for c in bpy.context.scene.collection.children if c.name.startswith(f"onet {iid}")]
    cams = sorted((o for o in coll.all_objects if o.type == "CAMERA"), key=lambda o: o.name)
    views = b.views()
    assert len(cams) == len(views) == 2
    inst = Dataset(ds_dir).instance(iid)
    for cam, v, src in zip(cams, views, inst.views(), strict=True):
        np.testing.assert_allclose(
            np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-5
        )
        # core's bundle lists no image paths; the add-on found the source instance's
        assert (
            Path(cam.data.background_images[0].image.filepath).resolve()
            == inst.path(src.rgb).resolve()
        )
    log = Path(
        next(
            it for it in bpy.context.window_manager.neural_scenes_jobs if it.slot == "reconstruct"
        ).log_path
    )
    assert "NS_PROGRESS 1 1 reconstructed" in log.read_text()
