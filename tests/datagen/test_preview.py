"""Preview pictures: sizes, the depth tile's background, the rasteriser's coverage, determinism."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from datagen import conventions as cv
from datagen import dataset as ds
from datagen import preview as pv

W, H, N_VIEWS, R = 24, 20, 3, 0.4
IDS = ["ball/000000", "ball/000001", "cube/000000"]


def sphere_view(K: np.ndarray, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGBA, planar depth and world normals of the sphere of radius R at the origin."""
    d = cv.camera_rays(K, W, H) @ c2w[:3, :3].T  # world directions with camera z = 1
    o = c2w[:3, 3]
    a, b, c = np.sum(d * d, -1), 2 * d @ o, o @ o - R * R
    disc = b * b - 4 * a * c
    hit = disc > 0
    s = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)  # = planar depth
    n = np.where(hit[..., None], (o + d * s[..., None]) / R, 0.0)
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[..., 0], rgba[..., 3] = 200, np.where(hit, 255, 0)
    return rgba, s.astype(np.float32), n.astype(np.float32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> ds.Dataset:
    import trimesh

    root = tmp_path_factory.mktemp("data")
    manifest = ds.new_manifest(
        seed=0, settings={}, classes=["ball", "cube"], generator_version="t", blender_version=None
    )
    rng = np.random.default_rng(1)
    for n, iid in enumerate(IDS):
        mesh = (
            trimesh.creation.box(extents=(0.8, 0.6, 0.5))
            if iid.startswith("cube")
            else trimesh.creation.icosphere(2, R)
        )
        with ds.atomic_instance_dir(root / iid, ds.is_instance_dir) as tmp:
            mesh.export(tmp / ds.MESH)
            (tmp / "rgb").mkdir()
            views = []
            for i in range(N_VIEWS):
                az = 2 * np.pi * i / N_VIEWS + n
                c2w = cv.look_at(2.0 * np.array([np.cos(az), np.sin(az), 0.5]), [0, 0, 0])
                K = cv.K_from_fov(45, W, H)
                rgba, depth, normal = sphere_view(K, c2w)
                Image.fromarray(rgba).save(tmp / "rgb" / f"{i:06d}.png")
                ds.write_depth(tmp / "depth" / f"{i:06d}.exr", depth)
                ds.write_normal(tmp / "normal" / f"{i:06d}.exr", normal)
                views.append(
                    ds.View(
                        K,
                        c2w,
                        W,
                        H,
                        1.0,
                        3.0,
                        f"rgb/{i:06d}.png",
                        f"depth/{i:06d}.exr",
                        f"normal/{i:06d}.exr",
                    )
                )
            ds.write_cameras(tmp / ds.CAMERAS, views)
            pts = rng.uniform(-0.55, 0.55, (20000, 3)).astype(np.float32)
            ds.write_points(tmp / ds.POINTS, ds.Points(pts, np.linalg.norm(pts, axis=1) < R))
            surf = rng.normal(size=(3000, 3))
            surf = (R * surf / np.linalg.norm(surf, axis=1, keepdims=True)).astype(np.float32)
            ds.write_pointcloud(tmp / ds.POINTCLOUD, ds.PointCloud(surf, surf / R))
        manifest["instances"][iid] = {"seed": n, "status": "complete"}
    ds.atomic_write_json(root / ds.MANIFEST, manifest)
    return ds.Dataset(root)


def test_outputs_and_sizes(dataset: ds.Dataset) -> None:
    paths = pv.write_preview(
        dataset.root, max_views=N_VIEWS, tile=None, turntable_views=4, turntable_size=64
    )
    names = [p.name for p in paths]
    # round-robin over classes: ball, cube, ball
    assert names == [
        "contact_sheet.png",
        "turntable-ball-000000.png",
        "turntable-cube-000000.png",
        "turntable-ball-000001.png",
        "occupancy.png",
    ]
    assert all(p.parent == dataset.root / "preview" and p.is_file() for p in paths)
    sizes = {p.name: Image.open(p).size for p in paths}
    cols = 3 * N_VIEWS
    assert sizes["contact_sheet.png"] == (
        pv.PAD + cols * (W + pv.PAD),
        pv.PAD + 3 * (pv.LABEL_H + H + pv.PAD),
    )
    assert sizes["turntable-cube-000000.png"] == (4 * 64, 64)
    assert sizes["occupancy.png"] == (3 * 64 + 4 * pv.PAD, 64 + pv.LABEL_H + 2 * pv.PAD)
    # max_instances / max_views / tile shrink it
    (sheet,) = pv.write_preview(
        dataset.root, dataset.root / "small", max_instances=1, max_views=2, tile=12, occupancy=False
    )[:1]
    assert Image.open(sheet).size == (pv.PAD + 6 * (12 + pv.PAD), pv.PAD + pv.LABEL_H + 10 + pv.PAD)


def test_contact_sheet_tiles(dataset: ds.Dataset) -> None:
    sheet, layout = pv.contact_sheet(dataset, IDS, max_views=N_VIEWS, tile=None)
    img = np.asarray(sheet)
    for row, iid in enumerate(IDS):
        inst = dataset.instance(iid)
        for i in range(N_VIEWS):  # max_views >= views: every view, in order
            depth = inst.load_depth(i)
            x0, y0, x1, y1 = layout.tile_box(row, i, "depth")
            tile = img[y0:y1, x0:x1]
            assert (depth == 0).any() and (depth > 0).any()
            assert (tile[depth == 0] == 0).all()  # background black
            assert (tile[depth > 0].max(axis=-1) > 0).all()  # every foreground pixel visible
            near = np.unravel_index(np.where(depth > 0, depth, np.inf).argmin(), depth.shape)
            far = np.unravel_index(depth.argmax(), depth.shape)
            assert tile[near].sum() > tile[far].sum()  # near is bright
            x0, y0, x1, y1 = layout.tile_box(row, i, "normal")
            nrm = img[y0:y1, x0:x1]
            assert (nrm[depth == 0] == 0).all()
            # the sphere point nearest the camera faces it: blue in a standard normal map
            assert nrm[near][2] > 240 and abs(int(nrm[near][0]) - 128) < 30
            x0, y0, x1, y1 = layout.tile_box(row, i, "rgb")
            rgb = img[y0:y1, x0:x1]
            assert (rgb[depth > 0] == [200, 0, 0]).all()  # opaque red over the checkerboard
            assert set(np.unique(rgb[depth == 0])) <= {153, 204}  # checkerboard greys 0.6, 0.8


def test_normal_map_axes() -> None:
    c2w = cv.look_at([0, -3, 0], [0, 0, 0])  # camera x = +X, image up = +Z
    n = np.array(
        [[[0, -1, 0], [1, 0, 0], [0, 0, 1], [0, 0, 0]]], float
    )  # towards camera, right, up, bg
    rgb = pv.normals_to_rgb(n, c2w)[0]
    assert rgb.tolist() == [[128, 128, 255], [255, 128, 128], [128, 255, 128], [0, 0, 0]]


def test_colormap_close_to_viridis() -> None:
    import matplotlib  # a test-only dependency in both venvs (datagen itself never imports it)

    t = np.linspace(0, 1, 257)
    ref = matplotlib.colormaps["viridis"](t)[:, :3]
    assert np.abs(pv.colormap(t) - ref).max() < 0.025


def test_rasterizer_covers_silhouette() -> None:
    import trimesh
    from scipy.spatial import Delaunay

    box = trimesh.creation.box(extents=(0.8, 0.6, 0.5))
    size = 64
    K = cv.K_from_fov(40, size, size)
    c2w = cv.look_at([1.7, -1.2, 0.9], [0.05, 0.0, -0.03])
    depth, face = pv.rasterize(box.vertices, box.faces, K, c2w, size, size)
    mask = face >= 0
    uv, _ = cv.project(box.vertices, K, c2w)
    # pixel columns/rows whose centres lie inside the projected vertices' bounding box
    lo, hi = np.ceil(uv.min(axis=0) - 0.5), np.floor(uv.max(axis=0) - 0.5)
    ys, xs = np.nonzero(mask)
    assert [xs.min(), ys.min()] == lo.tolist() and [xs.max(), ys.max()] == hi.tolist()
    # every pixel centre inside the silhouette (the convex hull of the projected box) is covered
    centres = cv.pixel_centres(size, size).reshape(-1, 2)
    in_hull = (Delaunay(uv).find_simplex(centres) >= 0).reshape(size, size)
    assert (mask == in_hull).mean() > 0.995 and (mask[in_hull]).mean() > 0.995
    # depth of the covered pixels lies on the box: back-project and check they are on its surface
    pts = cv.backproject(depth, K, c2w)
    assert np.abs(np.abs(pts) - [0.4, 0.3, 0.25]).min(axis=1).max() < 1e-9


def test_rasterizer_depth_order_and_exact_depth() -> None:
    size = 32
    K = cv.K_from_fov(60, size, size)
    c2w = cv.look_at([3.0, 0, 0], [0, 0, 0])  # looks along -X
    # two overlapping quads facing the camera, the far one first in the face list
    quad = np.array([[0, -1, -1], [0, 1, -1], [0, 1, 1], [0, -1, 1]], float)
    verts = np.r_[quad + np.array([-1.0, 0, 0]), quad + np.array([0.5, 0, 0])]
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    depth, face = pv.rasterize(verts, faces, K, c2w, size, size)
    covered = face >= 0
    assert covered.any() and set(np.unique(face[covered])) == {2, 3}  # the near quad wins
    np.testing.assert_allclose(depth[covered], 2.5, atol=1e-9)  # planar depth, exact
    assert (depth[~covered] == 0).all()
    d2, f2 = pv.rasterize(verts, faces[::-1], K, c2w, size, size)  # order does not matter
    np.testing.assert_array_equal(d2, depth)
    assert set(np.unique(f2[covered])) == {0, 1}  # the same near quad, renumbered


def test_turntable_is_fast_and_covers_the_object() -> None:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.5)  # 5120 faces
    t = time.perf_counter()
    strip = pv.turntable(mesh.vertices, mesh.faces, n_views=8, size=128)
    elapsed = time.perf_counter() - t
    assert strip.shape == (128, 8 * 128, 3)
    assert elapsed < 3.0, f"turntable took {elapsed:.2f} s"  # ~0.2 s here; loose for shared CPUs
    for k in range(8):
        tile = strip[:, 128 * k : 128 * (k + 1)]
        fg = (tile != pv.TURNTABLE_BG).any(axis=-1)
        # the sphere fills a disc of radius ~ 128/2/1.05 around the centre
        assert fg[64, 64] and not fg[0, 0] and 0.55 < fg.mean() < 0.75


def test_deterministic(dataset: ds.Dataset, tmp_path: Path) -> None:
    a = pv.write_preview(dataset.root, tmp_path / "a", tile=32, turntable_size=48)
    b = pv.write_preview(dataset.root, tmp_path / "b", tile=32, turntable_size=48)
    assert [p.name for p in a] == [p.name for p in b]
    for pa, pb in zip(a, b, strict=True):
        assert pa.read_bytes() == pb.read_bytes()


def test_invalid_dataset_raises(tmp_path: Path) -> None:
    with pytest.raises(ds.DatasetError, match="does not exist"):
        pv.write_preview(tmp_path / "missing")


def test_occupancy_slice_orientation() -> None:
    pts = np.array([[0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.3], [-0.55, -0.55, 0.55]])
    occ = np.array([True, False, True, False])
    img = pv.occupancy_slice(pts, occ, np.zeros((0, 3)), size=64, slab=0.05)
    red = np.argwhere((img == [220, 50, 50]).all(-1))
    blue = np.argwhere((img == [120, 160, 230]).all(-1))
    assert (
        len(red) == 4 and len(blue) == 4
    )  # one 2x2 dot each: z = 0.3 and z = 0.55 are off the slab
    assert red[:, 1].min() > 32 and abs(red[:, 0].mean() - 32) < 2  # +x is right
    assert blue[:, 0].max() < 32 and abs(blue[:, 1].mean() - 32) < 2  # +y is up


def test_empty_mesh_fails_and_writes_nothing(dataset: ds.Dataset, tmp_path: Path, capsys) -> None:
    """Bad input fails before the first PNG: no contact sheet from a run that then fails."""
    import shutil

    from datagen.cli import main

    root = tmp_path / "data"
    shutil.copytree(dataset.root, root)
    mesh = root / IDS[-1] / ds.MESH
    mesh.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
        b"property float z\nelement face 0\nproperty list uchar int vertex_indices\n"
        b"end_header\n"
    )
    out = tmp_path / "preview"
    assert main(["preview", str(root), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"error: {mesh}: the mesh has no faces" in err
    assert not out.exists()
