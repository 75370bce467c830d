"""The add-on runs in Blender's own Python, which has numpy but not trimesh, OpenEXR, Pillow,
manifold3d, libigl, tqdm (nor scipy or torch). The other add-on tests run inside the bpy module
with the venv, where those are installed, so they would not notice an import of one of them.

Here a fresh interpreter blocks them (a meta-path finder that raises ImportError for each) before
bpy is imported, installs the built extension, and drives what the add-on does: enable it, render
the selection into a dataset (PNG/EXR/PLY/npz writers, surface sampler, manifest lock), import
that instance with its images, a bundle and a NeRF export, and render the scene
picture. Each step must succeed, and the datagen modules it took (encode, writers, surface, ...)
must be the extension's own copies."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import bpy  # noqa: F401 - the Blender-side suite always has bpy: without it, it must fail
import numpy as np

BLOCKED = ("trimesh", "OpenEXR", "Imath", "PIL", "manifold3d", "igl", "tqdm", "scipy", "skimage", "torch", "core",
           "embreex", "xatlas", "yaml")  # fmt: skip

SCRIPT = r"""
import importlib.abc, json, sys
BLOCKED = set(json.loads(sys.argv[1]))
tried = []

class NotInBlendersPython(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            tried.append(name)
            raise ImportError(f"{name} is not in Blender's bundled Python (blocked by the test)")
        return None

sys.meta_path.insert(0, NotInBlendersPython())
already = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
assert not already, already

import bpy  # noqa: I001 - bpy first: it puts Blender's own modules (addon_utils) on the path
import addon_utils

args = json.loads(sys.argv[2])
MODULE = "bl_ext.user_default.neural_scenes"
bpy.ops.wm.read_factory_settings(use_empty=True)
assert bpy.ops.extensions.package_install_files(filepath=args["zip"], repo="user_default", enable_on_install=True) == {"FINISHED"}
report = {}
try:
    bpy.ops.wm.read_homefile(use_empty=True)
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.log_dir = args["logs"]
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.3, -0.2, 0.5))
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.4, location=(0.9, -0.2, 0.6))
    for o in bpy.context.scene.objects:
        o.select_set(True)
    r = bpy.ops.ns.render_selection(out=args["out"], instance_name="pair", views=2, resolution=24, samples=2,
                                    mode="WAIT", timeout=120)
    report["render_selection"] = sorted(r)
    inst = args["out"] + "/selection/pair"
    report["import_instance"] = sorted(bpy.ops.ns.import_dataset_instance(directory=inst, images="BACKGROUND"))
    report["import_bundle"] = sorted(bpy.ops.ns.import_bundle(filepath=args["bundle"], images="PLANE"))
    report["import_nerf"] = sorted(bpy.ops.ns.import_nerf(filepath=args["nerf"], images="BACKGROUND"))
    report["cameras"] = len([o for o in bpy.data.objects if o.type == "CAMERA"])
    report["export_scene"] = sorted(bpy.ops.ns.export_scene(bundles=args["bundle"], png_path=args["png"],
                                                            width=64, height=48))
    report["datagen"] = sorted(m.removeprefix(MODULE + ".") for m in sys.modules if m.startswith(MODULE + ".datagen"))
finally:
    addon_utils.disable(MODULE, default_set=True)
report["tried"] = sorted(set(tried))
print("REPORT " + json.dumps(report))
"""


def test_the_addon_needs_nothing_blenders_python_lacks(
    extension_zip: Path, helpers, tmp_path: Path
) -> None:
    from datagen import conventions as cv
    from datagen import dataset as ds
    from datagen.exporters import export
    from datagen.writers import InstanceWriter, new_instance

    # Inputs made here, with the venv's libraries: a bundle and a NeRF export of a tiny dataset.
    bundle = helpers.make_bundle(tmp_path / "bundle", helpers.random_views(np.random.default_rng(0), 2, 20, 16, rgb=True),
                                 images=True)  # fmt: skip
    src = tmp_path / "src"
    manifest = ds.new_manifest(
        seed=0, settings={}, classes=["ball"], generator_version="t", blender_version=None
    )
    with new_instance(src / "ball" / "000000") as w:
        w.write_params({})
        w.write_mesh(np.eye(3), [[0, 1, 2]])
        w.write_pointcloud(
            ds.PointCloud(np.zeros((3, 3)), np.tile([0, 0, 1.0], (3, 1)), [0, 0, 0], 1.0)
        )
        for i in range(3):
            v = InstanceWriter.view(i, cv.K_from_fov(40, 16, 16), cv.look_at([2.0, 0.5 * i - 0.5, 1.0], [0, 0, 0]),
                                    16, 16, 1.5, 3.0, depth=False, normal=False)  # fmt: skip
            w.write_view(v, rgba=np.full((16, 16, 4), 200, np.uint8))
        manifest["instances"]["ball/000000"] = w.finish(seed=0)
    ds.atomic_write_json(src / ds.MANIFEST, manifest)
    nerf = export(src, "nerf", tmp_path / "nerf") / "ball" / "000000" / "transforms_train.json"

    home = tmp_path / "home"
    env = {
        **os.environ,
        "HOME": str(home),
        "BLENDER_USER_RESOURCES": str(home / "blender"),
        "PYTHONNOUSERSITE": "1",
    }
    env.pop("PYTHONPATH", None)  # only what the extension ships, never the checkout
    args = {"zip": str(extension_zip), "out": str(tmp_path / "out"), "logs": str(tmp_path / "logs"),
            "bundle": str(bundle), "nerf": str(nerf), "png": str(tmp_path / "scene.png")}  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(BLOCKED), json.dumps(args)],
                          capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)  # fmt: skip
    lines = [line for line in proc.stdout.splitlines() if line.startswith("REPORT ")]
    assert proc.returncode == 0 and lines, (proc.stdout[-3000:], proc.stderr[-3000:])
    report = json.loads(lines[-1].removeprefix("REPORT "))
    for step in (
        "render_selection",
        "import_instance",
        "import_bundle",
        "import_nerf",
        "export_scene",
    ):
        assert report[step] == ["FINISHED"], (step, report)
    assert report["cameras"] >= 2 + 2 + 1  # selection views, bundle views, NeRF train frames
    # The real code paths ran, from the extension's own datagen copy.
    for module in ("conventions", "dataset", "encode", "writers", "surface", "manifest", "bundle"):
        assert f"datagen.{module}" in report["datagen"], report["datagen"]
    # Something asked for a blocked module and carried on without it? Only optional probes may.
    assert report["tried"] == [], report["tried"]
    # What it wrote is the dataset format.
    inst = ds.Dataset(tmp_path / "out").instance("selection/pair")
    assert (
        len(inst.views()) == 2 and inst.load_depth(1).shape == (24, 24) and not inst.has(ds.POINTS)
    )
    assert (tmp_path / "scene.png").is_file()
