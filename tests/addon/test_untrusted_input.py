"""Files that lie, and outputs that would overwrite the user's things, against the real add-on.

- Paths a file names (NeRF ``file_path`` / ``ply_file_path``, a bundle's ``source.instance``, a
  cameras.json ``rgb``) never resolve outside the file's folder, ``..``, absolute paths and
  symlinks included, unless the user names a wider root (``file_root``); refused before anything
  is created, with images off too.
- A PLY whose body cannot hold what its header declares (2e9 vertices, a truncated download) is
  refused with the file and the sizes, before Blender's importer ("unknown error") runs.
- View sizes and intrinsics beyond Blender's limits (w = 1e8) are refused, not clamped.
- ``ns.reconstruct`` refuses an ``out`` folder that is not a bundle at once, with the real core
  configured; when the folder appears while the real ``python -m core reconstruct`` runs, core's
  ``error:`` line is the operator's report.
- ``ns.render_selection`` refuses to replace a folder that is not a dataset instance, before
  rendering and again before the swap, and its output honours the umask.

Every failure: an ERROR report naming the file, the scene exactly as it was, the user's files
byte-identical.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import struct
import threading
import time
from pathlib import Path

import bpy
import numpy as np
import pytest

from datagen import conventions as cv
from datagen import dataset as ds
from datagen.bundle import KIND

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------------------------
# Helpers


def tree(root: Path) -> dict[str, bytes | str]:
    """Every file under ``root`` (bytes) and every symlink (its target), by relative path."""
    out: dict[str, bytes | str] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "-> " + os.readlink(p)
            elif p.is_file():
                out[rel] = p.read_bytes()
            else:
                out[rel] = "dir"
    return out


@pytest.fixture
def user_scene(addon, helpers):
    """A scene holding the user's own things; returns its fingerprint."""
    coll = bpy.data.collections.new("user collection")
    bpy.context.scene.collection.children.link(coll)
    coll.objects.link(bpy.data.objects.new("user cube", bpy.data.meshes.new("user cube")))
    coll.objects.link(bpy.data.objects.new("user camera", bpy.data.cameras.new("user camera")))
    bpy.data.images.new("user image", 4, 4)
    r = bpy.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 333, 222, 50
    return helpers.scene_fingerprint()


def refused(op, message: str, **kwargs) -> str:
    """Call ``bpy.ops.ns.<op>`` expecting its ERROR report (Blender raises it as RuntimeError)."""
    with pytest.raises(RuntimeError, match=message) as info:
        getattr(bpy.ops.ns, op)(**kwargs)
    text = str(info.value)
    assert "Traceback" not in text and "unknown error" not in text
    return text


def write_nerf(path: Path, frames: list[dict], **top) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"camera_angle_x": 0.7, "w": 20, "h": 10, **top, "frames": frames}))
    return path


def frame(file_path: str | None = None, **kw) -> dict:
    d = {
        "transform_matrix": cv.c2w_to_matrix_world(
            cv.look_at(np.array([0.0, -3, 1]), np.zeros(3))
        ).tolist(),
        **kw,
    }
    if file_path is not None:
        d["file_path"] = file_path
    return d


# ----------------------------------------------------------------------------------------------
# 1. Paths named by a file stay inside its folder


@pytest.fixture
def nerf_world(helpers, tmp_path: Path) -> dict[str, Path]:
    """``scene/`` (a transforms.json's folder, with a valid image r_ok.png) beside ``outside/``
    (a valid secret.png and cloud.ply the transforms.json must not reach)."""
    scene, outside = tmp_path / "scene", tmp_path / "outside"
    helpers.write_png(scene / "r_ok.png", 20, 10)
    helpers.write_png(outside / "secret.png", 20, 10, color=(0, 0, 255, 255))
    helpers.write_mesh(outside / "cloud.ply")
    return {"root": tmp_path, "scene": scene, "outside": outside, "secret": outside / "secret.png"}


def _escape_cases() -> list[tuple[str, str, str]]:
    """(id, images mode, expected message); each case's set-up is in _set_up_escape."""
    inside = r"must be a relative path inside"
    outside = r"resolves to .*, outside"
    return [
        (
            "dotdot-passwd-images-off",
            "NONE",
            r"frames\[1\]\.file_path '\.\./\.\./\.\./\.\./etc/passwd' " + inside,
        ),
        (
            "dotdot-passwd-background",
            "BACKGROUND",
            r"frames\[1\]\.file_path '\.\./\.\./\.\./\.\./etc/passwd' " + inside,
        ),
        (
            "dotdot-valid-png-plane",
            "PLANE",
            r"frames\[1\]\.file_path '\.\./outside/secret\.png' " + inside,
        ),
        ("absolute-png", "PLANE", r"frames\[1\]\.file_path '/.*secret\.png' " + inside),
        ("symlinked-file", "PLANE", r"frames\[1\]\.file_path 'images/r_1\.png' " + outside),
        (
            "symlinked-folder-images-off",
            "NONE",
            r"frames\[1\]\.file_path 'linked/secret\.png' " + outside,
        ),
        (
            "symlink-without-extension",
            "BACKGROUND",
            r"frames\[1\]\.file_path '\./r_1\.png' " + outside,
        ),
        ("ply-dotdot", "NONE", r"ply_file_path '\.\./outside/cloud\.ply' " + inside),
        ("ply-symlink", "NONE", r"ply_file_path 'cloud\.ply' " + outside),
    ]


def _set_up_escape(case: str, w: dict[str, Path]) -> Path:
    scene, outside = w["scene"], w["outside"]
    bad = {
        "dotdot-passwd-images-off": "../../../../etc/passwd",
        "dotdot-passwd-background": "../../../../etc/passwd",
        "dotdot-valid-png-plane": "../outside/secret.png",
        "absolute-png": str(w["secret"]),
        "symlinked-file": "images/r_1.png",
        "symlinked-folder-images-off": "linked/secret.png",
        "symlink-without-extension": "./r_1",
    }
    if case == "symlinked-file":
        (scene / "images").mkdir()
        (scene / "images" / "r_1.png").symlink_to(w["secret"])
    elif case == "symlinked-folder-images-off":
        (scene / "linked").symlink_to(outside, target_is_directory=True)
    elif case == "symlink-without-extension":
        (scene / "r_1.png").symlink_to(w["secret"])
    elif case == "ply-symlink":
        (scene / "cloud.ply").symlink_to(outside / "cloud.ply")
    top = {}
    if case.startswith("ply-"):
        top["ply_file_path"] = "../outside/cloud.ply" if case == "ply-dotdot" else "cloud.ply"
        frames = [frame("r_ok.png"), frame("r_ok.png")]
    else:
        frames = [frame("r_ok.png"), frame(bad[case])]
    return write_nerf(scene / "transforms.json", frames, **top)


@pytest.mark.parametrize(
    ("case", "images", "message"), _escape_cases(), ids=[c[0] for c in _escape_cases()]
)
def test_nerf_paths_outside_the_folder_are_refused(
    case: str, images: str, message: str, user_scene, nerf_world, helpers
) -> None:
    path = _set_up_escape(case, nerf_world)
    files = tree(nerf_world["root"])
    refused("import_nerf", r"transforms\.json: " + message, filepath=str(path), images=images)
    assert helpers.scene_fingerprint() == user_scene  # no camera "passwd", no image, no collection
    assert not any(
        Path(bpy.path.abspath(i.filepath)).name in ("secret.png", "passwd") for i in bpy.data.images
    )
    assert tree(nerf_world["root"]) == files


def test_nerf_file_root_option_widens_the_root(addon, nerf_world, tmp_path_factory) -> None:
    """A user-chosen root admits ``..`` and absolute paths under it (operator property and
    function argument); symlinks and paths leaving that root are still refused."""
    scene = nerf_world["scene"]
    path = write_nerf(
        scene / "transforms.json",
        [frame("r_ok.png"), frame("../outside/secret.png"), frame(str(nerf_world["secret"]))],
    )
    r = bpy.ops.ns.import_nerf(
        filepath=str(path), images="PLANE", file_root=str(nerf_world["root"])
    )
    assert r == {"FINISHED"}
    loaded = {Path(bpy.path.abspath(i.filepath)).resolve() for i in bpy.data.images if i.filepath}
    assert nerf_world["secret"].resolve() in loaded
    assert len([o for o in bpy.data.objects if o.type == "CAMERA"]) == 3

    importers = importlib.import_module(f"{addon.__name__}.importers")
    far = tmp_path_factory.mktemp("far")
    (scene / "far.png").symlink_to(far / "x.png")
    for file_path, message in (
        (
            "far.png",
            r"frames\[0\]\.file_path 'far\.png' resolves to .*x\.png, outside the chosen file root",
        ),
        (
            "../../elsewhere/x.png",
            r"frames\[0\]\.file_path '\.\./\.\./elsewhere/x\.png' names .*, outside the chosen file root",
        ),
    ):
        p = write_nerf(scene / "t2.json", [frame(file_path)])
        before = len(bpy.data.objects)
        with pytest.raises(importers.InputError, match=r"t2\.json: " + message):
            importers.import_nerf_transforms(
                p, bpy.context, importers.ImportOptions(file_root=str(nerf_world["root"]))
            )
        assert len(bpy.data.objects) == before


def test_nerf_symlink_inside_the_folder_is_fine(addon, nerf_world) -> None:
    scene = nerf_world["scene"]
    (scene / "images").mkdir()
    (scene / "images" / "r_0.png").symlink_to(scene / "r_ok.png")
    path = write_nerf(scene / "transforms.json", [frame("images/r_0")])
    assert bpy.ops.ns.import_nerf(filepath=str(path), images="BACKGROUND") == {"FINISHED"}
    (cam,) = [o for o in bpy.data.objects if o.type == "CAMERA"]
    assert cam.name == "r_0" and cam.data.background_images[0].image.size[:] == (20, 10)


def test_instance_image_symlink_out_of_the_instance_is_refused(
    user_scene, helpers, nerf_world
) -> None:
    inst = nerf_world["scene"] / "ds" / "chair" / "000000"
    views = helpers.random_views(np.random.default_rng(1), 2, 20, 10, rgb=True)
    ds.write_cameras(inst / ds.CAMERAS, views)
    helpers.write_png(inst / views[0].rgb, 20, 10)
    (inst / views[1].rgb).symlink_to(nerf_world["secret"])
    files = tree(nerf_world["root"])
    refused(
        "import_dataset_instance", r"cameras\.json: views\[1\]\.rgb 'rgb/000001\.png' resolves to .*secret\.png, outside",
        directory=str(inst), images="PLANE",
    )  # fmt: skip
    assert helpers.scene_fingerprint() == user_scene
    assert tree(nerf_world["root"]) == files


def test_bundle_source_instance_cannot_leave_its_dataset(
    user_scene, helpers, tmp_path: Path
) -> None:
    views = helpers.random_views(np.random.default_rng(2), 2, 20, 10)
    b = helpers.make_bundle(tmp_path / "bundle", views)
    doc = json.loads((b / "bundle.json").read_text())
    doc["source"] = {"dataset": str(tmp_path / "ds"), "instance": "../../etc"}
    (b / "bundle.json").write_text(json.dumps(doc))
    files = tree(tmp_path)
    refused(
        "import_bundle",
        r"bundle\.json: source\.instance '\.\./\.\./etc' must be a relative path inside",
        filepath=str(b),
        images="BACKGROUND",
    )
    assert helpers.scene_fingerprint() == user_scene
    assert tree(tmp_path) == files


# ----------------------------------------------------------------------------------------------
# 2. PLY bodies that cannot hold what the header declares


def ply(
    vertices: int,
    faces: list[list[int]],
    *,
    body: bytes | None = None,
    fmt: str = "binary_little_endian",
    comment: str = "",
    vertex_bytes: bytes | None = None,
) -> bytes:
    """A PLY with ``vertices`` declared (unit-square corners written), faces as lists."""
    header = (
        f"ply\nformat {fmt} 1.0\n" + (f"comment {comment}\n" if comment else "")
        + f"element vertex {vertices}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()  # fmt: skip
    if body is not None:
        return header + body
    corners = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0)]
    if fmt == "ascii":
        rows = [" ".join(map(str, corners[i % 5])) for i in range(vertices)]
        rows += [" ".join(map(str, [len(f), *f])) for f in faces]
        return header + ("\n".join(rows) + "\n").encode()
    out = (
        vertex_bytes
        if vertex_bytes is not None
        else b"".join(struct.pack("<3f", *corners[i % 5]) for i in range(vertices))
    )
    for f in faces:
        out += struct.pack(f"<B{len(f)}i", len(f), *f)
    return header + out


TRIS = [[0, 1, 2], [0, 2, 3], [1, 4, 2]]
PLY_CASES = {
    "2e9-vertices-binary": (
        ply(2_000_000_000, [], body=b"\0" * 120),
        r"truncated body: the header declares 2000000000 vertices, 0 faces \(at least 24000000000 bytes\) but the body holds 120 bytes",
    ),
    "2e9-vertices-ascii": (
        ply(2_000_000_000, [], body=b"0 0 0\n", fmt="ascii"),
        r"truncated body: the header declares 2000000000 vertices, 0 faces \(at least 12000000000 bytes\) but the body holds 6 bytes",
    ),
    "truncated-in-faces": (
        ply(5, TRIS)[:-6],
        r"truncated body: the header declares 5 vertices, 3 faces, but the file \(\d+ bytes\) ends within the 3 faces",
    ),
    "truncated-in-vertices": (
        ply(5, TRIS)[: -(39 + 20)],
        r"truncated body: the header declares 5 vertices, 3 faces \(at least 63 bytes\) but the body holds 40 bytes",
    ),
    "truncated-ascii": (
        b"\n".join(ply(5, TRIS, fmt="ascii").split(b"\n")[:-2]) + b"\n",
        r"truncated body: the header declares 5 vertices, 3 faces \(8 lines\) but the body has 7",
    ),
    "bad-element-count": (
        ply(5, TRIS).replace(b"element vertex 5", b"element vertex 5e9"),
        r"PLY header line 3 'element vertex 5e9' is not a valid format, element or property line",
    ),
}


@pytest.mark.parametrize("case", sorted(PLY_CASES), ids=sorted(PLY_CASES))
def test_lying_ply_is_refused_before_blender_reads_it(
    case: str, user_scene, helpers, tmp_path: Path
) -> None:
    data, message = PLY_CASES[case]
    b = helpers.make_bundle(
        tmp_path / "bundle", helpers.random_views(np.random.default_rng(3), 2, 20, 10)
    )
    (b / "mesh.ply").write_bytes(data)
    files = tree(tmp_path)
    text = refused("import_bundle", r"mesh\.ply: " + message, filepath=str(b))
    assert "Blender's importer" not in text  # ours, before Blender's importer allocated anything
    assert helpers.scene_fingerprint() == user_scene
    assert tree(tmp_path) == files


def test_lying_ply_of_a_nerf_file_is_refused(user_scene, helpers, tmp_path: Path) -> None:
    (tmp_path / "cloud.ply").write_bytes(PLY_CASES["2e9-vertices-binary"][0])
    path = write_nerf(tmp_path / "transforms.json", [frame()], ply_file_path="cloud.ply")
    refused(
        "import_nerf",
        r"cloud\.ply: truncated body: the header declares 2000000000 vertices",
        filepath=str(path),
    )
    assert helpers.scene_fingerprint() == user_scene


@pytest.mark.parametrize(
    "data",
    [
        ply(5, [[0, 1, 2, 3], [1, 4, 2]]),  # lists of varying length: only the size check applies
        ply(5, TRIS, comment="x" * 10_000),  # a header longer than 4 KiB
        ply(5, TRIS, fmt="ascii"),
        ply(5, TRIS) + b"trailing bytes are ignored",
    ],
    ids=["quad-and-triangle", "long-header", "ascii", "trailing-bytes"],
)
def test_honest_ply_still_imports(data: bytes, addon, helpers, tmp_path: Path) -> None:
    b = helpers.make_bundle(
        tmp_path / "bundle", helpers.random_views(np.random.default_rng(4), 2, 20, 10)
    )
    (b / "mesh.ply").write_bytes(data)
    formats = importlib.import_module(f"{addon.__name__}.formats")
    assert formats.check_mesh_file(b / "mesh.ply") == 5
    assert bpy.ops.ns.import_bundle(filepath=str(b)) == {"FINISHED"}
    (mesh,) = [o for o in bpy.data.objects if o.type == "MESH"]
    assert len(mesh.data.vertices) == 5 and len(mesh.data.polygons) in (2, 3)


# ----------------------------------------------------------------------------------------------
# 3. Views beyond Blender's limits are refused, not clamped


def test_nerf_width_over_blenders_limit_is_refused(user_scene, helpers, tmp_path: Path) -> None:
    path = write_nerf(tmp_path / "transforms.json", [frame()], w=100_000_000)
    files = tree(tmp_path)
    refused(
        "import_nerf",
        r"transforms\.json: frames\[0\]: image size 100000000 x 10 is outside Blender's render resolution limits "
        r"\(4 to 65536 pixels per side\)",
        filepath=str(path),
    )
    assert helpers.scene_fingerprint() == user_scene  # resolution 333 x 222 at 50 %, not 65536 x 4
    assert tree(tmp_path) == files


@pytest.mark.parametrize(
    ("top", "message"),
    [
        ({"h": 70_000}, r"frames\[0\]: image size 20 x 70000 is outside"),
        ({"w": 2, "h": 2}, r"frames\[0\]: image size 2 x 2 is outside"),
        (
            {"fl_x": 1000.0, "fl_y": 1.0},
            r"frames\[0\]: fx / fy = 1000 needs a pixel aspect over Blender's limit 200",
        ),
        (
            {"camera_angle_x": 3.1},
            r"frames\[0\]: fx = .* at 20 x 10 needs a 0\.\d+ mm lens .* under Blender's 1 mm minimum",
        ),
    ],
    ids=["height", "tiny", "pixel-aspect", "lens"],
)
def test_nerf_intrinsics_blender_cannot_hold_are_refused(
    top: dict, message: str, user_scene, helpers, tmp_path: Path
) -> None:
    path = write_nerf(tmp_path / "transforms.json", [frame()], **top)
    refused("import_nerf", r"transforms\.json: " + message, filepath=str(path))
    assert helpers.scene_fingerprint() == user_scene


def test_dataset_and_srn_sizes_over_the_limit_are_refused(
    user_scene, helpers, tmp_path: Path
) -> None:
    inst = tmp_path / "ds" / "chair" / "000000"
    ds.write_cameras(
        inst / ds.CAMERAS,
        [ds.View(K=cv.K_from_fov(40, 70_000, 10), c2w=np.eye(4), width=70_000, height=10)],
    )
    refused(
        "import_dataset_instance",
        r"cameras\.json: views\[0\]: image size 70000 x 10 is outside",
        directory=str(inst),
    )
    srn = tmp_path / "srn"
    (srn / "pose").mkdir(parents=True)
    (srn / "intrinsics.txt").write_text("50 16 16 0.\n0. 0. 0.\n1.\n100000 32\n")
    (srn / "pose" / "000000.txt").write_text(" ".join(str(x) for x in np.eye(4).reshape(-1)))
    refused("import_srn", r"intrinsics\.txt: image size 32 x 100000 is outside", directory=str(srn))
    assert helpers.scene_fingerprint() == user_scene


def test_largest_resolution_blender_holds_is_exact(addon, tmp_path: Path) -> None:
    path = write_nerf(
        tmp_path / "transforms.json", [frame()], w=65536, h=4, fl_x=65536.0, fl_y=65536.0
    )
    assert bpy.ops.ns.import_nerf(filepath=str(path)) == {"FINISHED"}
    r = bpy.context.scene.render
    assert (r.resolution_x, r.resolution_y) == (65536, 4)


# ----------------------------------------------------------------------------------------------
# 4. ns.reconstruct with the real core: an out folder that is not a bundle


# torch_python, tiny_model and real_core: tests/addon/conftest.py (shared with test_background).


def _user_folder(path: Path) -> Path:
    (path / "notes").mkdir(parents=True)
    (path / "thesis.tex").write_bytes(b"\\documentclass{article} % mine\n")
    (path / "notes" / "todo.txt").write_bytes(b"back up the thesis\n")
    return path


@pytest.mark.parametrize("where", ["user-folder", "a-file", "inside-the-dataset"])
def test_reconstruct_refuses_out_at_once(
    where: str, real_core, user_scene, helpers, tmp_path: Path
) -> None:
    """Refused by the operator itself, before core starts (no job log is written)."""
    if where == "user-folder":
        out, message = (
            _user_folder(tmp_path / "work" / "mine"),
            r"mine: exists and is not a reconstruction bundle",
        )
    elif where == "a-file":
        out = tmp_path / "work" / "mine.txt"
        out.parent.mkdir(parents=True)
        out.write_bytes(b"precious\n")
        message = r"mine\.txt: exists and is not a folder; refusing to replace it with a reconstruction bundle"
    else:
        out, message = (
            real_core["dataset"] / "bundle",
            r"bundle: is inside the input .*ds; write the reconstruction bundle somewhere else",
        )
    watched = [tmp_path / "work", real_core["dataset"]]
    before = {str(w): tree(w) for w in watched if w.exists()}
    refused("reconstruct", message, out=str(out), **real_core["args"])
    assert helpers.scene_fingerprint() == user_scene
    assert {str(w): tree(w) for w in watched if w.exists()} == before
    assert not real_core["logs"].exists() or not any(real_core["logs"].iterdir())  # core never ran


def test_core_refusal_reaches_the_report(real_core, user_scene, helpers, tmp_path: Path) -> None:
    """The folder appears after the operator's check, while the real core runs: core refuses it,
    and its ``error:`` line is what the operator reports."""
    work = tmp_path / "work"
    out = work / "mine"
    work.mkdir()
    made = threading.Event()

    def make_when_the_job_starts() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if real_core["logs"].is_dir() and any(real_core["logs"].glob("reconstruct-*.log")):
                _user_folder(out)
                made.set()
                return
            time.sleep(0.005)

    t = threading.Thread(target=make_when_the_job_starts, daemon=True)
    t.start()
    before_ds = tree(real_core["dataset"])
    text = refused(
        "reconstruct",
        r"reconstruct: failed: exit code 1: .*mine: exists and is not a reconstruction bundle \(nothing this command wrote\)",
        out=str(out), **real_core["args"],
    )  # fmt: skip
    t.join(5)
    assert made.is_set(), text
    assert tree(out) == {
        "notes": "dir",
        "thesis.tex": b"\\documentclass{article} % mine\n",
        "notes/todo.txt": b"back up the thesis\n",
    }
    assert sorted(p.name for p in work.iterdir()) == ["mine"]  # no .tmp- sibling left
    assert tree(real_core["dataset"]) == before_ds
    assert helpers.scene_fingerprint() == user_scene
    item = next(
        it for it in bpy.context.window_manager.neural_scenes_jobs if it.slot == "reconstruct"
    )
    assert item.state == "FAILED" and "exists and is not a reconstruction bundle" in item.message


def test_reconstruct_replaces_its_own_bundle(real_core, helpers, tmp_path: Path) -> None:
    """The check lets a bundle of ours through: the real core replaces it."""
    out = helpers.make_bundle(
        tmp_path / "bundle", helpers.random_views(np.random.default_rng(5), 3, 20, 10), method="old"
    )
    assert bpy.ops.ns.reconstruct(out=str(out), images="NONE", **real_core["args"]) == {"FINISHED"}
    doc = json.loads((out / "bundle.json").read_text())
    assert (
        doc["kind"] == KIND
        and doc["method"] == "onet"
        and doc["source"]["instance"] == "sphere/000001"
    )
    assert [c.name for c in bpy.context.scene.collection.children] == ["onet sphere/000001"]


# ----------------------------------------------------------------------------------------------
# 5. ns.render_selection never swaps away a folder that is not a dataset instance


def _cube() -> None:
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.3, -0.2, 0.5))
    bpy.context.active_object.select_set(True)


def test_render_selection_refuses_a_user_folder(
    addon, addon_prefs, helpers, tmp_path: Path
) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    _cube()
    before = helpers.scene_fingerprint()
    out = tmp_path / "mine"
    _user_folder(out / "selection" / "Cube")
    files = tree(out)
    refused(
        "render_selection", r"Cube: exists and is not a dataset instance \(nothing this command wrote\)",
        out=str(out), views=1, resolution=16, samples=1, mode="WAIT", timeout=60,
    )  # fmt: skip
    assert tree(out) == files  # no manifest, no .tmp- folder
    assert helpers.scene_fingerprint() == before  # nothing rendered


def test_render_selection_checks_again_before_the_swap(
    addon, addon_prefs, helpers, tmp_path: Path
) -> None:
    """A folder that appears while the views render is not swapped away either."""
    addon_prefs.log_dir = str(tmp_path / "logs")
    _cube()
    runner = importlib.import_module(f"{addon.__name__}.runner")
    before = helpers.scene_fingerprint()
    out = tmp_path / "mine"
    assert bpy.ops.ns.render_selection(
        out=str(out), views=1, resolution=16, samples=1, mode="ASYNC"
    ) == {"FINISHED"}
    runner.poll("selection")  # prepared, nothing written yet
    runner.poll("selection")  # the instance is being assembled beside its place (checked free then)
    assert [p.name.startswith(".tmp-Cube-") for p in (out / "selection").iterdir()] == [True]
    _user_folder(out / "selection" / "Cube")
    files = tree(out)
    deadline = time.monotonic() + 120
    while runner.poll("selection") == "RUNNING":
        assert time.monotonic() < deadline
    state, message = runner.outcome("selection")
    assert state == "FAILED" and "Cube: exists and is not a dataset instance" in message
    files = {k: v for k, v in files.items() if ".tmp-Cube-" not in k}
    assert tree(out) == files  # the user's folder as it was, no .tmp- sibling, no manifest
    after = helpers.scene_fingerprint()
    after["images"].remove("Render Result")
    assert after == before


def test_render_selection_honours_the_umask_and_replaces_its_own(
    addon, addon_prefs, tmp_path: Path
) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    _cube()
    out = tmp_path / "mine"
    old = os.umask(0o027)
    try:
        for _ in range(2):  # the second run replaces the instance the first wrote
            r = bpy.ops.ns.render_selection(
                out=str(out), views=1, resolution=16, samples=1, mode="WAIT", timeout=120
            )
            assert r == {"FINISHED"}
    finally:
        os.umask(old)
    inst = out / "selection" / "Cube"
    assert ds.is_instance_dir(inst)
    assert inst.stat().st_mode & 0o777 == 0o750  # mkdtemp would have made it 0o700
    assert (inst / ds.CAMERAS).stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in (out / "selection").iterdir()) == ["Cube"]
