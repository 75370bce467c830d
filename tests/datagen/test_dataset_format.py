"""The dataset reader/writer: round trips, atomic instances, and clear errors on bad input."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from datagen import conventions as cv
from datagen import dataset as ds


def make_dataset(root: Path, n: int = 3) -> ds.Dataset:
    manifest = ds.new_manifest(
        seed=7,
        settings={"views": 2},
        classes=["mug"],
        generator_version="test",
        blender_version=None,
    )
    rng = np.random.default_rng(0)
    for i in range(n):
        iid = f"mug/{i:06d}"
        with ds.atomic_instance_dir(root / iid, ds.is_instance_dir) as tmp:
            ds.atomic_write_json(tmp / ds.PARAMS, {"class": "mug", "seed": i})
            views = [
                ds.View(
                    K=cv.K_from_fov(50, 32, 24),
                    c2w=cv.look_at([2, 0, 1], [0, 0, 0]),
                    width=32,
                    height=24,
                )
            ]
            ds.write_cameras(tmp / ds.CAMERAS, views)
            pts = rng.uniform(-0.55, 0.55, (1000, 3)).astype(np.float32)
            ds.write_points(tmp / ds.POINTS, ds.Points(pts, np.linalg.norm(pts, axis=1) < 0.4))
            nrm = rng.normal(size=(500, 3)).astype(np.float32)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            ds.write_pointcloud(tmp / ds.POINTCLOUD, ds.PointCloud(0.4 * nrm, nrm))
        manifest["instances"][iid] = {"seed": i, "status": "complete"}
    ds.atomic_write_json(root / ds.MANIFEST, manifest)
    ds.write_splits(root, ds.assign_splits(list(manifest["instances"]), seed=7))
    return ds.Dataset(root)


def test_round_trip(tmp_path: Path) -> None:
    d = make_dataset(tmp_path)
    assert d.instance_ids() == ["mug/000000", "mug/000001", "mug/000002"]
    assert sorted(d.split("train") + d.split("val") + d.split("test")) == d.instance_ids()
    inst = d.instance("mug/000001")
    p = inst.load_points()
    assert p.points.shape == (1000, 3) and p.occupancies.dtype == bool
    np.testing.assert_array_equal(p.occupancies, np.linalg.norm(p.points, axis=1) < 0.4)
    # The on-disk layout is the Occupancy Networks one: occupancies bit-packed.
    with np.load(inst.path(ds.POINTS)) as z:
        assert z["occupancies"].dtype == np.uint8 and z["occupancies"].shape == (125,)
    pc = inst.load_pointcloud()
    assert pc.points.shape == pc.normals.shape == (500, 3)
    (view,) = inst.views()
    assert view.width == 32 and np.allclose(view.K, cv.K_from_fov(50, 32, 24))


def test_points_npz_with_odd_count_round_trips(tmp_path: Path) -> None:
    pts = np.random.default_rng(1).normal(size=(13, 3)).astype(np.float32)
    occ = pts[:, 0] > 0
    ds.write_points(tmp_path / "p.npz", ds.Points(pts, occ, np.array([1, 2, 3]), 2.5))
    back = ds.read_points(tmp_path / "p.npz")
    np.testing.assert_array_equal(back.occupancies, occ)
    assert back.scale == 2.5 and back.loc.tolist() == [1, 2, 3]


def _ours(path: Path) -> bool:
    return (path / "v").is_file()


def test_atomic_instance_dir_leaves_nothing_on_error(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), ds.atomic_instance_dir(tmp_path / "c" / "i", _ours) as tmp:
        (tmp / "half.txt").write_text("x")
        raise RuntimeError("boom")
    assert not (tmp_path / "c" / "i").exists()
    assert list((tmp_path / "c").iterdir()) == []


def test_atomic_instance_dir_survives_sigkill(tmp_path: Path) -> None:
    """A process killed mid-write leaves only a .tmp-* sibling, which the next run removes."""
    code = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).parents[2])!r})
        from datagen import dataset as ds
        with ds.atomic_instance_dir({str(tmp_path / "c" / "i")!r}, lambda p: True) as tmp:
            (tmp / "a.txt").write_text("partial")
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", code])
    assert proc.returncode == -signal.SIGKILL
    assert not (tmp_path / "c" / "i").exists()
    leftovers = ds.remove_stale_temporaries(tmp_path)
    assert len(leftovers) == 1 and leftovers[0].name.startswith(ds.TMP_PREFIX)
    assert list((tmp_path / "c").iterdir()) == []


def test_existing_instance_replaced_only_when_new_one_completes(tmp_path: Path) -> None:
    final = tmp_path / "c" / "i"
    with ds.atomic_instance_dir(final, _ours) as tmp:
        (tmp / "v").write_text("1")
    with pytest.raises(KeyboardInterrupt), ds.atomic_instance_dir(final, _ours) as tmp:
        (tmp / "v").write_text("2")
        raise KeyboardInterrupt
    assert (final / "v").read_text() == "1"
    with ds.atomic_instance_dir(final, _ours) as tmp:
        (tmp / "v").write_text("3")
    assert (final / "v").read_text() == "3"
    assert sorted(p.name for p in final.parent.iterdir()) == ["i"]


# --- bad input: one clear error naming the file and the problem -------------------------------


def test_malformed_manifest(tmp_path: Path) -> None:
    make_dataset(tmp_path, 1)
    (tmp_path / "manifest.json").write_text('{"format_version": 1, "seed": ')
    with pytest.raises(ds.DatasetError) as e:
        ds.Dataset(tmp_path)
    assert str(tmp_path / "manifest.json") in str(e.value) and "not valid JSON" in str(e.value)


def test_manifest_missing_key(tmp_path: Path) -> None:
    make_dataset(tmp_path, 1)
    doc = json.loads((tmp_path / "manifest.json").read_text())
    del doc["settings"]
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(ds.DatasetError, match=r"manifest\.json: missing key 'settings'"):
        ds.Dataset(tmp_path)


def test_unknown_format_version(tmp_path: Path) -> None:
    make_dataset(tmp_path, 1)
    doc = json.loads((tmp_path / "manifest.json").read_text())
    doc["format_version"] = 99
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(
        ds.DatasetError, match=r"manifest\.json: format_version 99 is not supported"
    ):
        ds.Dataset(tmp_path)


def test_foreign_conventions_rejected(tmp_path: Path) -> None:
    make_dataset(tmp_path, 1)
    doc = json.loads((tmp_path / "manifest.json").read_text())
    doc["conventions"]["depth"] = "ray distance"
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(ds.DatasetError, match=r"conventions\['depth'\]"):
        ds.Dataset(tmp_path)


def test_non_rigid_c2w(tmp_path: Path) -> None:
    d = make_dataset(tmp_path, 1)
    path = tmp_path / "mug/000000/cameras.json"
    doc = json.loads(path.read_text())
    doc["views"][0]["c2w"][0][0] += 2.0
    path.write_text(json.dumps(doc))
    with pytest.raises(ds.DatasetError) as e:
        d.instance("mug/000000").views()
    assert (
        str(path) in str(e.value) and "views[0]" in str(e.value) and "not a rigid" in str(e.value)
    )


@pytest.mark.parametrize("name", [ds.POINTS, ds.POINTCLOUD, ds.CAMERAS])
def test_missing_file(tmp_path: Path, name: str) -> None:
    d = make_dataset(tmp_path, 1)
    inst = d.instance("mug/000000")
    os.unlink(inst.path(name))
    loader = {
        ds.POINTS: inst.load_points,
        ds.POINTCLOUD: inst.load_pointcloud,
        ds.CAMERAS: inst.views,
    }[name]
    with pytest.raises(ds.DatasetError, match=f"{name}: file is missing"):
        loader()


def test_missing_instance_directory(tmp_path: Path) -> None:
    import shutil

    d = make_dataset(tmp_path, 2)
    shutil.rmtree(tmp_path / "mug/000001")
    with pytest.raises(ds.DatasetError, match="instance directory is missing"):
        d.instance("mug/000001")


def test_corrupt_npz_and_nan_points(tmp_path: Path) -> None:
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ds.DatasetError, match=r"bad\.npz: not a readable \.npz"):
        ds.read_points(tmp_path / "bad.npz")
    pts = np.full((4, 3), np.nan, np.float32)
    ds.write_pointcloud(tmp_path / "nan.npz", ds.PointCloud(pts, pts))
    with pytest.raises(ds.DatasetError, match="NaN"):
        ds.read_pointcloud(tmp_path / "nan.npz")


def test_missing_dataset_directory(tmp_path: Path) -> None:
    with pytest.raises(ds.DatasetError, match="does not exist"):
        ds.Dataset(tmp_path / "nope")


def test_split_naming_unknown_instance(tmp_path: Path) -> None:
    d = make_dataset(tmp_path, 3)
    (tmp_path / "splits" / "train.lst").write_text("mug/999999\n")
    with pytest.raises(ds.DatasetError, match=r"train\.lst: lists 'mug/999999'"):
        d.split("train")


def test_exr_round_trip(tmp_path: Path) -> None:
    depth = np.random.default_rng(0).uniform(0, 5, (7, 9)).astype(np.float32)
    ds.write_depth(tmp_path / "d.exr", depth)
    np.testing.assert_array_equal(ds.read_depth(tmp_path / "d.exr"), depth)
    (tmp_path / "x.exr").write_bytes(b"garbage")
    with pytest.raises(ds.DatasetError, match=r"x\.exr: not a readable OpenEXR"):
        ds.read_depth(tmp_path / "x.exr")


# --- untrusted names, paths and outputs --------------------------------------------------------


@pytest.mark.parametrize("iid", ["chair/000001", "my_class/a.b-c", "C/1"])
def test_safe_instance_ids_pass(iid: str) -> None:
    assert ds.check_instance_id(iid, "manifest.json") == iid


@pytest.mark.parametrize(
    "iid",
    [
        "../x",
        "chair/..",
        "chair/.tmp-x",
        "/etc",
        "chair",
        "a/b/c",
        "a\\b/c",
        "chair/",
        "chair/a b",
        7,
        None,
    ],
)
def test_unsafe_instance_ids_are_refused(iid: object) -> None:
    with pytest.raises(ds.DatasetError, match=r"manifest\.json: instance id"):
        ds.check_instance_id(iid, "manifest.json")


def test_resolve_inside_follows_symlinks(tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    (tmp_path / "outside.png").write_bytes(b"x")
    (root / "in.png").write_bytes(b"y")
    (root / "link.png").symlink_to(tmp_path / "outside.png")
    (root / "sub" / "inner.png").symlink_to(root / "in.png")  # a link that stays inside is fine
    assert ds.resolve_inside(root, "sub/inner.png", root / "f.json") == root / "sub" / "inner.png"
    for bad, message in (
        ("link.png", "outside"),
        ("../outside.png", "must be a relative path"),
        (str(tmp_path / "outside.png"), "must be a relative path"),
    ):
        with pytest.raises(ds.DatasetError, match=message) as e:
            ds.resolve_inside(root, bad, root / "f.json")
        assert str(e.value).startswith(f"{root / 'f.json'}: ")


def test_check_replaceable(tmp_path: Path) -> None:
    ours = tmp_path / "ours"
    ours.mkdir()
    (ours / "v").write_text("1")
    user = tmp_path / "user"
    user.mkdir()
    (user / "x").write_text("mine")
    (tmp_path / "file").write_text("f")
    (tmp_path / "empty").mkdir()
    assert ds.check_replaceable(ours, _ours, "thing") == ours
    assert ds.check_replaceable(tmp_path / "empty", _ours, "thing") == tmp_path / "empty"
    assert ds.check_replaceable(tmp_path / "new", _ours, "thing") == tmp_path / "new"
    with pytest.raises(ds.OutputError, match="exists and is not a thing"):
        ds.check_replaceable(user, _ours, "thing")
    with pytest.raises(ds.OutputError, match="exists and is not a folder"):
        ds.check_replaceable(tmp_path / "file", _ours, "thing")
    with pytest.raises(ds.OutputError, match="is inside the input"):
        ds.check_replaceable(ours / "deeper", _ours, "thing", inputs=(ours,))
    with pytest.raises(ds.OutputError, match="contains the input"):
        ds.check_replaceable(tmp_path, _ours, "thing", inputs=(ours,))
    # The swap itself refuses too, and leaves the user's folder as it was.
    with pytest.raises(ds.OutputError), ds.atomic_instance_dir(user, _ours) as tmp:
        (tmp / "v").write_text("2")
    assert [p.name for p in user.iterdir()] == ["x"] and (user / "x").read_text() == "mine"


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_writes_honour_the_umask(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        ds.atomic_write_bytes(tmp_path / "a" / "f.bin", b"x")
        ds.write_depth(tmp_path / "a" / "d.exr", np.zeros((2, 2), np.float32))
        with ds.atomic_instance_dir(tmp_path / "c" / "i", _ours) as tmp:
            (tmp / "v").write_text("1")
    finally:
        os.umask(old)
    assert (tmp_path / "a" / "f.bin").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "a" / "d.exr").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "c" / "i").stat().st_mode & 0o777 == 0o777 & ~umask


def test_manifest_status_must_be_known(tmp_path: Path) -> None:
    doc = ds.new_manifest(
        seed=0, settings={}, classes=["c"], generator_version="t", blender_version=None
    )
    doc["instances"]["c/000000"] = {"seed": 0, "status": "pending"}
    with pytest.raises(ds.DatasetError, match=r"instances\['c/000000'\].status is 'pending'"):
        ds.validate_manifest(doc, tmp_path / "manifest.json")


# --- the conventions block of cameras.json ----------------------------------------------------


@pytest.mark.parametrize("edit", ["missing", "foreign", "not-a-dict"])
def test_cameras_json_with_foreign_or_missing_conventions_is_refused(
    tmp_path: Path, edit: str
) -> None:
    """docs/CONVENTIONS.md: readers refuse a file whose conventions block differs or is absent."""
    d = make_dataset(tmp_path, 1)
    path = tmp_path / "mug/000000/cameras.json"
    doc = json.loads(path.read_text())
    assert doc["conventions"] == cv.CONVENTIONS  # what write_cameras writes
    if edit == "missing":
        del doc["conventions"]
        message = r"cameras\.json: missing key 'conventions'"
    elif edit == "foreign":
        doc["conventions"]["camera"] = "opengl: x right, y up, -z forward"
        message = r"cameras\.json: conventions\['camera'\] is 'opengl: x right, y up, -z forward', this reader expects"
    else:
        doc["conventions"] = "opencv"
        message = r"cameras\.json: 'conventions' must be dict"
    path.write_text(json.dumps(doc))
    with pytest.raises(ds.DatasetError, match=message) as e:
        d.instance("mug/000000").views()
    assert str(e.value).startswith(str(path))


# --- loc/scale from whichever point file has them ---------------------------------------------


def test_frame_prefers_pointcloud_and_falls_back_to_points(tmp_path: Path) -> None:
    d = make_dataset(tmp_path, 1)
    inst = d.instance("mug/000000")
    pts, nrm = inst.load_pointcloud().points, inst.load_pointcloud().normals
    occ = inst.load_points()
    loc, scale = np.array([0.25, -1.5, 3.0], np.float32), 2.5
    ds.write_pointcloud(inst.path(ds.POINTCLOUD), ds.PointCloud(pts, nrm, loc, scale))
    ds.write_points(inst.path(ds.POINTS), ds.Points(occ.points, occ.occupancies, loc, scale))
    got_loc, got_scale = inst.frame()
    np.testing.assert_array_equal(got_loc, loc)
    assert got_scale == scale and got_loc.dtype == np.float64
    os.unlink(inst.path(ds.POINTCLOUD))  # points.npz alone (an ONet-only instance)
    np.testing.assert_array_equal(inst.frame()[0], loc)
    ds.write_pointcloud(inst.path(ds.POINTCLOUD), ds.PointCloud(pts, nrm, loc, scale))
    os.unlink(inst.path(ds.POINTS))  # pointcloud.npz alone (a "render selection" instance)
    assert inst.frame()[1] == scale
    os.unlink(inst.path(ds.POINTCLOUD))
    with pytest.raises(
        ds.DatasetError, match=r"000000: neither pointcloud\.npz nor points\.npz is there"
    ):
        inst.frame()


def test_frame_files_that_disagree_are_refused(tmp_path: Path) -> None:
    d = make_dataset(tmp_path, 1)
    inst = d.instance("mug/000000")
    p = inst.load_points()
    ds.write_points(inst.path(ds.POINTS), ds.Points(p.points, p.occupancies, np.zeros(3), 1.5))
    with pytest.raises(
        ds.DatasetError,
        match=r"points\.npz: loc \[0\.0, 0\.0, 0\.0\] / scale 1\.5 disagree with pointcloud\.npz's",
    ):
        inst.frame()
    # A bad loc/scale in the preferred file is named too.
    pc = inst.load_pointcloud()
    ds.write_pointcloud(
        inst.path(ds.POINTCLOUD), ds.PointCloud(pc.points, pc.normals, np.zeros(3), -1.0)
    )
    with pytest.raises(
        ds.DatasetError, match=r"pointcloud\.npz: scale must be one finite positive number"
    ):
        inst.frame()
