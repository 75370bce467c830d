"""Importers, through the installed extension's operators: every imported camera reproduces the
file's K and c2w (Blender's own world_to_camera_view agrees with datagen.conventions.project to
1e-3 px), and each foreign format lands where its published convention says."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector

from datagen import conventions as cv
from datagen.dataset import PointCloud, write_cameras, write_pointcloud

TOL_PX = 1e-3


def blender_project(cam_obj, points: np.ndarray) -> np.ndarray:
    """Pixels where Blender's own projection puts ``points`` for this camera and the scene's
    render settings."""
    scene = bpy.context.scene
    r = scene.render
    W = int(r.resolution_x * r.resolution_percentage / 100)
    H = int(r.resolution_y * r.resolution_percentage / 100)
    ndc = np.array(
        [tuple(world_to_camera_view(scene, cam_obj, Vector(p.tolist()))) for p in points]
    )
    return cv.blender_ndc_to_pixels(ndc[:, :2], W, H)


def points_in_view(K, c2w, W, H, rng, n=40) -> np.ndarray:
    uv = rng.uniform([0, 0], [W, H], (n, 2))
    depth = rng.uniform(0.3, 6.0, n)
    pc = (np.linalg.inv(K) @ np.c_[uv, np.ones(n)].T * depth).T
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def assert_reproduces(cam_obj, K, c2w, W, H, rng, world_of=lambda p: p) -> None:
    """``world_of`` maps the file's world points into the Blender world (up axis / scale)."""
    pts = points_in_view(K, c2w, W, H, rng)
    ours, z = cv.project(pts, K, c2w)
    assert np.all(z > 0)
    theirs = blender_project(cam_obj, world_of(pts))
    err = np.abs(theirs - ours).max()
    assert err < TOL_PX, f"{cam_obj.name}: {err:.2e} px"


def cams_of(collection) -> list:
    return sorted((o for o in collection.all_objects if o.type == "CAMERA"), key=lambda o: o.name)


@pytest.mark.parametrize(
    ("W", "H", "par"),
    [(64, 48, 1.0), (30, 50, 1.0), (40, 40, 1.25), (36, 60, 0.8)],
    ids=["landscape", "portrait", "square-par", "portrait-par"],
)
def test_bundle_cameras_reproduce_K_and_c2w(
    addon, helpers, tmp_path: Path, W: int, H: int, par: float
) -> None:
    rng = np.random.default_rng(W * 1000 + H)
    views = helpers.random_views(rng, 5, W, H, par=par)
    bundle = helpers.make_bundle(tmp_path / "bundle", views)
    assert bpy.ops.ns.import_bundle(filepath=str(bundle / "bundle.json")) == {"FINISHED"}
    (coll,) = [c for c in bpy.context.scene.collection.children]
    cams = cams_of(coll)
    assert len(cams) == len(views)
    meshes = [o for o in coll.all_objects if o.type == "MESH"]
    assert len(meshes) == 1 and len(meshes[0].data.polygons) > 0
    r = bpy.context.scene.render
    assert (r.resolution_x, r.resolution_y, r.resolution_percentage) == (W, H, 100)
    for cam, v in zip(cams, views, strict=True):
        assert cam.data.sensor_fit == "HORIZONTAL"  # explicit, never AUTO
        assert_reproduces(cam, v.K, v.c2w, W, H, rng)
        np.testing.assert_allclose(
            np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-6
        )
        np.testing.assert_allclose(np.array(cam["ns_K"]).reshape(3, 3), v.K)
        # frusta sized to the scene: the box is ~1.2 across, cameras 1.5-3 away
        assert 0.05 < cam.data.display_size < 0.6


def test_bundle_up_axis_and_scale(addon, helpers, tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    views = helpers.random_views(rng, 3, 48, 32)
    bundle = helpers.make_bundle(tmp_path / "b", views)
    bpy.ops.ns.import_bundle(filepath=str(bundle), up_axis="Y", scale=2.5)
    coll = bpy.context.scene.collection.children[0]
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # file +Y -> Blender +Z

    def world_of(p):
        return 2.5 * p @ R.T

    for cam, v in zip(cams_of(coll), views, strict=True):
        assert_reproduces(cam, v.K, v.c2w, 48, 32, rng, world_of)
    (mesh,) = [o for o in coll.all_objects if o.type == "MESH"]
    # box extents (1, 0.6, 0.4) along file x, y, z -> Blender x, z, y, times 2.5
    M = np.array(mesh.matrix_world)
    co = np.array([tuple(v.co) for v in mesh.data.vertices]) @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose(co.max(axis=0) - co.min(axis=0), [2.5, 1.0, 1.5], atol=1e-5)


def test_bundle_python_api_returns_objects(addon, helpers, tmp_path: Path) -> None:
    views = helpers.random_views(np.random.default_rng(1), 4, 32, 24, rgb=True)
    bundle = helpers.make_bundle(tmp_path / "b", views, images=True)
    importers = __import__(f"{addon.__name__}.importers", fromlist=["x"])
    res = importers.import_bundle(
        bundle, bpy.context, importers.ImportOptions(images="PLANE", renderable_frusta=True)
    )
    assert len(res.cameras) == 4 and len(res.meshes) == 1
    planes = [o for o in res.objects if o.name.endswith(" image")]
    assert len(planes) == 4 and all(p.parent in res.cameras for p in planes)
    assert any(o.name.endswith(" frusta") and o.modifiers for o in res.objects)
    assert {o.name for o in res.objects} <= {o.name for o in res.collection.all_objects}
    # the plane fills the drawn frame: its corners project onto the image corners
    cam, plane = res.cameras[0], planes[0]
    bpy.context.view_layer.update()
    corners = np.array([tuple(plane.matrix_world @ v.co) for v in plane.data.vertices])
    px = blender_project(cam, corners)
    expect = {(0.0, 0.0), (32.0, 0.0), (32.0, 24.0), (0.0, 24.0)}
    assert {tuple(np.round(p, 3)) for p in px} == expect
    assert len(bpy.data.images) == 4  # one per view's file


def test_dataset_instance_with_loc_scale_and_background_images(
    addon, helpers, tmp_path: Path
) -> None:
    rng = np.random.default_rng(3)
    inst = tmp_path / "ds" / "chair" / "000000"
    views = helpers.random_views(rng, 3, 40, 30, rgb=True)
    write_cameras(inst / "cameras.json", views)
    for v in views:
        helpers.write_png(inst / v.rgb, 40, 30)
    helpers.write_mesh(inst / "mesh.ply")
    loc, scale = np.array([0.5, -0.25, 1.0], np.float32), 2.0
    write_pointcloud(
        inst / "pointcloud.npz",
        PointCloud(np.zeros((4, 3)), np.tile([0, 0, 1.0], (4, 1)), loc, scale),
    )
    assert bpy.ops.ns.import_dataset_instance(directory=str(inst), images="BACKGROUND") == {
        "FINISHED"
    }
    coll = bpy.context.scene.collection.children[0]
    assert coll.name.startswith("chair/000000")
    (mesh,) = [o for o in coll.all_objects if o.type == "MESH"]
    np.testing.assert_allclose(np.array(mesh.matrix_world)[:3, 3], loc, atol=1e-6)
    np.testing.assert_allclose(
        np.array(mesh.dimensions), np.array([1.0, 0.6, 0.4]) * scale, atol=1e-5
    )
    for cam, v in zip(cams_of(coll), views, strict=True):
        assert_reproduces(cam, v.K, v.c2w, 40, 30, rng)
        assert cam.data.show_background_images
        (bg,) = cam.data.background_images
        assert Path(bg.image.filepath).resolve() == (inst / v.rgb).resolve()
        assert tuple(bg.image.size) == (40, 30)


def _nerf_frames(rng, n, images_dir: str | None) -> tuple[list[dict], list[np.ndarray]]:
    frames, mws = [], []
    for i in range(n):
        eye = rng.normal(size=3)
        eye = eye / np.linalg.norm(eye) * 4.0
        mw = cv.c2w_to_matrix_world(cv.look_at(eye, np.zeros(3)))
        mws.append(mw)
        fr = {"transform_matrix": mw.tolist(), "rotation": 0.0}
        if images_dir is not None:
            fr["file_path"] = f"./{images_dir}/r_{i}"  # NeRF synthetic: no extension
        frames.append(fr)
    return frames, mws


def test_nerf_synthetic_camera_angle_x(addon, helpers, tmp_path: Path) -> None:
    """Original NeRF synthetic layout: camera_angle_x only, size from the images."""
    rng = np.random.default_rng(4)
    root = tmp_path / "lego"
    frames, mws = _nerf_frames(rng, 3, "train")
    for i in range(3):
        helpers.write_png(root / "train" / f"r_{i}.png", 50, 40)
    angle = 0.6911112070083618  # the lego scene's
    (root / "transforms_train.json").write_text(
        json.dumps({"camera_angle_x": angle, "frames": frames})
    )
    assert bpy.ops.ns.import_nerf(filepath=str(root / "transforms_train.json"), images="PLANE") == {
        "FINISHED"
    }
    coll = bpy.context.scene.collection.children[0]
    cams = cams_of(coll)
    assert len(cams) == 3
    fx = 0.5 * 50 / math.tan(0.5 * angle)
    K = np.array([[fx, 0, 25.0], [0, fx, 20.0], [0, 0, 1]])
    for cam in cams:
        i = int(cam.name.rsplit("_", 1)[1])
        np.testing.assert_allclose(
            np.array(cam.matrix_world), mws[i], atol=1e-6
        )  # matrix_world as is
        assert_reproduces(cam, K, cv.matrix_world_to_c2w(mws[i]), 50, 40, rng)


def test_nerf_folder_with_splits_and_explicit_intrinsics(addon, tmp_path: Path) -> None:
    """nerfstudio-style fl_x/fl_y/cx/cy/w/h, a folder with two split files (no images)."""
    rng = np.random.default_rng(5)
    intr = {"fl_x": 70.0, "fl_y": 56.0, "cx": 33.0, "cy": 21.5, "w": 64, "h": 40}
    all_mws = {}
    for split in ("train", "test"):
        frames, mws = _nerf_frames(rng, 2, None)
        all_mws[split] = mws
        (tmp_path / f"transforms_{split}.json").write_text(json.dumps({**intr, "frames": frames}))
    assert bpy.ops.ns.import_nerf(filepath=str(tmp_path)) == {"FINISHED"}
    coll = bpy.context.scene.collection.children[0]
    assert sorted(c.name.rsplit(" ", 1)[1] for c in coll.children) == ["test", "train"]
    K = np.array([[70.0, 0, 33.0], [0, 56.0, 21.5], [0, 0, 1]])
    assert bpy.context.scene.render.pixel_aspect_x != bpy.context.scene.render.pixel_aspect_y
    for sub in coll.children:
        split = sub.name.rsplit(" ", 1)[1]
        cams = cams_of(sub)
        assert len(cams) == 2
        for cam in cams:
            i = int(cam.name.rsplit("_", 1)[1])
            assert_reproduces(cam, K, cv.matrix_world_to_c2w(all_mws[split][i]), 64, 40, rng)


def test_srn_folder_integer_pixel_centres(addon, helpers, tmp_path: Path) -> None:
    """SRN: OpenCV c2w in pose/*.txt; intrinsics.txt with integer pixel centres, given for
    another resolution than the images (rescaled, as SRN's loaders do)."""
    rng = np.random.default_rng(6)
    root = tmp_path / "srn" / "1a2b3c"
    (root / "pose").mkdir(parents=True)
    # intrinsics for 64x64; images are 32x32
    f, cx_int, cy_int = 70.0, 31.5, 30.5
    (root / "intrinsics.txt").write_text(f"{f} {cx_int} {cy_int} 0.\n0. 0. 0.\n1.\n64 64\n")
    c2ws = []
    for i in range(3):
        eye = rng.normal(size=3)
        c2w = cv.look_at(eye / np.linalg.norm(eye) * 1.5, np.zeros(3))
        c2ws.append(c2w)
        (root / "pose" / f"{i:06d}.txt").write_text(
            " ".join(f"{x:.17g}" for x in c2w.reshape(-1)) + "\n"
        )
        helpers.write_png(root / "rgb" / f"{i:06d}.png", 32, 32)
    assert bpy.ops.ns.import_srn(directory=str(root), images="BACKGROUND") == {"FINISHED"}
    coll = bpy.context.scene.collection.children[0]
    K64 = cv.K_from_integer_centres(np.array([[f, 0, cx_int], [0, f, cy_int], [0, 0, 1.0]]))
    K32 = np.diag([0.5, 0.5, 1.0]) @ K64
    assert bpy.context.scene.render.resolution_x == 32
    for cam, c2w in zip(cams_of(coll), c2ws, strict=True):
        assert_reproduces(cam, K32, c2w, 32, 32, rng)
        assert cam.data.background_images[0].image is not None


def test_importers_leave_active_collection_and_selection(addon, helpers, tmp_path: Path) -> None:
    keep = bpy.data.collections.new("user stuff")
    bpy.context.scene.collection.children.link(keep)
    bundle = helpers.make_bundle(
        tmp_path / "b", helpers.random_views(np.random.default_rng(2), 2, 16, 16)
    )
    layer = bpy.context.view_layer.layer_collection.children["user stuff"]
    bpy.context.view_layer.active_layer_collection = layer
    bpy.ops.ns.import_bundle(filepath=str(bundle))
    assert bpy.context.view_layer.active_layer_collection.name == "user stuff"
    assert len(keep.objects) == 0  # the importer's objects went into the new collection only


@pytest.mark.parametrize("kind", ["mesh_obj", "mesh_glb"])
def test_bundle_textured_mesh_lands_in_the_world_frame(
    addon, helpers, tmp_path: Path, kind: str
) -> None:
    """core's textured export (trimesh, world coordinates as is) imports in the same place as
    mesh.ply, whichever file; the glTF importer's Y-up turn is undone."""
    import trimesh

    from datagen.bundle import bundle_json, write_bundle_json

    views = helpers.random_views(np.random.default_rng(8), 2, 32, 32)
    root = helpers.make_bundle(tmp_path / "b", views)
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    box.apply_translation([0.2, 0.3, 0.5])
    rel = "mesh.obj" if kind == "mesh_obj" else "mesh.glb"
    box.export(root / rel)
    doc = json.loads((root / "bundle.json").read_text())
    doc["files"][kind] = rel
    write_bundle_json(
        root,
        bundle_json(
            **{
                k: doc[k]
                for k in ("method", "files", "source", "config", "metrics", "versions", "seed")
            }
        ),
    )
    bpy.ops.ns.import_bundle(filepath=str(root), textured=True)
    coll = bpy.context.scene.collection.children[0]
    meshes = [o for o in coll.all_objects if o.type == "MESH"]
    assert meshes
    bpy.context.view_layer.update()
    co = np.vstack(
        [np.array([tuple(o.matrix_world @ v.co) for v in o.data.vertices]) for o in meshes]
    )
    np.testing.assert_allclose(co.min(axis=0), [-0.3, 0.0, 0.3], atol=1e-5)
    np.testing.assert_allclose(co.max(axis=0), [0.7, 0.6, 0.7], atol=1e-5)


def test_bundle_images_come_from_the_source_instance(addon, helpers, tmp_path: Path) -> None:
    """core's bundles list their views without image paths; the images are the source
    instance's (bundle.json source.dataset / source.instance)."""
    from datagen.bundle import bundle_json, write_bundle_json

    rng = np.random.default_rng(9)
    views = helpers.random_views(rng, 3, 24, 16, rgb=True)
    inst = tmp_path / "ds" / "chair" / "000004"
    write_cameras(inst / "cameras.json", views)
    for v in views:
        helpers.write_png(inst / v.rgb, 24, 16)
    bare = [dataclasses.replace(v, rgb=None) for v in views]
    root = helpers.make_bundle(tmp_path / "bundle", bare)
    doc = json.loads((root / "bundle.json").read_text())
    doc["source"] = {"dataset": str(tmp_path / "ds"), "instance": "chair/000004"}
    write_bundle_json(
        root,
        bundle_json(
            **{
                k: doc[k]
                for k in ("method", "files", "source", "config", "metrics", "versions", "seed")
            }
        ),
    )
    bpy.ops.ns.import_bundle(filepath=str(root), images="BACKGROUND")
    cams = cams_of(bpy.context.scene.collection.children[0])
    assert len(cams) == 3
    for cam, v in zip(cams, views, strict=True):
        assert (
            Path(cam.data.background_images[0].image.filepath).resolve() == (inst / v.rgb).resolve()
        )


def test_an_image_methods_bundle_shows_its_rendered_views_on_their_cameras(
    addon, helpers, tmp_path: Path
) -> None:
    """Issue 12: an SRN bundle's rendered views (views/000001.png, ...) are the images on their
    cameras; a view it did not render (a few-shot fit's input, view 0) keeps none."""
    from datagen.bundle import bundle_json, write_bundle_json

    views = helpers.random_views(np.random.default_rng(21), 3, 20, 16)
    root = helpers.make_bundle(tmp_path / "srn", views, method="srn")
    files = json.loads((root / "bundle.json").read_text())["files"]
    for i in (1, 2):
        helpers.write_png(root / "views" / f"{i:06d}.png", 20, 16)
        files[f"view_{i:06d}"] = f"views/{i:06d}.png"
    helpers.write_png(root / "views" / "marcher_steps.png", 40, 16)  # not a view: ignored
    files["view_marcher_steps"] = "views/marcher_steps.png"
    write_bundle_json(
        root,
        bundle_json(method="srn", files=files, source={"instance": "chair/000000"}, config={},
                    metrics={}, versions={}, seed=0),
    )  # fmt: skip
    assert bpy.ops.ns.import_bundle(filepath=str(root), images="BACKGROUND") == {"FINISHED"}
    cams = cams_of(bpy.context.scene.collection.children[0])
    assert len(cams) == 3
    assert len(cams[0].data.background_images) == 0
    for i in (1, 2):
        image = cams[i].data.background_images[0].image
        assert Path(image.filepath).resolve() == (root / "views" / f"{i:06d}.png").resolve()


def test_empty_reconstruction_imports_the_cameras_with_a_warning(
    addon, helpers, tmp_path: Path
) -> None:
    """core writes a 0-vertex mesh.ply when nothing crosses the threshold; that is a valid bundle."""
    views = helpers.random_views(np.random.default_rng(12), 2, 16, 16)
    root = helpers.make_bundle(tmp_path / "b", views)
    (root / "mesh.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    )
    importers = __import__(f"{addon.__name__}.importers", fromlist=["x"])
    res = importers.import_bundle(root, bpy.context)
    assert len(res.cameras) == 2 and res.meshes == []
    assert any("0 vertices" in w for w in res.warnings)
    assert bpy.ops.ns.import_bundle(filepath=str(root)) == {"FINISHED"}


# ----------------------------------------------------------------------------------------------
# Our own NeRF exports come back onto their dataset; BlenderNeRF's files as Blender renders them


def _nerf_source(root: Path) -> list:
    """A one-instance dataset (written by datagen's instance writer) whose views sit 1.5-3 m away:
    the synthetic NeRF export scales it into 2-6 m."""
    from datagen import dataset as ds
    from datagen.writers import InstanceWriter, new_instance

    rng = np.random.default_rng(21)
    manifest = ds.new_manifest(
        seed=0, settings={}, classes=["ball"], generator_version="t", blender_version=None
    )
    K = cv.K_from_fov(45, 32, 24)
    with new_instance(root / "ball" / "000000") as w:
        w.write_params({})
        w.write_mesh(np.eye(3), [[0, 1, 2]])
        w.write_pointcloud(
            PointCloud(np.zeros((3, 3)), np.tile([0, 0, 1.0], (3, 1)), [0.2, 0.1, 0.3], 0.8)
        )
        for i in range(6):
            eye = rng.normal(size=3)
            eye = eye / np.linalg.norm(eye) * rng.uniform(1.5, 2.5) + [0.2, 0.1, 0.3]
            v = InstanceWriter.view(
                i, K, cv.look_at(eye, [0.2, 0.1, 0.3]), 32, 24, 1.0, 3.0, depth=False, normal=False
            )
            w.write_view(v, rgba=np.full((24, 32, 4), 128, np.uint8))
        manifest["instances"]["ball/000000"] = w.finish(seed=0)
    ds.atomic_write_json(root / ds.MANIFEST, manifest)
    return ds.Dataset(root).instance("ball/000000").views()


@pytest.mark.parametrize("up_axis", ["z", "y"])
@pytest.mark.parametrize("which", ["transforms_train.json", "folder"])
def test_nerf_export_lines_up_with_its_dataset(
    addon, tmp_path: Path, up_axis: str, which: str
) -> None:
    """export world = scene_scale * (up-axis rotation @ dataset world): the importer divides the
    scale out and turns the up axis back, so each camera is the dataset's camera."""
    from datagen.exporters import export

    views = _nerf_source(tmp_path / "ds")
    out = export(tmp_path / "ds", "nerf", tmp_path / "nerf", up_axis=up_axis)
    scene_dir = out / "ball" / "000000"
    meta = json.loads((scene_dir / "transforms.json").read_text())["neural_scenes"]
    assert meta["scene_scale"] > 1.2 and meta["up_axis"] == up_axis  # really scaled (and turned)
    path = scene_dir / "transforms_train.json" if which != "folder" else scene_dir
    assert bpy.ops.ns.import_nerf(filepath=str(path), images="BACKGROUND") == {"FINISHED"}
    coll = bpy.context.scene.collection.children[0]
    cams = cams_of(coll)
    assert len(cams) == (len(views) if which == "folder" else 4)  # all frames, or the train split
    rng = np.random.default_rng(0)
    for cam in cams:
        i = int(cam.name.rsplit("r_", 1)[1].split(".")[0])
        v = views[i]
        np.testing.assert_allclose(
            np.array(cam.matrix_world), cv.c2w_to_matrix_world(v.c2w), atol=1e-6
        )
        assert_reproduces(cam, v.K, v.c2w, v.width, v.height, rng)


def _blendernerf_frame(scene, cam_obj) -> dict:
    """What BlenderNeRF's get_camera_intrinsics and get_camera_extrinsics write for a landscape
    camera with AUTO fit: sizes as resolution x percentage / 100 *unrounded*, fl from that width,
    the principal point at its centre, and matrix_world as it is (scale included)."""
    r, cam = scene.render, cam_obj.data
    w = r.resolution_x * r.resolution_percentage / 100
    h = r.resolution_y * r.resolution_percentage / 100
    fl = cam.lens / cam.sensor_width * w
    return {"camera_angle_x": cam.angle_x, "fl_x": fl, "fl_y": fl * r.pixel_aspect_x / r.pixel_aspect_y,
            "cx": w / 2, "cy": h / 2, "w": w, "h": h, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "frames": [{"file_path": "train/0001.png", "transform_matrix": [list(row) for row in cam_obj.matrix_world]}]}  # fmt: skip


@pytest.mark.parametrize("percentage", [33, 50])
def test_blendernerf_fractional_size_and_scaled_camera(
    addon, tmp_path: Path, percentage: int
) -> None:
    """Accepted as Blender renders them: w x h = 1920 x 1080 x 33 % = 633.6 x 356.4 becomes the
    633 x 356 pixels Blender renders, with the K the renderer uses (conventions.blender_to_K, which
    test_blender_camera pins to Blender); the camera object's scale (2, 0.5, 1.5) is removed, and
    Blender's own projection through the scaled original agrees with the imported camera."""
    from mathutils import Euler

    scene = bpy.context.scene
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 1920, 1080, percentage
    data = bpy.data.cameras.new("original")
    original = bpy.data.objects.new("original", data)
    scene.collection.objects.link(original)
    data.lens, data.shift_x = 42.0, 0.0
    original.location = (3.0, -4.0, 2.0)
    original.rotation_euler = Euler((1.1, 0.1, 0.6))
    original.scale = (2.0, 0.5, 1.5)
    bpy.context.view_layer.update()
    bc = cv.BlenderCamera(lens=42.0, sensor_width=data.sensor_width, sensor_height=data.sensor_height, sensor_fit="AUTO",
                          resolution_x=1920, resolution_y=1080, resolution_percentage=percentage)  # fmt: skip
    K_render, W, H = cv.blender_to_K(bc)
    rng = np.random.default_rng(percentage)
    pose = np.array(original.matrix_world.normalized())
    pts = points_in_view(K_render, cv.matrix_world_to_c2w(pose), W, H, rng)
    theirs = blender_project(original, pts)  # Blender's view of the scaled camera, before import
    doc = _blendernerf_frame(scene, original)
    path = tmp_path / "transforms_train.json"
    path.write_text(json.dumps(doc))
    importers = __import__(f"{addon.__name__}.importers", fromlist=["x"])
    res = importers.import_nerf_transforms(path, bpy.context)
    (cam,) = res.cameras
    np.testing.assert_allclose(np.array(cam.matrix_world), pose, atol=1e-6)
    assert (r.resolution_x, r.resolution_y, r.resolution_percentage) == (W, H, 100)
    np.testing.assert_allclose(np.array(cam["ns_K"]).reshape(3, 3), K_render, rtol=1e-9, atol=1e-9)
    assert any("camera-object scale" in w and "2, 0.5, 1.5" in w for w in res.warnings), (
        res.warnings
    )
    fractional = [w for w in res.warnings if "not a whole number of pixels" in w]
    if percentage == 33:
        assert (W, H) == (633, 356) and len(fractional) == 1 and "633.6 x 356.4" in fractional[0]
    else:
        assert (W, H) == (960, 540) and not fractional
        # Whole pixels: Blender's world_to_camera_view is the renderer's projection; the imported
        # (unscaled) camera sees what the scaled original saw.
        ours = blender_project(cam, pts)
        assert np.abs(ours - theirs).max() < TOL_PX
    # and through the operator, which reports the warnings
    assert bpy.ops.ns.import_nerf(filepath=str(path)) == {"FINISHED"}
