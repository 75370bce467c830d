"""The demo's last step: bundles -> fresh scene -> .blend + overview PNG (meshes, ground truth and
frusta), in-process and through the documented command line; the row layout keeps every camera
exact relative to its mesh; bad input changes nothing."""

from __future__ import annotations

import importlib
import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _two_bundles(helpers, tmp_path: Path) -> list[Path]:
    rng = np.random.default_rng(11)
    a = helpers.make_bundle(tmp_path / "a", helpers.random_views(rng, 4, 40, 30), method="onet")
    b = helpers.make_bundle(tmp_path / "b", helpers.random_views(rng, 3, 40, 30), method="sap")
    return [a, b]


def _picture_checks(
    png: Path,
    size: tuple[int, int],
    *,
    mesh: bool = True,
    labels: bool = True,
    ground_truth: bool = False,
) -> None:
    """Orange frusta always; blue reconstruction pixels iff ``mesh``; grey label pixels (the row
    layout) and a good share of grey ground-truth pixels when asked for."""
    from PIL import Image

    im = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert im.shape == (size[1], size[0], 3)
    bg = np.median(im.reshape(-1, 3), axis=0)
    assert (np.abs(im - bg).sum(axis=-1) > 30).mean() > 0.02, (
        "the picture shows nothing but background"
    )
    r, g, b = im[..., 0], im[..., 1], im[..., 2]
    assert ((r > 100) & (r > g + 25) & (g > b + 25)).sum() > 10, (
        "no orange frustum pixels"
    )  # FRUSTUM_COLOR
    blue = (b > 90) & (b > r + 40) & (b > g + 10)
    assert (blue.sum() > 10) == mesh, "blue reconstruction pixels"  # MESH_COLOR
    grey = (r > 100) & (np.abs(r - g) < 15) & (np.abs(g - b) < 20)
    if labels or ground_truth:
        assert grey.sum() > 10, "no grey pixels (labels or ground truth)"
    if ground_truth:
        assert grey.sum() > 0.01 * r.size, "the ground truth does not show"  # GT_COLOR


def test_export_scene_in_process(addon, helpers, tmp_path: Path) -> None:
    scene_export = importlib.import_module(f"{addon.__name__}.scene_export")
    bundles = _two_bundles(helpers, tmp_path)
    info = scene_export.export_scene(
        bundles,
        blend_path=tmp_path / "out" / "scene.blend",
        png_path=tmp_path / "out" / "scene.png",
        resolution=(160, 120),
    )
    assert info["cameras"] == 7 and info["meshes"] == 2
    _picture_checks(tmp_path / "out" / "scene.png", (160, 120))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out" / "scene.blend"))
    cams = [o for o in bpy.data.objects if o.type == "CAMERA"]
    assert len(cams) == 7 + 1  # the views and the overview camera
    assert bpy.context.scene.camera.name == "ns overview camera"
    # the .blend keeps the views' resolution, so looking through an imported camera is exact
    assert (bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y) == (
        40,
        30,
    )
    assert {c.name for c in bpy.context.scene.collection.children} >= {
        "onet chair/000000",
        "sap chair/000000",
    }


@pytest.mark.parametrize("how", ["tree", "zip"])
def test_export_scene_command_line(helpers, extension_zip: Path, tmp_path: Path, how: str) -> None:
    """The documented command: ``python blender_addon/cli.py [--zip ZIP] export-scene ...``."""
    bundles = _two_bundles(helpers, tmp_path)
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "blender_addon" / "cli.py")]
    flags = []
    if how == "zip":
        cmd += ["--zip", str(extension_zip)]
        flags = ["--layout", "stack", "--no-ground-truth"]
    cmd += [
        "export-scene",
        *map(str, bundles),
        "--blend",
        str(out / "s.blend"),
        "--png",
        str(out / "s.png"),
        "--resolution",
        "160x120",
        *flags,
    ]
    env = dict(os.environ)
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "user")  # never the real user's config
    env.pop("PYTHONPATH", None)  # the command must work on its own
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=80, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    summary = json.loads(r.stdout[r.stdout.index("{\n") : r.stdout.rindex("}") + 1])
    assert summary["cameras"] == 7 and Path(summary["blend"]).is_file()
    assert summary["layout"] == ("stack" if how == "zip" else "row")
    assert summary["ground_truth"] == []
    # with the ground truth asked for, the test bundles' missing dataset is a warning, not an error
    assert any("ground truth not found" in w for w in summary["warnings"]) == (how == "tree")
    if how == "zip":
        assert summary["offsets"] == [[0.0, 0.0, 0.0]] * 2
    _picture_checks(out / "s.png", (160, 120), labels=how == "tree")  # no labels when stacked


def test_export_scene_operator(addon, helpers, tmp_path: Path) -> None:
    bundles = _two_bundles(helpers, tmp_path)
    png = tmp_path / "op.png"
    r = bpy.ops.ns.export_scene(
        bundles=";".join(map(str, bundles)), png_path=str(png), width=160, height=120
    )
    assert r == {"FINISHED"}
    _picture_checks(png, (160, 120))
    assert len([o for o in bpy.data.objects if o.type == "CAMERA"]) == 8
    with pytest.raises(RuntimeError, match=r"nope.*bundle\.json: file is missing"):
        bpy.ops.ns.export_scene(bundles=str(tmp_path / "nope"), png_path=str(png))


# ----------------------------------------------------------------------------------------------
# Layout, ground truth, flags, bad input


def _module(addon):
    return importlib.import_module(f"{addon.__name__}.scene_export")


def _bundle_objects(coll) -> list:
    out = list(coll.objects)
    for c in coll.children:
        out += _bundle_objects(c)
    return out


def _world_points(obj) -> np.ndarray:
    """World positions of an object's vertices (mesh) or bounding box corners (other types)."""
    M = np.array(obj.matrix_world)
    if obj.type == "MESH" and len(obj.data.vertices):
        p = np.array([tuple(v.co) for v in obj.data.vertices], dtype=np.float64)
    else:
        p = np.array([tuple(c) for c in obj.bound_box], dtype=np.float64)
    return p @ M[:3, :3].T + M[:3, 3]


def _with_ground_truth(
    helpers, tmp_path: Path, bundle: Path, *, loc=(0.2, -0.1, 0.3), scale=0.9
) -> np.ndarray:
    """A source dataset instance for ``bundle`` (its bundle.json ``source`` points at it): an
    asymmetric box in the canonical frame, placed with ``loc``/``scale``. Returns the mesh file's
    vertices."""
    import trimesh

    from datagen.dataset import write_cameras

    inst = tmp_path / "ds" / "chair" / bundle.name
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.3))
    verts = np.asarray(box.vertices) + np.array([0.05, 0.0, 0.02])
    helpers.write_mesh(inst / "mesh.ply", verts, np.asarray(box.faces))
    np.savez(
        inst / "points.npz", points=np.zeros((1, 3)), loc=np.asarray(loc), scale=np.asarray(scale)
    )
    write_cameras(inst / "cameras.json", helpers.random_views(np.random.default_rng(5), 2, 40, 30))
    doc = json.loads((bundle / "bundle.json").read_text())
    doc["source"] = {"dataset": str(tmp_path / "ds"), "instance": f"chair/{bundle.name}"}
    (bundle / "bundle.json").write_text(json.dumps(doc))
    return verts


def test_row_layout_keeps_cameras_exact_and_separates_bundles(
    addon, helpers, tmp_path: Path
) -> None:
    from datagen import conventions as cv
    from datagen.dataset import read_cameras

    scene_export = _module(addon)
    third = helpers.make_bundle(
        tmp_path / "c", helpers.random_views(np.random.default_rng(3), 3, 40, 30)
    )
    bundles = [*_two_bundles(helpers, tmp_path), third]
    info = scene_export.export_scene(bundles, layout="row", ground_truth=False)
    assert info["layout"] == "row" and len(info["offsets"]) == 3
    xs = [o[0] for o in info["offsets"]]
    assert xs[0] == 0.0 and xs[0] < xs[1] < xs[2]  # in the given order along +X
    extents = []
    for b, name in zip(bundles, info["collections"], strict=True):
        coll = bpy.data.collections[name]
        objs = _bundle_objects(coll)
        (mesh,) = [o for o in objs if o.type == "MESH" and not o.name.startswith(name + " frusta")]
        (place,) = [o for o in objs if o.type == "EMPTY"]
        # everything the bundle created hangs under its Empty, which only translates
        assert all(o.parent == place for o in objs if o is not place)
        assert np.allclose(np.array(place.matrix_world)[:3, :3], np.eye(3))
        M = np.array(mesh.matrix_world)
        assert np.allclose(M[:3, :3], np.eye(3)) and np.allclose(
            M[:3, 3], info["offsets"][len(extents)], atol=1e-6
        )
        cams = sorted((o for o in objs if o.type == "CAMERA"), key=lambda o: o.name)
        views = read_cameras(b / "cameras.json")
        assert len(cams) == len(views)
        for cam, v in zip(cams, views, strict=True):
            # the camera relative to its mesh is the file's c2w (the bundle's mesh is in that frame)
            rel = np.linalg.inv(M) @ np.array(cam.matrix_world)
            assert np.allclose(rel, cv.c2w_to_matrix_world(v.c2w), atol=1e-5)
            bc = cv.K_to_blender(v.K, v.width, v.height)  # K: the camera data as imported
            d = cam.data
            assert (d.sensor_fit, d.lens, d.sensor_width) == (
                bc.sensor_fit,
                pytest.approx(bc.lens),
                pytest.approx(bc.sensor_width),
            )
            assert (d.shift_x, d.shift_y) == (
                pytest.approx(bc.shift_x, abs=1e-6),
                pytest.approx(bc.shift_y, abs=1e-6),
            )
            assert np.allclose(np.asarray(cam["ns_K"]).reshape(3, 3), v.K)
        drawn = [o for o in objs if o.name.startswith(name + " frusta")]
        assert len(drawn) == 1 and len(drawn[0].data.vertices) == 5 * len(views)
        pts = np.vstack([_world_points(mesh), _world_points(drawn[0])])
        extents.append((pts[:, 0].min(), pts[:, 0].max()))
    # mesh and drawn frusta of each bundle stay in its own column: the columns are disjoint
    for (_, hi), (lo, _) in itertools.pairwise(extents):
        assert hi < lo


def test_ground_truth_lands_at_its_loc_scale_above_the_reconstruction(
    addon, helpers, tmp_path: Path
) -> None:
    scene_export = _module(addon)
    a, b = _two_bundles(helpers, tmp_path)
    verts = _with_ground_truth(helpers, tmp_path, a, loc=(0.2, -0.1, 0.3), scale=0.9)
    png = tmp_path / "gt.png"
    info = scene_export.export_scene([a, b], png_path=png, resolution=(192, 108))
    assert info["ground_truth"] == ["ground truth chair/a"]
    assert (
        len(info["warnings"]) == 1 and "ground truth not found" in info["warnings"][0]
    )  # b has none
    gcoll = bpy.data.collections["ground truth chair/a"]
    (gt,) = [o for o in gcoll.objects if o.type == "MESH"]
    (gplace,) = [o for o in gcoll.objects if o.type == "EMPTY"]
    assert [
        o.type for o in gcoll.objects if o.type == "CAMERA"
    ] == []  # the bundle brings the cameras
    T = np.array(gplace.matrix_world)
    assert np.allclose(T[:3, :3], np.eye(3))
    offset = T[:3, 3]
    expected = verts * 0.9 + np.array([0.2, -0.1, 0.3]) + offset
    got = _world_points(gt)
    assert np.allclose(got.min(axis=0), expected.min(axis=0), atol=1e-5)
    assert np.allclose(got.max(axis=0), expected.max(axis=0), atol=1e-5)
    # it hangs under the reconstruction's Empty, one row up: same column, above the mesh
    place = bpy.data.objects[f"{info['collections'][0]} place"]
    assert gplace.parent == place
    recon = next(
        o for o in bpy.data.collections[info["collections"][0]].objects if o.type == "MESH"
    )
    rp = _world_points(recon)
    assert np.allclose(offset[:2], info["offsets"][0][:2], atol=1e-6)
    assert got[:, 2].min() > rp[:, 2].max()
    assert tuple(gt.color) != tuple(recon.color)
    labels = [o.name for o in bpy.data.objects if o.type == "FONT"]
    assert sorted(labels) == sorted(
        [
            f"{info['collections'][0]} label",
            f"{info['collections'][1]} label",
            "ground truth chair/a label",
        ]
    )
    _picture_checks(png, (192, 108), ground_truth=True)


def test_empty_reconstruction_still_makes_a_picture(addon, helpers, tmp_path: Path) -> None:
    scene_export = _module(addon)
    b = helpers.make_bundle(
        tmp_path / "e", helpers.random_views(np.random.default_rng(2), 5, 40, 30)
    )
    helpers.write_mesh(b / "mesh.ply", np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    _with_ground_truth(helpers, tmp_path, b)
    png = tmp_path / "empty.png"
    info = scene_export.export_scene([b], png_path=png, resolution=(160, 120))
    assert (
        info["meshes"] == 0
        and info["cameras"] == 5
        and info["ground_truth"] == ["ground truth chair/e"]
    )
    assert any("empty" in w for w in info["warnings"])
    assert "(empty)" in bpy.data.objects[f"{info['collections'][0]} label"].data.body
    _picture_checks(png, (160, 120), mesh=False, ground_truth=True)


def test_fit_view_frames_every_point_tightly(addon) -> None:
    from datagen import conventions as cv

    scene_export = _module(addon)
    pts = np.random.default_rng(4).uniform(-1, 1, (200, 3)) * np.array([4.0, 0.5, 1.0]) + np.array(
        [3.0, 0.2, 0.5]
    )
    W, H = 320, 180
    c2w, _, (near, far) = scene_export.fit_view(pts, scene_export.ROW_VIEW, 35.0, W / H, margin=1.0)
    uv, z = cv.project(pts, cv.K_from_fov(35.0, W, H), c2w)
    assert (z > 0).all() and near == pytest.approx(z.min()) and far == pytest.approx(z.max())
    assert (uv >= -1e-6).all() and (uv[:, 0] <= W + 1e-6).all() and (uv[:, 1] <= H + 1e-6).all()
    # tight and (about) centred: the binding axis (here the width) is filled edge to edge
    assert uv[:, 0].min() == pytest.approx(0, abs=1e-3) and uv[:, 0].max() == pytest.approx(
        W, abs=1e-3
    )
    assert uv[:, 1].min() == pytest.approx(H - uv[:, 1].max(), abs=0.01 * H)


def test_command_line_flags(addon) -> None:
    parser = _module(addon).build_parser()
    args = parser.parse_args(["b1", "b2"])
    assert (args.layout, args.ground_truth) == ("row", True)
    args = parser.parse_args(["b1", "--layout", "stack", "--no-ground-truth"])
    assert (args.bundles, args.layout, args.ground_truth) == (["b1"], "stack", False)
    assert parser.parse_args(["b1", "--no-ground-truth", "--ground-truth"]).ground_truth is True
    with pytest.raises(SystemExit):
        parser.parse_args(["b1", "--layout", "grid"])


@pytest.mark.parametrize("fresh", [False, True])
def test_bad_input_leaves_the_scene_unchanged(addon, helpers, tmp_path: Path, fresh: bool) -> None:
    scene_export = _module(addon)
    good = _two_bundles(helpers, tmp_path)[0]
    bpy.context.scene.collection.children.link(bpy.data.collections.new("user collection"))
    before = helpers.scene_fingerprint()
    with pytest.raises(ValueError, match=r"nope.*bundle\.json: file is missing"):
        scene_export.export_scene([good, tmp_path / "nope"], fresh=fresh)
    with pytest.raises(ValueError, match="layout must be one of"):
        scene_export.export_scene([good], layout="grid", fresh=fresh)
    assert helpers.scene_fingerprint() == before


def test_failure_while_building_rolls_back(addon, helpers, tmp_path: Path, monkeypatch) -> None:
    """A failure after the bundles were imported (here: while lighting the overview) leaves
    nothing of them behind either."""
    scene_export = _module(addon)
    bundles = _two_bundles(helpers, tmp_path)
    before = helpers.scene_fingerprint()

    def boom(*a, **kw):
        raise RuntimeError("late failure")

    monkeypatch.setattr(scene_export, "_add_lighting", boom)
    with pytest.raises(RuntimeError, match="late failure"):
        scene_export.export_scene(bundles, fresh=False)
    assert helpers.scene_fingerprint() == before
