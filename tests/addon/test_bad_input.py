"""Bad input: an ERROR report naming the file and the problem, CANCELLED, and the scene exactly as
it was (no objects, meshes, cameras, collections, images or materials left; render settings,
active collection unchanged) - also when the failure only shows up halfway through creating."""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
import pytest


@pytest.fixture
def populated(addon, helpers, tmp_path: Path):
    """A scene with the user's own things in it (they must survive a failed import untouched)."""
    coll = bpy.data.collections.new("user collection")
    bpy.context.scene.collection.children.link(coll)
    obj = bpy.data.objects.new("user cube", bpy.data.meshes.new("user cube"))
    coll.objects.link(obj)
    cam = bpy.data.objects.new("user camera", bpy.data.cameras.new("user camera"))
    coll.objects.link(cam)
    bpy.data.images.new("user image", 4, 4)
    r = bpy.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 333, 222, 50
    return helpers.scene_fingerprint()


def _bundle(helpers, root: Path, **kw) -> Path:
    views = helpers.random_views(np.random.default_rng(0), 3, 32, 24, rgb=True)
    return helpers.make_bundle(root, views, **kw)


def _edit_json(path: Path, fn) -> None:
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def case_bundle_not_json(helpers, tmp: Path):
    b = _bundle(helpers, tmp / "b")
    (b / "bundle.json").write_text('{"format_version": 1, "kind": ')
    return "import_bundle", {"filepath": str(b / "bundle.json")}, r"bundle\.json: not valid JSON"


def case_bundle_unknown_version(helpers, tmp: Path):
    b = _bundle(helpers, tmp / "b")
    _edit_json(b / "bundle.json", lambda d: d.update(format_version=99))
    return (
        "import_bundle",
        {"filepath": str(b)},
        r"bundle\.json: format_version 99 is not supported",
    )


def case_bundle_mesh_missing(helpers, tmp: Path):
    b = _bundle(helpers, tmp / "b")
    (b / "mesh.ply").unlink()
    return "import_bundle", {"filepath": str(b)}, r"mesh\.ply: file is missing"


def case_bundle_cameras_not_rigid(helpers, tmp: Path):
    b = _bundle(helpers, tmp / "b")

    def scale_one(d):
        d["views"][2]["c2w"][0][0] *= 2.0

    _edit_json(b / "cameras.json", scale_one)
    return (
        "import_bundle",
        {"filepath": str(b)},
        r"cameras\.json: views\[2\]: c2w is not a rigid transform",
    )


def case_bundle_cameras_unknown_version(helpers, tmp: Path):
    b = _bundle(helpers, tmp / "b")
    _edit_json(b / "cameras.json", lambda d: d.update(format_version=7))
    return (
        "import_bundle",
        {"filepath": str(b)},
        r"cameras\.json: format_version 7 is not supported",
    )


def case_bundle_image_missing(helpers, tmp: Path):
    b = _bundle(helpers, tmp / "b", images=True)
    (b / "rgb" / "000001.png").unlink()
    return (
        "import_bundle",
        {"filepath": str(b), "images": "BACKGROUND"},
        r"000001\.png: image of views\[1\]",
    )


def case_mesh_rejected_by_blender(helpers, tmp: Path):
    """The header looks fine to our check; Blender's importer fails after the collection exists."""
    b = _bundle(helpers, tmp / "b")
    (b / "mesh.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float q\nend_header\n1\n2\n3\n"
    )
    _edit_json(b / "bundle.json", lambda d: None)
    return "import_bundle", {"filepath": str(b)}, r"mesh\.ply: Blender's importer failed"


def case_image_undecodable_halfway(helpers, tmp: Path):
    """Mesh and two cameras with image planes exist when the third image fails to load."""
    b = _bundle(helpers, tmp / "b", images=True)
    (b / "rgb" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n but not really")
    return (
        "import_bundle",
        {"filepath": str(b), "images": "PLANE"},
        r"000002\.png: not a readable image",
    )


def case_instance_no_cameras(helpers, tmp: Path):
    inst = tmp / "ds" / "chair" / "000000"
    helpers.write_mesh(inst / "mesh.ply")
    return "import_dataset_instance", {"directory": str(inst)}, r"cameras\.json: file is missing"


def _nerf(tmp: Path, frames=None, **top) -> Path:
    frames = (
        frames
        if frames is not None
        else [{"file_path": "./r_0", "transform_matrix": np.eye(4).tolist()}]
    )
    path = tmp / "transforms.json"
    path.write_text(json.dumps({"camera_angle_x": 0.7, "w": 20, "h": 10, **top, "frames": frames}))
    return path


def case_nerf_not_json(helpers, tmp: Path):
    p = tmp / "transforms.json"
    p.write_text("{frames: []}")
    return "import_nerf", {"filepath": str(p)}, r"transforms\.json: not valid JSON"


def case_nerf_frame_without_matrix(helpers, tmp: Path):
    frames = [
        {"file_path": "./r_0", "transform_matrix": np.eye(4).tolist()},
        {"file_path": "./r_1"},
    ]
    return (
        "import_nerf",
        {"filepath": str(_nerf(tmp, frames))},
        r"transforms\.json: frames\[1\]\.transform_matrix is missing",
    )


def case_nerf_images_missing(helpers, tmp: Path):
    return (
        "import_nerf",
        {"filepath": str(_nerf(tmp)), "images": "PLANE"},
        r"r_0\.png: image is missing",
    )


def case_nerf_no_size_no_image(helpers, tmp: Path):
    p = tmp / "transforms.json"
    p.write_text(
        json.dumps(
            {
                "camera_angle_x": 0.7,
                "frames": [{"file_path": "./r_0", "transform_matrix": np.eye(4).tolist()}],
            }
        )
    )
    return "import_nerf", {"filepath": str(p)}, r"r_0\.png: frames\[0\]\.: no w/h"


def case_nerf_no_intrinsics(helpers, tmp: Path):
    p = tmp / "transforms.json"
    p.write_text(json.dumps({"w": 8, "h": 8, "frames": [{"transform_matrix": np.eye(4).tolist()}]}))
    return "import_nerf", {"filepath": str(p)}, r"transforms\.json: frames\[0\]\.: no intrinsics"


def case_nerf_mirrored_camera(helpers, tmp: Path):
    """A negative scale is no camera Blender renders (a mirror), scaled or not."""
    T = np.diag([-2.0, 2.0, 2.0, 1.0])
    frames = [{"file_path": "./r_0", "transform_matrix": T.tolist()}]
    return (
        "import_nerf",
        {"filepath": str(_nerf(tmp, frames))},
        (
            r"transforms\.json: frames\[0\]\.transform_matrix: c2w is not a rigid transform .*; "
            r"it is not a scaled camera either: the matrix mirrors"
        ),
    )


def case_nerf_sheared_camera(helpers, tmp: Path):
    """A rotated camera under a non-uniformly scaled parent: its axes are not perpendicular."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, 3.0, 1.0]) @ np.array(
        [[0.8, -0.6, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0]]
    )
    frames = [{"file_path": "./r_0", "transform_matrix": T.tolist()}]
    return (
        "import_nerf",
        {"filepath": str(_nerf(tmp, frames))},
        r"frames\[0\]\.transform_matrix: .*the axes are not perpendicular",
    )


def case_nerf_size_below_a_pixel(helpers, tmp: Path):
    return (
        "import_nerf",
        {"filepath": str(_nerf(tmp, w=0.5))},
        r"transforms\.json: frames\[0\]\.w and h must be at least 1 pixel",
    )


def case_instance_cameras_without_conventions(helpers, tmp: Path):
    """A cameras.json that does not say it follows our conventions is not read as if it did."""
    from datagen.dataset import write_cameras

    inst = tmp / "ds" / "chair" / "000000"
    write_cameras(inst / "cameras.json", helpers.random_views(np.random.default_rng(1), 2, 16, 16))
    _edit_json(inst / "cameras.json", lambda d: d.pop("conventions"))
    return (
        "import_dataset_instance",
        {"directory": str(inst)},
        r"cameras\.json: missing key 'conventions'",
    )


def case_instance_mesh_without_its_frame(helpers, tmp: Path):
    """mesh.ply is canonical; with neither pointcloud.npz nor points.npz nothing places it."""
    from datagen.dataset import write_cameras

    inst = tmp / "ds" / "chair" / "000000"
    write_cameras(inst / "cameras.json", helpers.random_views(np.random.default_rng(1), 2, 16, 16))
    helpers.write_mesh(inst / "mesh.ply")
    return (
        "import_dataset_instance",
        {"directory": str(inst)},
        r"000000: neither pointcloud\.npz nor points\.npz is there",
    )


def case_srn_no_intrinsics(helpers, tmp: Path):
    (tmp / "srn" / "pose").mkdir(parents=True)
    (tmp / "srn" / "pose" / "000000.txt").write_text(" ".join(["0"] * 16))
    return "import_srn", {"directory": str(tmp / "srn")}, r"intrinsics\.txt: file is missing"


def case_srn_short_pose(helpers, tmp: Path):
    root = tmp / "srn"
    (root / "pose").mkdir(parents=True)
    (root / "intrinsics.txt").write_text("50 16 16 0.\n0. 0. 0.\n1.\n32 32\n")
    (root / "pose" / "000000.txt").write_text(" ".join(str(x) for x in np.eye(4).reshape(-1)))
    (root / "pose" / "000001.txt").write_text(" ".join(["1"] * 15))
    return "import_srn", {"directory": str(root)}, r"000001\.txt: expected 16 numbers"


CASES = [f for name, f in sorted(globals().items()) if name.startswith("case_")]


@pytest.mark.parametrize("case", CASES, ids=[c.__name__.removeprefix("case_") for c in CASES])
def test_bad_input_reports_and_leaves_scene_unchanged(
    case, populated, helpers, tmp_path: Path
) -> None:
    op_name, kwargs, message = case(helpers, tmp_path)
    before = helpers.scene_fingerprint()
    assert before == populated
    op = getattr(bpy.ops.ns, op_name)
    # Blender turns the operator's ERROR report into a RuntimeError carrying its text: the user sees
    # exactly this line in the report, not a traceback.
    with pytest.raises(RuntimeError, match=message) as info:
        op(**kwargs)
    assert "Traceback" not in str(info.value)
    assert helpers.scene_fingerprint() == before


def test_halfway_failure_really_was_halfway(addon, helpers, tmp_path: Path) -> None:
    """Guard for the rollback test above: without rollback the late failure would leave objects
    (the importer got as far as creating the mesh and cameras)."""
    importers = __import__(f"{addon.__name__}.importers", fromlist=["x"])
    b = _bundle(helpers, tmp_path / "b", images=True)
    (b / "rgb" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n but not really")
    created = []
    real = importers.create_cameras

    def spy(context, views, collection, *a, **kw):
        created.append(len(bpy.data.objects))
        return real(context, views, collection, *a, **kw)

    importers.create_cameras = spy
    try:
        with pytest.raises(importers.InputError):
            importers.import_bundle(b, bpy.context, importers.ImportOptions(images="PLANE"))
    finally:
        importers.create_cameras = real
    assert created and created[0] >= 1  # the mesh existed before the cameras started
    assert (
        len(bpy.data.objects) == 0 and len(bpy.data.collections) == 0 and len(bpy.data.images) == 0
    )
