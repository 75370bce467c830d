"""datagen's numpy-only writers: the PNG, EXR and PLY encoders (read back with the libraries the
readers use: Pillow, the OpenEXR bindings, trimesh), the area-weighted surface sampler (the same
draws as trimesh's), and the one instance writer (what it writes is read back by the dataset
reader; an incomplete instance never appears)."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import trimesh
from PIL import Image

from datagen import conventions as cv
from datagen import dataset as ds
from datagen import encode, surface
from datagen.writers import InstanceWriter, instance_sha256, new_instance, view_files

# ----------------------------------------------------------------------------------------------
# PNG


@pytest.mark.parametrize(
    ("shape", "dtype", "mode"),
    [((7, 9, 4), np.uint8, "RGBA"), ((7, 9, 3), np.uint8, "RGB"), ((7, 9), np.uint8, "L"),
     ((5, 3, 2), np.uint8, "LA"), ((7, 9), np.uint16, "I;16"), ((1, 1, 4), np.uint8, "RGBA"),
     ((64, 33, 4), np.uint8, "RGBA")],
)  # fmt: skip
def test_png_round_trips_through_pillow(shape, dtype, mode) -> None:
    rng = np.random.default_rng(sum(shape))
    a = rng.integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)
    data = encode.png_bytes(a)
    with Image.open(io.BytesIO(data)) as im:
        im.load()
        assert im.format == "PNG" and im.mode == mode and im.size == (shape[1], shape[0])
        back = np.asarray(im)
    np.testing.assert_array_equal(back, a)
    assert encode.png_header(data) == (shape[1], shape[0], 16 if dtype == np.uint16 else 8,
                                       {4: 6, 3: 2, 2: 4}.get(shape[-1] if len(shape) == 3 else 1, 0))  # fmt: skip
    assert encode.png_bytes(a) == data  # deterministic


def test_png_through_the_dataset_reader(tmp_path: Path) -> None:
    """An RGBA view image: straight alpha survives (colour under alpha 0 included)."""
    rgba = np.random.default_rng(1).integers(0, 256, (12, 10, 4), dtype=np.uint8)
    rgba[0, 0] = [200, 100, 50, 0]
    ds.write_rgba(tmp_path / "rgb" / "000000.png", rgba)
    np.testing.assert_array_equal(ds.read_rgba(tmp_path / "rgb" / "000000.png"), rgba)


@pytest.mark.parametrize(
    "bad", [np.zeros((4, 4), np.float32), np.zeros((4, 4, 5), np.uint8), np.zeros((4, 4, 3), np.uint16),
            np.zeros((0, 4, 3), np.uint8), np.zeros(4, np.uint8)],
)  # fmt: skip
def test_png_refuses_what_it_cannot_write(bad) -> None:
    with pytest.raises(ValueError, match="PNG"):
        encode.png_bytes(bad)


def test_png_header_refuses_other_files() -> None:
    with pytest.raises(ValueError, match="not a PNG"):
        encode.png_header(b"GIF89a" + bytes(40))


# ----------------------------------------------------------------------------------------------
# EXR


def _exr(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    with OpenEXR.File(str(path), separate_channels=True) as f:
        part = f.parts[0]
        return dict(part.header), {k: np.asarray(c.pixels) for k, c in part.channels.items()}


@pytest.mark.parametrize("compression", ["zip", "none"])
@pytest.mark.parametrize("shape", [(1, 1), (16, 16), (17, 33), (45, 7), (128, 96)])
def test_exr_round_trips_through_openexr(tmp_path: Path, shape, compression: str) -> None:
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    depth = rng.uniform(0.5, 5.0, shape).astype(np.float32) * (rng.random(shape) > 0.3)
    depth.flat[0] = np.inf  # what Blender writes for background, before the renderer cleans it
    normal = rng.normal(size=(*shape, 3)).astype(np.float32)
    path = tmp_path / "x.exr"
    ds.write_exr(
        path,
        {"Z": depth, "X": normal[..., 0], "Y": normal[..., 1], "A": -normal[..., 2]},
        compression,
    )
    header, channels = _exr(path)
    assert (
        header["compression"]
        == {"zip": OpenEXR.ZIP_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}[compression]
    )
    assert header["type"] == OpenEXR.scanlineimage
    assert sorted(channels) == ["A", "X", "Y", "Z"]
    assert all(c.dtype == np.float32 for c in channels.values())  # FLOAT, not HALF
    np.testing.assert_array_equal(channels["Z"], depth)
    np.testing.assert_array_equal(channels["A"], -normal[..., 2])
    # and through the dataset's own readers
    ds.write_depth(tmp_path / "d.exr", depth)
    np.testing.assert_array_equal(ds.read_depth(tmp_path / "d.exr"), depth)
    ds.write_normal(tmp_path / "n.exr", normal)
    np.testing.assert_array_equal(ds.read_normal(tmp_path / "n.exr"), normal)


def test_exr_zip_compresses_a_depth_map_and_stores_noise_raw(tmp_path: Path) -> None:
    yy, xx = np.mgrid[:128, :128]
    depth = np.where((xx - 64) ** 2 + (yy - 64) ** 2 < 40**2, 1.5 + 0.001 * xx, 0).astype(
        np.float32
    )
    zipped, raw = encode.exr_bytes({"Z": depth}), encode.exr_bytes({"Z": depth}, "none")
    assert len(zipped) < len(raw) / 10
    # Random bits do not shrink: such blocks are stored uncompressed (as OpenEXR does) and still read.
    noise = np.random.default_rng(0).integers(0, 2**32, (20, 20), dtype=np.uint32).view(np.float32)
    noise[~np.isfinite(noise)] = 1.0
    (tmp_path / "n.exr").write_bytes(encode.exr_bytes({"Z": noise}))
    np.testing.assert_array_equal(_exr(tmp_path / "n.exr")[1]["Z"], noise)


def test_exr_refuses_bad_channels() -> None:
    with pytest.raises(ValueError, match="one \\(H, W\\) array"):
        encode.exr_bytes({"X": np.zeros((2, 3)), "Y": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="at least one channel"):
        encode.exr_bytes({})
    with pytest.raises(ValueError, match="compression"):
        encode.exr_bytes({"Z": np.zeros((2, 2))}, "piz")
    with pytest.raises(ValueError, match="normals are \\(H, W, 3\\)"):
        ds.write_normal("/nonexistent/n.exr", np.zeros((4, 4)))


# ----------------------------------------------------------------------------------------------
# PLY


def test_ply_round_trips_through_trimesh_and_matches_its_export(tmp_path: Path) -> None:
    m = trimesh.creation.icosphere(subdivisions=2)
    data = encode.ply_bytes(m.vertices, m.faces)
    back = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    np.testing.assert_array_equal(back.vertices, m.vertices.astype(np.float32))
    np.testing.assert_array_equal(back.faces, m.faces)
    # Byte for byte what trimesh's own binary export wrote before (bar its comment line).
    theirs = m.export(file_type="ply", encoding="binary")
    assert data == theirs.replace(
        b"comment https://github.com/mikedh/trimesh", b"comment neural-scenes"
    )
    ds.write_mesh(
        tmp_path / "m.ply", np.zeros((0, 3)), np.zeros((0, 3), int)
    )  # an empty mesh is a mesh
    assert b"element vertex 0\n" in (tmp_path / "m.ply").read_bytes()


def test_ply_refuses_bad_arrays() -> None:
    with pytest.raises(ValueError, match="face indices must lie in"):
        encode.ply_bytes(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(ValueError, match="vertices must be"):
        encode.ply_bytes(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="integer indices"):
        encode.ply_bytes(np.zeros((3, 3)), [[0.0, 1.0, 2.0]])


# ----------------------------------------------------------------------------------------------
# Surface sampling


@pytest.mark.parametrize("seed", [0, 7])
def test_surface_sampler_is_trimeshs_draw_for_draw(seed: int) -> None:
    """The numpy sampler reproduces trimesh.sample.sample_surface bit for bit, and leaves the
    random stream where trimesh leaves it (the renderer's pointcloud.npz did not change)."""
    from datagen.shapes import generate

    _, mesh = generate("chair", 3)
    g_ours, g_theirs = np.random.default_rng(seed), np.random.default_rng(seed)
    pts, nrm, face = surface.sample_surface(mesh.vertices, mesh.faces, 5000, g_ours)
    t_pts, t_face = trimesh.sample.sample_surface(mesh, 5000, seed=g_theirs)
    np.testing.assert_array_equal(pts, t_pts)
    np.testing.assert_array_equal(face, t_face)
    np.testing.assert_array_equal(nrm, mesh.face_normals[t_face])
    assert g_ours.random() == g_theirs.random()
    np.testing.assert_array_equal(surface.face_areas(mesh.vertices, mesh.faces), mesh.area_faces)


def test_surface_samples_are_area_weighted_on_the_surface() -> None:
    # Two triangles of areas 0.5 and 9: 9 / 9.5 of the samples land on the big one.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [5, 6, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    pts, nrm, face = surface.sample_surface(v, f, 20000, 1)
    assert abs(np.mean(face == 1) - 9 / 9.5) < 0.01
    np.testing.assert_allclose(pts[:, 2], 0.0)
    np.testing.assert_allclose(nrm, np.tile([0.0, 0.0, 1.0], (len(nrm), 1)))
    on_small = pts[face == 0]
    assert np.all(on_small[:, 0] + on_small[:, 1] <= 1 + 1e-12) and np.all(on_small >= -1e-12)
    with pytest.raises(ValueError, match="no surface area"):
        surface.sample_surface(np.zeros((3, 3)), [[0, 1, 2]], 10, 0)


# ----------------------------------------------------------------------------------------------
# The instance writer


def _views(n: int, W: int = 12, H: int = 10, **files) -> list[ds.View]:
    K = cv.K_from_fov(50, W, H)
    return [
        InstanceWriter.view(
            i, K, cv.look_at([2.0, -1.0 + i, 1.0], [0, 0, 0]), W, H, 0.5, 4.0, **files
        )
        for i in range(n)
    ]


def _write_all(w: InstanceWriter, *, points: bool = True, rgb_by_hand: bool = False) -> dict:
    rng = np.random.default_rng(0)
    loc, scale = np.array([0.5, -1.0, 2.0], np.float32), 3.0
    w.write_params({"class": "thing", "seed": 4})
    box = trimesh.creation.box()
    w.write_mesh(box.vertices, box.faces)
    pts, nrm, _ = surface.sample_surface(box.vertices, box.faces, 300, 2)
    w.write_pointcloud(ds.PointCloud(pts, nrm, loc, scale))
    if points:
        q = rng.uniform(-0.55, 0.55, (400, 3)).astype(np.float32)
        w.write_points(ds.Points(q, np.abs(q).max(axis=1) < 0.5, loc, scale))
    for v in _views(2):
        rgba = rng.integers(0, 256, (v.height, v.width, 4), dtype=np.uint8)
        depth = rng.uniform(1, 2, (v.height, v.width)).astype(np.float32)
        normal = rng.normal(size=(v.height, v.width, 3)).astype(np.float32)
        if rgb_by_hand:  # what Blender's own PNG writer does in the add-on
            w.path(v.rgb).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rgba, "RGBA").save(w.path(v.rgb))
            w.write_view(v, depth=depth, normal=normal)
        else:
            w.write_view(v, rgba=rgba, depth=depth, normal=normal)
    return w.finish(seed=4, cameras_extra={"source": "test"})


def _dataset_with(root: Path, iid: str, record: dict) -> ds.Dataset:
    doc = ds.new_manifest(
        seed=0,
        settings={},
        classes=[iid.split("/")[0]],
        generator_version="t",
        blender_version=None,
    )
    doc["instances"][iid] = record
    ds.atomic_write_json(root / ds.MANIFEST, doc)
    return ds.Dataset(root)


@pytest.mark.parametrize("rgb_by_hand", [False, True])
def test_instance_writer_round_trip(tmp_path: Path, rgb_by_hand: bool) -> None:
    final = tmp_path / "ds" / "thing" / "000004"
    with new_instance(final) as w:
        record = _write_all(w, rgb_by_hand=rgb_by_hand)
        assert not final.exists()  # assembled beside it
    assert w.root == final
    assert sorted(p.name for p in final.parent.iterdir()) == ["000004"]  # no .tmp- left
    assert record["status"] == "complete" and record["views"] == 2 and record["seed"] == 4
    assert record["sha256"] == instance_sha256(final)
    assert {"params.json", "mesh.ply", "cameras.json", "points.npz", "pointcloud.npz", "rgb/000001.png",
            "depth/000000.exr", "normal/000001.exr"} <= set(record["sha256"])  # fmt: skip
    inst = _dataset_with(tmp_path / "ds", "thing/000004", record).instance("thing/000004")
    views = inst.views()
    assert len(views) == 2 and views[1].rgb == "rgb/000001.png"
    assert json.loads((final / ds.CAMERAS).read_text())["source"] == "test"
    assert inst.load_rgba(1).shape == (10, 12, 4) and inst.load_depth(0).shape == (10, 12)
    assert inst.load_normal(1).shape == (10, 12, 3)
    loc, scale = inst.frame()
    np.testing.assert_array_equal(loc, [0.5, -1.0, 2.0])
    assert scale == 3.0
    assert len(inst.load_mesh().faces) == 12


def test_selection_like_instance_without_points(tmp_path: Path) -> None:
    """points.npz is optional: the frame comes from pointcloud.npz, load_points says the file is
    missing; views may have no depth or normals."""
    final = tmp_path / "ds" / "sel" / "a"
    with new_instance(final) as w:
        w.write_params({})
        w.write_mesh(np.eye(3), [[0, 1, 2]])
        w.write_pointcloud(
            ds.PointCloud(np.zeros((3, 3)), np.tile([0, 0, 1.0], (3, 1)), [1, 2, 3], 0.5)
        )
        for v in _views(1, depth=False, normal=False):
            w.write_view(v, rgba=np.zeros((v.height, v.width, 4), np.uint8))
        record = w.finish(seed=0)
    inst = _dataset_with(tmp_path / "ds", "sel/a", record).instance("sel/a")
    assert not inst.has(ds.POINTS) and inst.has(ds.POINTCLOUD)
    loc, scale = inst.frame()
    np.testing.assert_array_equal(loc, [1, 2, 3])
    assert scale == 0.5
    with pytest.raises(ds.DatasetError, match=r"points\.npz: file is missing"):
        inst.load_points()
    assert inst.views()[0].depth is None


def test_incomplete_or_failed_instances_never_appear(tmp_path: Path) -> None:
    final = tmp_path / "c" / "i"
    with pytest.raises(
        ValueError,
        match=r"i-.*: the instance is incomplete, it lacks mesh\.ply, pointcloud\.npz or points\.npz",
    ):
        with new_instance(final) as w:
            w.write_params({})
            w.finish(seed=0)
    with pytest.raises(RuntimeError, match="closed before finish"), new_instance(final) as w:
        w.write_params({})
    with pytest.raises(KeyboardInterrupt), new_instance(final) as w:
        _write_all(w)
        raise KeyboardInterrupt
    assert not final.exists() and list(final.parent.iterdir()) == []


def test_instance_writer_refuses_inconsistent_input(tmp_path: Path) -> None:
    w = InstanceWriter(tmp_path / "i")
    w.write_pointcloud(ds.PointCloud(np.zeros((2, 3)), np.zeros((2, 3)), [0, 0, 0], 1.0))
    with pytest.raises(ValueError, match=r"points\.npz: loc/scale .* differ from pointcloud\.npz"):
        w.write_points(ds.Points(np.zeros((2, 3)), np.zeros(2, bool), [0, 0, 1], 1.0))
    (v,) = _views(1)
    with pytest.raises(ValueError, match=r"rgb image is \(3, 3, 4\), the view is \(10, 12, 4\)"):
        w.write_view(v, rgba=np.zeros((3, 3, 4), np.uint8))
    with pytest.raises(
        ValueError,
        match=r"000000\.png: the view names this image, but it was neither given nor written",
    ):
        w.write_view(v)
    # An image that is not an RGBA 8-bit PNG of the view's size (Blender set to RGB, say).
    w.path(v.rgb).parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (12, 10)).save(w.path(v.rgb))
    with pytest.raises(
        ValueError, match=r"12 x 10, 8-bit colour type 2; the format needs an 8-bit RGBA PNG"
    ):
        w.write_view(v, depth=np.zeros((10, 12)), normal=np.zeros((10, 12, 3)))
    with pytest.raises(ValueError, match=r"Out of range float values"):
        w.write_params({"x": float("nan")})
    assert w.views == []


def test_view_files_names() -> None:
    assert view_files(7) == {
        "rgb": "rgb/000007.png",
        "depth": "depth/000007.exr",
        "normal": "normal/000007.exr",
    }
    assert view_files(0, depth=False, normal=False)["depth"] is None


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_written_files_honour_the_umask(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        with new_instance(tmp_path / "c" / "i") as w:
            _write_all(w)
    finally:
        os.umask(old)
    for rel in ("params.json", "mesh.ply", "rgb/000000.png", "depth/000000.exr", "cameras.json"):
        assert (tmp_path / "c" / "i" / rel).stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "c" / "i").stat().st_mode & 0o777 == 0o777 & ~umask
