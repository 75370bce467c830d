"""Shared fixtures of the add-on suite: the extension zip built by Blender's own tool, installed
into a clean Blender (HOME and BLENDER_USER_RESOURCES point at a temporary folder, see
tests/conftest.py), and small data writers for the formats the add-on imports.

Tests drive the *installed* copy (``bl_ext.user_default.neural_scenes``), as a user would.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
EXT_ID = "neural_scenes"
MODULE = f"bl_ext.user_default.{EXT_ID}"


@pytest.fixture(scope="session")
def platform_zips(tmp_path_factory) -> dict[str, Path]:
    """The extension as users get it: the wheels the manifest lists fetched (pip, cached: no
    network on a rerun), the manifest validated, one zip per platform built by Blender's tool
    (``--split-platforms``), as scripts/build_extension.sh does. ``{platform: zip}``."""
    out = tmp_path_factory.mktemp("ext")
    fetch = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "extension_wheels.py"), "fetch"],
        capture_output=True,
        text=True,
    )
    assert fetch.returncode == 0, fetch.stdout + fetch.stderr
    tool = [sys.executable, str(ROOT / "scripts" / "blender_ext.py")]
    v = subprocess.run([*tool, "validate", str(ROOT)], capture_output=True, text=True)
    assert v.returncode == 0, v.stdout + v.stderr
    b = subprocess.run(
        [*tool, "build", "--source-dir", str(ROOT), "--output-dir", str(out), "--split-platforms"],
        capture_output=True,
        text=True,
    )
    assert b.returncode == 0, b.stdout + b.stderr
    zips = {z.stem.rsplit("-", 1)[1].replace("_", "-"): z for z in out.glob("*.zip")}
    assert sorted(zips) == sorted(PLATFORMS), sorted(zips)
    return zips


#: The platforms the manifest builds for.
PLATFORMS = ("linux-x64", "windows-x64", "macos-arm64", "macos-x64")


@pytest.fixture(scope="session")
def extension_zip(platform_zips: dict[str, Path]) -> Path:
    """The zip for this machine (Linux x86-64), with its wheels."""
    return platform_zips["linux-x64"]


@pytest.fixture(scope="session")
def installed(extension_zip: Path):
    """Install + enable once per session; disable at the end.

    Disabling matters beyond tidiness: with bpy 4.5 a class still registered when the
    interpreter exits made the process hang after Blender's shutdown.
    """
    import addon_utils
    import bpy  # the Blender-side suite always has bpy: without it, it must fail

    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.extensions.package_install_files(
        filepath=str(extension_zip), repo="user_default", enable_on_install=True
    )
    assert result == {"FINISHED"}
    yield MODULE
    if addon_utils.check(MODULE)[1]:
        addon_utils.disable(MODULE, default_set=True)


@pytest.fixture
def addon(installed: str) -> ModuleType:
    """The installed add-on's ``blender_addon`` package, enabled, in an empty scene."""
    import addon_utils
    import bpy

    if not addon_utils.check(installed)[1]:  # test_extension disables it
        addon_utils.enable(installed, default_set=True)
    bpy.ops.wm.read_homefile(use_empty=True)
    mod = importlib.import_module(f"{installed}.blender_addon")
    yield mod
    importlib.import_module(f"{installed}.blender_addon.runner").cancel_all()


@pytest.fixture
def addon_prefs(addon: ModuleType):
    """The add-on's preferences, reset to defaults after the test."""
    import bpy

    prefs = bpy.context.preferences.addons[MODULE].preferences
    keys = ("python_path", "core_python_path", "project_root", "log_dir", "setup_python", "setup_wheels",
            "setup_index_url", "setup_dir")  # fmt: skip
    saved = {k: getattr(prefs, k) for k in keys}
    yield prefs
    for k, v in saved.items():
        setattr(prefs, k, v)


# ----------------------------------------------------------------------------------------------
# Data writers (test side: trimesh and Pillow are fine here, never inside the add-on)


def write_mesh(
    path: Path, verts: np.ndarray | None = None, faces: np.ndarray | None = None
) -> Path:
    import trimesh

    if verts is None:
        m = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    else:
        m = trimesh.Trimesh(verts, faces, process=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    m.export(path)
    return path


def write_png(path: Path, width: int, height: int, color=(255, 0, 0, 255)) -> Path:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGBA", (width, height), color).save(path)
    return path


def random_views(
    rng: np.random.Generator,
    n: int,
    width: int,
    height: int,
    *,
    par: float = 1.0,
    rgb: bool = False,
):
    """Cameras looking roughly at the origin with varied focal length and principal point (the
    pixel aspect ``par`` = fx / fy is one per set: Blender keeps it per scene)."""
    from datagen import conventions as cv
    from datagen.dataset import View

    views = []
    for i in range(n):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        d[2] = np.clip(d[2], -0.9, 0.9)
        eye = d / np.linalg.norm(d) * rng.uniform(1.5, 3.0)
        c2w = cv.look_at(eye, rng.uniform(-0.1, 0.1, 3))
        fx = rng.uniform(0.7, 1.6) * width
        K = np.array(
            [
                [fx, 0.0, width / 2 + rng.uniform(-0.1, 0.1) * width],
                [0.0, fx / par, height / 2 + rng.uniform(-0.1, 0.1) * height],
                [0.0, 0.0, 1.0],
            ]
        )
        views.append(
            View(
                K=K,
                c2w=c2w,
                width=width,
                height=height,
                near=0.5,
                far=5.0,
                rgb=f"rgb/{i:06d}.png" if rgb else None,
            )
        )
    return views


def make_bundle(
    root: Path, views, *, mesh: bool = True, method: str = "onet", images: bool = False
) -> Path:
    from datagen.bundle import bundle_json, write_bundle_json
    from datagen.dataset import write_cameras

    root.mkdir(parents=True, exist_ok=True)
    files = {"cameras": "cameras.json"}
    if mesh:
        write_mesh(root / "mesh.ply")
        files["mesh"] = "mesh.ply"
    write_cameras(root / "cameras.json", views)
    if images:
        for v in views:
            if v.rgb:
                write_png(root / v.rgb, v.width, v.height)
    doc = bundle_json(
        method=method,
        files=files,
        source={"dataset": str(root.parent / "no-dataset"), "instance": "chair/000000"},
        config={},
        metrics={"chamfer_l1": 0.01},
        versions={"test": "1"},
        seed=0,
    )
    write_bundle_json(root, doc)
    return root


def scene_fingerprint() -> dict:
    """What 'the scene exactly as it was' is compared on."""
    import bpy

    names = {
        kind: sorted(i.name for i in getattr(bpy.data, kind))
        for kind in (
            "objects",
            "meshes",
            "cameras",
            "collections",
            "images",
            "materials",
            "lights",
            "node_groups",
        )
    }
    r = bpy.context.scene.render
    names["render"] = (
        r.resolution_x,
        r.resolution_y,
        r.resolution_percentage,
        r.pixel_aspect_x,
        r.pixel_aspect_y,
    )
    names["scene_collection"] = sorted(c.name for c in bpy.context.scene.collection.children)
    names["active_collection"] = bpy.context.view_layer.active_layer_collection.name
    return names


@pytest.fixture
def helpers():
    """The writers above, for tests (conftest modules are not importable by name)."""

    class H:
        pass

    h = H()
    for f in (
        write_mesh,
        write_png,
        random_views,
        make_bundle,
        scene_fingerprint,
        train_tiny_onet,
        torch_python,
    ):
        setattr(h, f.__name__, staticmethod(f))
    return h


# ----------------------------------------------------------------------------------------------
# The real core: a tiny ONet trained by ``python -m core train`` (no stand-in anywhere)


def torch_python() -> str:
    """A Python with torch for ``python -m core``: this one, or (bpy 5.0's venv has no torch)
    the one ``NS_TORCH_PYTHON`` names, as a user points "Python for core" at a torch env."""
    if importlib.util.find_spec("torch") is not None:
        return sys.executable
    named = os.environ.get("NS_TORCH_PYTHON")
    if not named:
        pytest.fail(
            "no torch here: set NS_TORCH_PYTHON to a Python with torch (scripts/test.sh does)"
        )
    return named


#: A CPU-second ONet: 2 iterations, tiny networks, an 8^3 extraction grid.
TINY_ONET = [
    "--iterations", "2", "--validate-every", "2", "--checkpoint-every", "2", "--val-points", "500",
    "--no-progress-bar", "--batch-size", "1", "--model.c-dim", "16", "--model.encoder-hidden", "16",
    "--model.decoder-hidden", "16", "--data.n-points", "256", "--data.n-inputs", "128",
    "--extraction.resolution0", "8", "--extraction.upsampling-steps", "1",
]  # fmt: skip


def train_tiny_onet(dataset: Path, out: Path, timeout: float = 300) -> Path:
    """Train :data:`TINY_ONET` on ``dataset`` with the real ``python -m core train onet``; returns
    its checkpoint.pt."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    train = subprocess.run(
        [torch_python(), "-m", "core", "train", "onet", "--dataset", str(dataset), "--out", str(out), *TINY_ONET],
        capture_output=True, text=True, timeout=timeout, env=env,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-2000:]
    return out / "checkpoint.pt"


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> dict[str, Path]:
    """A two-instance dataset of spheres (written with datagen's writers; two cameras each, no
    images) and a 2-iteration ONet trained on it by the real ``python -m core train``."""
    from datagen import conventions as cv
    from datagen import dataset as ds

    root = tmp_path_factory.mktemp("tiny")
    dataset = root / "ds"
    rng = np.random.default_rng(0)
    ids = ["sphere/000000", "sphere/000001"]
    manifest = ds.new_manifest(
        seed=0, settings={}, classes=["sphere"], generator_version="tests", blender_version=None
    )
    K = cv.K_from_fov(40, 32, 32)
    views = [ds.View(K=K, c2w=cv.look_at(eye, np.zeros(3)), width=32, height=32, near=1.5, far=3.5)
             for eye in ([2.0, -1.5, 1.0], [-1.0, 2.5, 0.5])]  # fmt: skip
    for iid in ids:
        inst = dataset / iid
        pts = rng.uniform(-0.55, 0.55, (2048, 3)).astype(np.float32)
        ds.write_points(
            inst / ds.POINTS,
            ds.Points(pts, np.linalg.norm(pts, axis=1) < 0.4, np.zeros(3, np.float32), 1.0),
        )
        n = rng.normal(size=(2048, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        ds.write_pointcloud(
            inst / ds.POINTCLOUD,
            ds.PointCloud(
                (0.4 * n).astype(np.float32), n.astype(np.float32), np.zeros(3, np.float32), 1.0
            ),
        )
        ds.write_cameras(inst / ds.CAMERAS, views)
        ds.atomic_write_json(inst / ds.PARAMS, {})
        manifest["instances"][iid] = {"seed": 0, "status": "complete"}
    ds.atomic_write_json(dataset / ds.MANIFEST, manifest)
    ds.write_splits(dataset, {"train": ids[:1], "val": ids[1:], "test": ids[1:]})
    run = root / "run"
    return {
        "dataset": dataset,
        "checkpoint": train_tiny_onet(dataset, run),
        "instance": Path(ids[1]),
        "views": views,
    }


@pytest.fixture
def real_core(addon_prefs, tiny_model, tmp_path: Path) -> dict:
    """The add-on configured for the real ``python -m core`` (the checkout on its PYTHONPATH) and
    the operator arguments that reconstruct ``sphere/000001`` of the tiny dataset."""
    addon_prefs.core_python_path = torch_python()
    addon_prefs.project_root = str(ROOT)
    addon_prefs.log_dir = str(tmp_path / "logs")
    args = {"checkpoint": str(tiny_model["checkpoint"]), "dataset": str(tiny_model["dataset"]),
            "instance": str(tiny_model["instance"]), "device": "cpu", "mode": "WAIT", "timeout": 240}  # fmt: skip
    return {"args": args, "logs": tmp_path / "logs", "dataset": tiny_model["dataset"],
            "checkpoint": tiny_model["checkpoint"], "views": tiny_model["views"]}  # fmt: skip
