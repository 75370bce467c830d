"""The demo's last step: bundles -> fresh scene -> .blend + overview PNG (meshes and frusta),
in-process and through the documented command line."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]


def _two_bundles(helpers, tmp_path: Path) -> list[Path]:
    rng = np.random.default_rng(11)
    a = helpers.make_bundle(tmp_path / "a", helpers.random_views(rng, 4, 40, 30), method="onet")
    b = helpers.make_bundle(tmp_path / "b", helpers.random_views(rng, 3, 40, 30), method="sap")
    return [a, b]


def _picture_checks(png: Path, size: tuple[int, int]) -> None:
    from PIL import Image

    im = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert im.shape == (size[1], size[0], 3)
    bg = np.median(im.reshape(-1, 3), axis=0)
    assert (np.abs(im - bg).sum(axis=-1) > 30).mean() > 0.02, "the picture shows nothing but background"
    r, g, b = im[..., 0], im[..., 1], im[..., 2]
    assert ((r > 100) & (r > g + 25) & (g > b + 25)).sum() > 10, "no orange frustum pixels"  # FRUSTUM_COLOR
    grey = (r > 100) & (np.abs(r - g) < 15) & (np.abs(g - b) < 20)
    assert grey.sum() > 10, "no grey mesh pixels"  # MESH_COLOR


def test_export_scene_in_process(addon, helpers, tmp_path: Path) -> None:
    scene_export = importlib.import_module(f"{addon.__name__}.scene_export")
    bundles = _two_bundles(helpers, tmp_path)
    info = scene_export.export_scene(
        bundles, blend_path=tmp_path / "out" / "scene.blend", png_path=tmp_path / "out" / "scene.png", resolution=(160, 120)
    )
    assert info["cameras"] == 7 and info["meshes"] == 2
    _picture_checks(tmp_path / "out" / "scene.png", (160, 120))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out" / "scene.blend"))
    cams = [o for o in bpy.data.objects if o.type == "CAMERA"]
    assert len(cams) == 7 + 1  # the views and the overview camera
    assert bpy.context.scene.camera.name == "ns overview camera"
    # the .blend keeps the views' resolution, so looking through an imported camera is exact
    assert (bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y) == (40, 30)
    assert {c.name for c in bpy.context.scene.collection.children} >= {"onet chair/000000", "sap chair/000000"}


@pytest.mark.parametrize("how", ["tree", "zip"])
def test_export_scene_command_line(helpers, extension_zip: Path, tmp_path: Path, how: str) -> None:
    """The documented command: ``python blender_addon/cli.py [--zip ZIP] export-scene ...``."""
    bundles = _two_bundles(helpers, tmp_path)
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "blender_addon" / "cli.py")]
    if how == "zip":
        cmd += ["--zip", str(extension_zip)]
    cmd += ["export-scene", *map(str, bundles), "--blend", str(out / "s.blend"), "--png", str(out / "s.png"), "--resolution", "160x120"]
    env = dict(os.environ)
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "user")  # never the real user's config
    env.pop("PYTHONPATH", None)  # the command must work on its own
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=80, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    summary = json.loads(r.stdout[r.stdout.index("{\n") : r.stdout.rindex("}") + 1])
    assert summary["cameras"] == 7 and Path(summary["blend"]).is_file()
    _picture_checks(out / "s.png", (160, 120))


def test_export_scene_operator(addon, helpers, tmp_path: Path) -> None:
    bundles = _two_bundles(helpers, tmp_path)
    png = tmp_path / "op.png"
    r = bpy.ops.ns.export_scene(bundles=";".join(map(str, bundles)), png_path=str(png), width=160, height=120)
    assert r == {"FINISHED"}
    _picture_checks(png, (160, 120))
    assert len([o for o in bpy.data.objects if o.type == "CAMERA"]) == 8
    with pytest.raises(RuntimeError, match=r"nope.*bundle\.json: file is missing"):
        bpy.ops.ns.export_scene(bundles=str(tmp_path / "nope"), png_path=str(png))
