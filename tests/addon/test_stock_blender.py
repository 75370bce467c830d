"""The extension in a stock Blender: a venv holding nothing but ``bpy`` (and what its wheel brings:
Blender's numpy pin, requests, zstandard, Cython), with no trimesh, manifold3d, libigl, OpenEXR,
scipy, Pillow, tqdm or torch, and no interpreter configured in the add-on's preferences.

In that venv, as a new user would: install the Linux zip with
``bpy.ops.extensions.package_install_files``, see which buttons can run (Render Dataset can,
Reconstruct cannot and says why: no torch), press the panel's Render Dataset button (its
operator with the properties the panel gives it, asynchronously, polled like the UI timer) and
wait. The dataset it renders is then read and checked here, in the main venv, with the project's
reader: manifest, hashes, images, depth back-projecting onto the watertight mesh, occupancy; and
its files are the same bytes as the main venv's own render of the same seed. Finally the
extension is uninstalled and its wheels must be gone from Blender's extension site-packages.

The bare venv matches this session's bpy (4.5 here, 5.0 in the bpy 5.0 run of scripts/test.sh);
it is made once under build/ (git-ignored) from pip's cache and reused while its bpy matches.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
#: What a stock Blender's Python does not have (import names).
ABSENT = ("trimesh", "manifold3d", "igl", "OpenEXR", "scipy", "PIL", "tqdm", "embreex", "torch",
          "skimage", "datagen", "core")  # fmt: skip
#: What the extension's wheels bring (names in the site-packages folder).
WHEEL_MODULES = ("trimesh", "manifold3d", "igl", "OpenEXR", "scipy")

RENDER = {"classes": "chair,mug", "instances": 1, "views": 2, "resolution": 32, "samples": 2,
          "seed": 3}  # fmt: skip


@pytest.fixture(scope="session")
def bare_python() -> Path:
    """A venv with only ``bpy`` of this session's version (made once, from pip's cache)."""
    version = importlib.metadata.version("bpy")
    venv = ROOT / "build" / f"venv-bare-bpy-{version}"
    python = venv / "bin" / "python"
    stamp = venv / ".ns-bare-bpy"
    if not (stamp.is_file() and stamp.read_text() == version and python.is_file()):
        subprocess.run(["rm", "-rf", str(venv)], check=True)
        base = getattr(sys, "_base_executable", sys.executable)
        subprocess.run([base, "-m", "venv", str(venv)], check=True)
        r = subprocess.run(
            [str(python), "-m", "pip", "install", "--quiet", f"bpy=={version}"],
            capture_output=True,
            text=True,
        )
        assert r.returncode == 0, r.stderr[-3000:]
        stamp.write_text(version)
    return python


SCRIPT = r"""
import importlib, importlib.util, json, sys, time
from pathlib import Path

ABSENT, args = json.loads(sys.argv[1]), json.loads(sys.argv[2])
report = {"python": sys.executable, "had": [m for m in ABSENT if importlib.util.find_spec(m)]}

import bpy  # noqa: I001 - bpy first: it puts Blender's own modules (addon_utils) on the path
import addon_utils

MODULE = "bl_ext.user_default.neural_scenes"


class Layout:
    # Records the panel's buttons: operator idname, the properties the panel sets, enabled.
    def __init__(self, buttons, parent=None):
        self.buttons, self.parent, self.enabled, self.use_property_split = buttons, parent, True, False

    def _child(self, *a, **k):
        return Layout(self.buttons, self)

    column = row = box = grid_flow = _child

    def is_enabled(self):
        return self.enabled and (self.parent is None or self.parent.is_enabled())

    def operator(self, idname, **kw):
        props = {}
        self.buttons.append((idname, props, self))

        class Props:
            def __setattr__(self, key, value):
                props[key] = value

        return Props()

    def prop(self, *a, **k): pass
    def label(self, *a, **k): pass
    def separator(self, *a, **k): pass
    def progress(self, *a, **k): pass


def draw(panel_name):
    buttons = []
    panel = type("P", (), {"layout": Layout(buttons)})()
    getattr(bpy.types, panel_name).draw(panel, bpy.context)
    return [(idname, props, layout.is_enabled()) for idname, props, layout in buttons]


bpy.ops.wm.read_factory_settings(use_empty=True)
report["install"] = sorted(bpy.ops.extensions.package_install_files(
    filepath=args["zip"], repo="user_default", enable_on_install=True))
try:
    prefs_mod = importlib.import_module(MODULE + ".blender_addon.preferences")
    runner = importlib.import_module(MODULE + ".blender_addon.runner")
    site = prefs_mod.extension_site_packages()
    report["site"] = str(site)
    report["site_has"] = sorted(p.name for p in site.iterdir())
    prefs = bpy.context.preferences.addons[MODULE].preferences
    report["configured"] = {k: getattr(prefs, k) for k in ("python_path", "core_python_path", "project_root")}
    prefs.log_dir = args["logs"]
    bpy.ops.wm.read_homefile(use_empty=True)
    # First run, nothing set up: which buttons can work, and the reasons of those that cannot.
    report["poll"] = {n: getattr(bpy.ops.ns, n).poll() for n in
                      ("render_dataset", "render_selection", "reconstruct", "setup_reconstruction", "import_bundle")}
    report["core_blocker"] = prefs_mod.core_blocker(prefs)
    report["render_blocker"] = prefs_mod.render_blocker(prefs)
    ops = importlib.import_module(MODULE + ".blender_addon.operators")
    report["empty_button"] = [(i, e) for i, _, e in draw("NS_PT_dataset") if i == "ns.render_dataset"]
    report["empty_tooltip"] = ops.NS_OT_render_dataset.description(bpy.context, ops.Prefixed(bpy.context.scene.neural_scenes, "ds_"))
    s = bpy.context.scene.neural_scenes
    s.ds_out = args["out"]
    for k, v in args["render"].items():
        setattr(s, "ds_" + k, v)
    (button,) = [b for b in draw("NS_PT_dataset") if b[0] == "ns.render_dataset"]
    report["button"] = {"enabled": button[2], "props": button[1]}
    report["started"] = sorted(bpy.ops.ns.render_dataset(**button[1]))
    t0 = time.monotonic()
    while runner.is_running("dataset") and time.monotonic() - t0 < 600:
        bpy.ops.ns.poll_jobs()  # what the UI timer does
        time.sleep(0.25)
    (item,) = [it for it in bpy.context.window_manager.neural_scenes_jobs if it.slot == "dataset"]
    report["job"] = {"state": item.state, "message": item.message, "log": item.log_path}
    report["site_after_render"] = sorted(p.name for p in site.iterdir())
finally:
    addon_utils.disable(MODULE, default_set=True)
repo = next(r for r in bpy.context.preferences.extensions.repos if r.module == "user_default")
report["uninstall"] = sorted(bpy.ops.extensions.package_uninstall(repo_directory=repo.directory, pkg_id="neural_scenes"))
report["site_after"] = sorted(p.name for p in Path(report["site"]).iterdir()) if Path(report["site"]).is_dir() else []
report["extension_dir_after"] = (Path(repo.directory) / "neural_scenes").exists()
print("REPORT " + json.dumps(report))
"""


def _check_dataset(root: Path) -> dict[str, dict[str, str]]:
    """The project's reader and checks on a rendered dataset; returns each instance's hashes."""
    import igl

    from datagen import conventions as cv
    from datagen import dataset as ds

    d = ds.Dataset(root)
    ids = d.instance_ids()
    assert ids == ["chair/000000", "mug/000000"], ids
    hashes = {}
    for inst in d.instances():
        rec = inst.record
        assert rec["status"] == "complete" and rec["views"] == RENDER["views"]
        on_disk = {p.relative_to(inst.root).as_posix() for p in inst.root.rglob("*") if p.is_file()}
        assert set(rec["sha256"]) == on_disk
        for f, digest in rec["sha256"].items():
            assert ds.sha256_file(inst.root / f) == digest, f
        mesh = inst.load_mesh()
        assert mesh.is_watertight and np.abs(mesh.bounds).max() <= 0.5 + 1e-6
        pts = inst.load_points()
        assert 0 < pts.occupancies.mean() < 1  # inside and outside samples
        assert inst.load_pointcloud().points.shape[1] == 3
        for i, v in enumerate(inst.views()):
            assert inst.load_rgba(i).shape == (32, 32, 4)
            depth, normal = inst.load_depth(i), inst.load_normal(i)
            fg = depth > 0
            assert fg.sum() > 20
            # the depth is the mesh's: back-projected pixels lie on its surface
            d2, _, _ = igl.point_mesh_squared_distance(
                np.ascontiguousarray(cv.backproject(depth, v.K, v.c2w), np.float64),
                np.asarray(mesh.vertices, np.float64),
                np.asarray(mesh.faces, np.int64),
            )
            assert np.median(np.sqrt(d2)) < 1e-4, np.median(np.sqrt(d2))
            np.testing.assert_allclose(np.linalg.norm(normal[fg], axis=-1), 1.0, atol=1e-4)
        hashes[inst.id] = {f: h for f, h in rec["sha256"].items() if not f.endswith(".json")}
    return hashes


def test_a_stock_blender_renders_a_dataset_from_the_panel(
    bare_python: Path, extension_zip: Path, tmp_path: Path
) -> None:
    home = tmp_path / "home"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "NS_"))}
    env.update(HOME=str(home), BLENDER_USER_RESOURCES=str(home / "blender"), PYTHONNOUSERSITE="1")
    args = {"zip": str(extension_zip), "out": str(tmp_path / "ds"), "logs": str(tmp_path / "logs"),
            "render": RENDER}  # fmt: skip
    proc = subprocess.run([str(bare_python), "-c", SCRIPT, json.dumps(ABSENT), json.dumps(args)],
                          capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path)  # fmt: skip
    lines = [line for line in proc.stdout.splitlines() if line.startswith("REPORT ")]
    assert proc.returncode == 0 and lines, (proc.stdout[-3000:], proc.stderr[-3000:])
    report = json.loads(lines[-1].removeprefix("REPORT "))
    log = Path(report["job"]["log"])
    assert report["had"] == [], report["had"]  # a stock Blender: none of them before the install
    assert report["install"] == ["FINISHED"]
    for m in WHEEL_MODULES:  # the extension's wheels, installed by Blender
        assert m in report["site_has"] or any(n.startswith(m + ".") for n in report["site_has"]), m
    assert report["configured"] == {"python_path": "", "core_python_path": "", "project_root": ""}
    # First run: what works is enabled, what cannot work yet says why.
    assert report["poll"] == {"render_dataset": True, "render_selection": False, "reconstruct": False,
                              "setup_reconstruction": True, "import_bundle": True}  # fmt: skip
    assert report["render_blocker"] is None
    assert (
        "no torch" in report["core_blocker"] and "Set up reconstruction" in report["core_blocker"]
    )
    assert report["empty_button"] == [["ns.render_dataset", False]]  # no output folder yet
    assert "Cannot run yet: Choose the Output folder" in report["empty_tooltip"]
    # The panel's button, pressed: enabled, asynchronous, the panel's settings.
    assert report["button"]["enabled"] and report["button"]["props"]["mode"] == "ASYNC"
    assert report["started"] == ["FINISHED"]
    assert report["job"]["state"] == "FINISHED", (report["job"], log.read_text()[-3000:])
    # It ran with this bare Python (none configured) and the extension's own datagen.
    command = log.read_text().splitlines()[0]
    assert command.startswith(f"# {bare_python} -m datagen render --out {tmp_path / 'ds'} "), (
        command
    )
    # The child Blender's factory reset left this Blender's wheels alone (they are still there).
    assert set(report["site_has"]) <= set(report["site_after_render"])
    hashes = _check_dataset(tmp_path / "ds")
    # The same bytes as the main venv's render of the same seed and settings.
    main = subprocess.run(
        [sys.executable, "-m", "datagen", "render", "--out", str(tmp_path / "main"),
         *(a for k, v in RENDER.items() for a in (f"--{k}", str(v)))],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert main.returncode == 0, main.stderr[-2000:]
    assert _check_dataset(tmp_path / "main") == hashes
    # Removed: the extension and its wheels are gone.
    assert report["uninstall"] == ["FINISHED"] and not report["extension_dir_after"]
    left = [
        n for n in report["site_after"] for m in WHEEL_MODULES if n == m or n.startswith(m + ".")
    ]
    assert left == [], report["site_after"]
