"""Exporters: each format is read back with a loader written here from that format's published
description (not from the exporter's code), and must give back our cameras, pixels and labels."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from datagen import conventions as cv
from datagen import dataset as ds
from datagen.exporters import FORMATS, SIDECAR, Z_UP_TO_Y_UP, ExportError, export
from datagen.exporters.nerf import frame_splits

ROOT = Path(__file__).resolve().parents[2]
FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL <-> OpenCV camera axes, written out on purpose
RADIUS = 0.4  # canonical sphere radius
LOC = np.array([0.1, -0.2, 0.3])
SCALE = 1.5
N_VIEWS = 5


def render_sphere(
    K: np.ndarray, c2w: np.ndarray, W: int, H: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Analytic render of the world sphere (centre LOC, radius RADIUS * SCALE): RGBA, planar depth,
    world normals. Rays have camera z = 1, so the ray parameter is the planar depth."""
    rays = cv.camera_rays(K, W, H) @ c2w[:3, :3].T  # world directions, (H, W, 3)
    o = c2w[:3, 3] - LOC
    a = np.sum(rays * rays, -1)
    b = 2.0 * rays @ o
    c = o @ o - (RADIUS * SCALE) ** 2
    disc = b * b - 4 * a * c
    hit = disc > 0
    s = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    depth = np.where(hit, s, 0.0).astype(np.float32)
    pts = c2w[:3, 3] + rays * s[..., None]
    normal = np.where(hit[..., None], (pts - LOC) / (RADIUS * SCALE), 0.0).astype(np.float32)
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[..., :3] = np.round((0.5 * normal + 0.5) * 255).astype(np.uint8)
    rgba[..., 3] = np.where(hit, 255, 0)
    rgba[hit.nonzero()[0][:1], hit.nonzero()[1][:1], 3] = 100  # one half-transparent pixel
    return rgba, depth, normal


def make_dataset(
    root: Path, W: int = 32, H: int = 24, shift: tuple[float, float] = (1.3, -0.7)
) -> ds.Dataset:
    """Three 'ball' instances (one per split) and one 'pebble' (train), N_VIEWS views each;
    ``shift``: the principal point's offset from the image centre in pixels (a lens shift)."""
    import trimesh

    ids = [f"ball/{i:06d}" for i in range(3)] + ["pebble/000000"]
    manifest = ds.new_manifest(
        seed=3,
        settings={"views": N_VIEWS},
        classes=["ball", "pebble"],
        generator_version="test",
        blender_version=None,
    )
    rng = np.random.default_rng(0)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=RADIUS)
    for n, iid in enumerate(ids):
        with ds.atomic_instance_dir(root / iid, ds.is_instance_dir) as tmp:
            ds.atomic_write_json(tmp / ds.PARAMS, {"seed": n})
            mesh.export(tmp / ds.MESH)
            K = cv.K_from_fov(50, W, H)
            K[0, 2] += shift[0]  # an off-centre principal point catches cx/cy mix-ups
            K[1, 2] += shift[1]
            views = []
            for i in range(N_VIEWS):
                az = 2 * np.pi * i / N_VIEWS + 0.3 * n
                eye = LOC + 2.5 * np.array([np.cos(az), np.sin(az), 0.4 + 0.1 * i])
                c2w = cv.look_at(eye, LOC)
                rgba, depth, normal = render_sphere(K, c2w, W, H)
                (tmp / "rgb").mkdir(exist_ok=True)
                Image.fromarray(rgba).save(tmp / "rgb" / f"{i:06d}.png")
                ds.write_depth(tmp / "depth" / f"{i:06d}.exr", depth)
                ds.write_normal(tmp / "normal" / f"{i:06d}.exr", normal)
                views.append(
                    ds.View(
                        K=K,
                        c2w=c2w,
                        width=W,
                        height=H,
                        near=1.0,
                        far=4.0,
                        rgb=f"rgb/{i:06d}.png",
                        depth=f"depth/{i:06d}.exr",
                        normal=f"normal/{i:06d}.exr",
                    )
                )
            ds.write_cameras(tmp / ds.CAMERAS, views)
            pts = rng.uniform(-0.55, 0.55, (301, 3)).astype(
                np.float32
            )  # odd count: packbits padding
            ds.write_points(
                tmp / ds.POINTS, ds.Points(pts, np.linalg.norm(pts, axis=1) < RADIUS, LOC, SCALE)
            )
            nrm = rng.normal(size=(200, 3)).astype(np.float32)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            ds.write_pointcloud(tmp / ds.POINTCLOUD, ds.PointCloud(RADIUS * nrm, nrm, LOC, SCALE))
        manifest["instances"][iid] = {"seed": n, "status": "complete"}
    ds.atomic_write_json(root / ds.MANIFEST, manifest)
    ds.write_splits(
        root,
        {
            "train": ["ball/000000", "pebble/000000"],
            "val": ["ball/000001"],
            "test": ["ball/000002"],
        },
    )
    return ds.Dataset(root)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> ds.Dataset:
    return make_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def centred_dataset(tmp_path_factory: pytest.TempPathFactory) -> ds.Dataset:
    """Like ``dataset`` with the principal point at the image centre, as NeRF's originals need."""
    return make_dataset(tmp_path_factory.mktemp("centred"), shift=(0.0, 0.0))


@pytest.fixture(scope="module")
def square_dataset(tmp_path_factory: pytest.TempPathFactory) -> ds.Dataset:
    return make_dataset(tmp_path_factory.mktemp("square"), W=24, H=24)


#: World points on and around the sphere, projected through both our camera and the exported one.
PROBES = LOC + np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.25], [-0.5, 0.1, 0.0], [0.0, 0.6, -0.3]])


def assert_same_projection(pts: np.ndarray, v: ds.View, uv_theirs: np.ndarray) -> None:
    uv_ours, _ = cv.project(pts, v.K, v.c2w)
    np.testing.assert_allclose(uv_theirs, uv_ours, atol=1e-6)


def read_png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im)


def test_formats_registered() -> None:
    assert sorted(FORMATS) == ["idr", "nerf", "onet", "srn"]


# --- NeRF ------------------------------------------------------------------------------------


def test_frame_splits() -> None:
    s = frame_splits(10, 0.1, 0.2)
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (7, 1, 2)
    assert sorted(s["train"] + s["val"] + s["test"]) == list(range(10))
    assert frame_splits(10, 0.1, 0.2) == s  # deterministic
    assert frame_splits(3, 0.1, 0.1) == {"train": [0], "val": [2], "test": [1]}
    assert frame_splits(2, 0.1, 0.1) == {"train": [0, 1], "val": [], "test": []}
    assert frame_splits(1, 0.5, 0.4)["train"] == [0]
    with pytest.raises(ValueError):
        frame_splits(5, 0.6, 0.5)


def load_nerf_split(scene: Path, split: str) -> list[dict]:
    """bmild/nerf load_blender.py, by its rules: the image is file_path + '.png' (RGBA), the pose
    transform_matrix (OpenGL c2w), one focal = 0.5 W / tan(0.5 camera_angle_x) for both axes,
    the principal point at (W/2, H/2); the K it implies is returned as ``K``."""
    meta = json.loads((scene / f"transforms_{split}.json").read_text())
    out = []
    for frame in meta["frames"]:
        img = read_png(scene / (frame["file_path"] + ".png"))
        H, W = img.shape[:2]
        focal = 0.5 * W / np.tan(0.5 * float(meta["camera_angle_x"]))
        K = np.array([[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1.0]])
        c2w = np.array(frame["transform_matrix"]) @ FLIP
        out.append({"img": img, "focal": focal, "K": K, "c2w": c2w, "frame": frame, "meta": meta})
    return out


def load_nerfstudio(scene: Path) -> list[dict]:
    """nerfstudio-data, by its rules: per-frame fl_x, fl_y, cx, cy (falling back to the top
    level), file_path with its extension, transform_matrix OpenGL c2w."""
    meta = json.loads((scene / "transforms.json").read_text())
    out = []
    for frame in meta["frames"]:
        fx, fy, cx, cy = (frame.get(k, meta.get(k)) for k in ("fl_x", "fl_y", "cx", "cy"))
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        out.append(
            {
                "img": read_png(scene / frame["file_path"]),
                "K": K,
                "frame": frame,
                "c2w": np.array(frame["transform_matrix"]) @ FLIP,
                "meta": meta,
            }
        )
    return out


def opengl_project(pts: np.ndarray, K: np.ndarray, c2w_cv: np.ndarray) -> np.ndarray:
    """Pixel coordinates of world points through a NeRF camera, computed in the OpenGL camera
    frame (x right, y up, looking down -z) as the NeRF ray code does."""
    gl = c2w_cv @ FLIP
    pc = (pts - gl[:3, 3]) @ gl[:3, :3]
    return np.stack(
        [K[0, 0] * pc[:, 0] / -pc[:, 2] + K[0, 2], -K[1, 1] * pc[:, 1] / -pc[:, 2] + K[1, 2]], -1
    )


def test_nerf_round_trip(centred_dataset: ds.Dataset, tmp_path: Path) -> None:
    """The original loader's cameras project the (scaled) world exactly as ours, and every
    foreground depth lies inside near = 2, far = 6, the planes run_nerf.py hard-codes."""
    dataset = centred_dataset
    out = export(dataset.root, "nerf", tmp_path / "nerf", val_fraction=0.2, test_fraction=0.2)
    assert sorted(p.name for p in out.iterdir()) == sorted(["ball", "pebble", SIDECAR])
    side = json.loads((out / SIDECAR).read_text())
    assert side["format"] == "nerf" and sorted(side["instances"]) == dataset.instance_ids()
    assert side["flavour"] == "synthetic" and side["depth_range"] == [2.0, 6.0]
    for inst in dataset.instances():
        scene = out / inst.id
        views = inst.views()
        s = side["scene_scales"][inst.id]
        assert s > 1.0  # the sphere sits 1.9-3.1 m from the cameras: scaled up into (2, 6)
        seen = []
        for split in ("train", "val", "test"):
            for f in load_nerf_split(scene, split):
                assert f["meta"]["neural_scenes"]["scene_scale"] == s
                assert f["meta"]["neural_scenes"]["up_axis"] == "z"
                i = f["frame"]["view_index"]
                seen.append(i)
                v = views[i]
                assert f["img"].shape == (v.height, v.width, 4)  # RGBA, as the synthetic scenes
                np.testing.assert_array_equal(f["img"], inst.load_rgba(i))
                np.testing.assert_allclose(f["K"], v.K, atol=1e-9)
                np.testing.assert_allclose(f["c2w"][:3, :3], v.c2w[:3, :3], atol=1e-9)
                np.testing.assert_allclose(f["c2w"][:3, 3], s * v.c2w[:3, 3], atol=1e-6)
                # a world point, scaled with the scene, lands on the same pixel
                assert_same_projection(PROBES, v, opengl_project(s * PROBES, f["K"], f["c2w"]))
                depth_mm = read_png(scene / f["frame"]["depth_file_path"])
                assert depth_mm.max() > 255  # 16-bit, not 8-bit
                metres = depth_mm * 1e-3
                np.testing.assert_allclose(metres, s * inst.load_depth(i), atol=0.5e-3 + 1e-6)
                fg = metres[depth_mm > 0]
                assert fg.min() >= 2.0 and fg.max() <= 6.0
                assert ((depth_mm == 0) == (inst.load_depth(i) == 0)).all()
        assert sorted(seen) == list(range(N_VIEWS))  # every view exactly once
        assert len(load_nerf_split(scene, "test")) == len(load_nerf_split(scene, "val")) == 1
        # nerfstudio-data: transforms.json with extensions and the split as file lists
        studio = json.loads((scene / "transforms.json").read_text())
        files = [fr["file_path"] for fr in studio["frames"]]
        assert len(files) == N_VIEWS and all((scene / p).is_file() for p in files)
        assert sorted(
            studio["train_filenames"] + studio["val_filenames"] + studio["test_filenames"]
        ) == sorted(files)
        assert studio["depth_unit_scale_factor"] == 1e-3


def test_nerf_synthetic_refuses_what_the_original_loaders_lose(
    dataset: ds.Dataset, tmp_path: Path
) -> None:
    """A lens shift would be dropped silently by cx = W/2: refused, naming the instance and view;
    the nerfstudio flavour keeps it exactly (and writes no transforms_{split}.json)."""
    with pytest.raises(
        ExportError, match=r"ball/000000 views\[0\]: principal point .* flavour='nerfstudio'"
    ):
        export(dataset.root, "nerf", tmp_path / "nerf")
    assert list(tmp_path.iterdir()) == []
    out = export(dataset.root, "nerf", tmp_path / "studio", flavour="nerfstudio")
    side = json.loads((out / SIDECAR).read_text())
    assert side["depth_range"] is None and set(side["scene_scales"].values()) == {1.0}
    for inst in dataset.instances():
        scene = out / inst.id
        assert not list(scene.glob("transforms_*.json"))
        frames = load_nerfstudio(scene)
        assert len(frames) == N_VIEWS
        for f in frames:
            v = inst.views()[f["frame"]["view_index"]]
            np.testing.assert_allclose(f["K"], v.K, atol=1e-12)
            assert_same_projection(PROBES, v, opengl_project(PROBES, f["K"], f["c2w"]))


def test_nerf_synthetic_refuses_per_view_intrinsics(
    centred_dataset: ds.Dataset, tmp_path: Path
) -> None:
    import shutil

    root = tmp_path / "data"
    shutil.copytree(centred_dataset.root, root)
    cams = root / "ball" / "000001" / ds.CAMERAS
    doc = json.loads(cams.read_text())
    doc["views"][2]["K"][0][0] *= 1.1
    doc["views"][2]["K"][1][1] *= 1.1
    cams.write_text(json.dumps(doc))
    with pytest.raises(ExportError, match="ball/000001: the views differ in intrinsics"):
        export(root, "nerf", tmp_path / "nerf")
    out = export(root, "nerf", tmp_path / "studio", flavour="nerfstudio")
    frames = load_nerfstudio(out / "ball" / "000001")
    assert len({f["K"][0, 0] for f in frames}) == 2  # per-frame intrinsics kept


def test_nerf_depth_range(centred_dataset: ds.Dataset, tmp_path: Path) -> None:
    """A chosen range is fitted (and recorded); one too narrow for the scene is refused; None
    keeps the scene as it is."""
    out = export(centred_dataset.root, "nerf", tmp_path / "a", depth_range=(0.5, 10.0))
    side = json.loads((out / SIDECAR).read_text())
    for iid, s in side["scene_scales"].items():
        depth = read_png(next((out / iid / "train").glob("*_depth.png"))) * 1e-3
        assert depth[depth > 0].min() >= 0.5 and depth.max() <= 10.0
        meta = json.loads((out / iid / "transforms_train.json").read_text())["neural_scenes"]
        assert meta["scene_scale"] == s and meta["depth_range"] == [0.5, 10.0]
    with pytest.raises(
        ExportError, match=r"span a ratio .* more than the depth range 2-2\.2 allows"
    ):
        export(centred_dataset.root, "nerf", tmp_path / "b", depth_range=(2.0, 2.2))
    out = export(centred_dataset.root, "nerf", tmp_path / "c", depth_range=None)
    assert set(json.loads((out / SIDECAR).read_text())["scene_scales"].values()) == {1.0}
    with pytest.raises(ValueError, match="depth_range"):
        export(centred_dataset.root, "nerf", tmp_path / "d", depth_range=(3.0, 1.0))


def test_nerf_y_up_rotates_the_world(centred_dataset: ds.Dataset, tmp_path: Path) -> None:
    dataset = centred_dataset
    out = export(
        dataset.root,
        "nerf",
        tmp_path / "nerf",
        split="train",
        up_axis="y",
        depth=False,
        background=(1.0, 1.0, 1.0),
        depth_range=None,
    )
    assert sorted(p.name for p in out.iterdir()) == sorted(["ball", "pebble", SIDECAR])
    assert not (out / "ball" / "000001").exists()  # split="train" exports train instances only
    inst = dataset.instance("ball/000000")
    R = np.eye(4)
    R[:3, :3] = Z_UP_TO_Y_UP
    for f in load_nerf_split(out / inst.id, "train"):
        i = f["frame"]["view_index"]
        np.testing.assert_allclose(f["c2w"], R @ inst.views()[i].c2w, atol=1e-6)
        assert f["meta"]["neural_scenes"]["up_axis"] == "y"  # so an importer can turn it back
        assert "depth_file_path" not in f["frame"]
        assert f["img"].shape[2] == 3 and (f["img"][inst.load_rgba(i)[..., 3] == 0] == 255).all()


# --- SRN -------------------------------------------------------------------------------------


def load_srn_instance(d: Path) -> dict:
    """scene-representation-networks util.parse_intrinsics / data_util.load_pose / load_rgb:
    'f cx cy _', barycenter, scale, 'H W'; poses 16 numbers on one line; uv = integer pixels."""
    lines = (d / "intrinsics.txt").read_text().splitlines()
    f, cx, cy, _ = map(float, lines[0].split())
    bary = list(map(float, lines[1].split()))
    scale = float(lines[2])
    H, W = map(int, lines[3].split())
    poses = []
    for p in sorted((d / "pose").glob("*.txt")):
        (line,) = p.read_text().splitlines()
        vals = line.split(" ")
        assert len(vals) == 16
        poses.append(np.array(vals, dtype=np.float64).reshape(4, 4))
    rgbs = [read_png(p) for p in sorted((d / "rgb").glob("*.png"))]
    return {
        "K_int": np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]),
        "bary": bary,
        "scale": scale,
        "H": H,
        "W": W,
        "poses": poses,
        "rgb": rgbs,
    }


def test_srn_round_trip(square_dataset: ds.Dataset, tmp_path: Path) -> None:
    out = export(square_dataset.root, "srn", tmp_path / "srn", depth=True)
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["ball_test", "ball_train", "ball_val", "pebble_train", SIDECAR]
    )
    for split in ("train", "val", "test"):
        for iid in square_dataset.split(split):
            inst = square_dataset.instance(iid)
            d = out / f"{inst.class_name}_{split}" / inst.name
            got = load_srn_instance(d)
            views = inst.views()
            assert len(got["poses"]) == len(got["rgb"]) == len(views) == N_VIEWS
            assert got["bary"] == [0.0, 0.0, 0.0] and got["scale"] == 1.0
            assert (got["H"], got["W"]) == (views[0].height, views[0].width)
            # integer pixel centres: adding 0.5 gives our K back
            np.testing.assert_allclose(
                got["K_int"] + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]),
                views[0].K,
                atol=1e-12,
            )
            for i, v in enumerate(views):
                np.testing.assert_allclose(got["poses"][i], v.c2w, atol=1e-12)
                # SRN projection (geometry.project) gives integer-centre pixels; +0.5 -> ours
                pts = PROBES
                pc = (pts - got["poses"][i][:3, 3]) @ got["poses"][i][:3, :3]
                uv_int = pc[:, :2] / pc[:, 2:] * got["K_int"][0, 0] + got["K_int"][:2, 2]
                assert_same_projection(pts, v, uv_int + 0.5)
                rgb = got["rgb"][i]
                assert rgb.shape == (v.height, v.width, 3)
                expected = np.round(ds.composite(inst.load_rgba(i), (1.0, 1.0, 1.0)) * 255)
                np.testing.assert_array_equal(rgb, expected)
                assert (rgb[inst.load_rgba(i)[..., 3] == 0] == 255).all()  # white background
                depth = read_png(d / "depth" / f"{i:06d}.png") * 1e-4  # data_util.load_depth
                np.testing.assert_allclose(depth, inst.load_depth(i), atol=0.5e-4 + 1e-7)


def test_srn_export_resolution(square_dataset: ds.Dataset, tmp_path: Path) -> None:
    """Exported at the side SRN trains at, its loader needs no cx rescale: the loader's camera
    at the exported size projects like ours scaled by side / W (pixel-centre convention)."""
    side = 12
    out = export(
        square_dataset.root, "srn", tmp_path / "srn", split="train", resolution=side, depth=True
    )
    inst = square_dataset.instance("ball/000000")
    got = load_srn_instance(out / "ball_train" / inst.name)
    assert (got["H"], got["W"]) == (side, side)
    for i, v in enumerate(inst.views()):
        assert got["rgb"][i].shape == (side, side, 3)
        pc = (PROBES - got["poses"][i][:3, 3]) @ got["poses"][i][:3, :3]
        uv_int = pc[:, :2] / pc[:, 2:] * got["K_int"][0, 0] + got["K_int"][:2, 2]
        uv_ours, _ = cv.project(PROBES, v.K, v.c2w)
        np.testing.assert_allclose(uv_int + 0.5, uv_ours * side / v.width, atol=1e-6)
        # area-averaged: the mean colour is kept (to rounding)
        full = np.round(ds.composite(inst.load_rgba(i), (1.0, 1.0, 1.0)) * 255)
        assert abs(got["rgb"][i].mean() - full.mean()) < 1.0
        assert read_png(out / "ball_train" / inst.name / "depth" / f"{i:06d}.png").shape == (
            side,
            side,
        )
    with pytest.raises(ValueError, match="resolution"):
        export(square_dataset.root, "srn", tmp_path / "bad", resolution=3)


def test_srn_depth_range_for_pixelnerf(square_dataset: ds.Dataset, tmp_path: Path) -> None:
    """pixelNeRF's hard-coded chairs range: every foreground depth of the scaled scene inside."""
    out = export(square_dataset.root, "srn", tmp_path / "srn", depth=True, depth_range=(1.25, 2.75))
    scales = json.loads((out / SIDECAR).read_text())["scene_scales"]
    for split in ("train", "val", "test"):
        for iid in square_dataset.split(split):
            inst = square_dataset.instance(iid)
            d = out / f"{inst.class_name}_{split}" / inst.name
            s = float((d / "scene_scale.txt").read_text())
            assert s == scales[iid]
            got = load_srn_instance(d)
            for i, v in enumerate(inst.views()):
                np.testing.assert_allclose(got["poses"][i][:3, 3], s * v.c2w[:3, 3], atol=1e-9)
                depth = read_png(d / "depth" / f"{i:06d}.png") * 1e-4
                assert depth[depth > 0].min() >= 1.25 and depth.max() <= 2.75


def test_srn_rejects_what_it_cannot_express(dataset: ds.Dataset, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="square"):
        export(dataset.root, "srn", tmp_path / "srn")
    assert list(tmp_path.iterdir()) == []


# --- Occupancy Networks ----------------------------------------------------------------------


def load_onet(root: Path, split: str) -> list[dict]:
    """im2mesh Shapes3dDataset + PointsField(unpackbits=True) + PointCloudField."""
    import yaml

    metadata = yaml.safe_load((root / "metadata.yaml").read_text())
    categories = sorted(c for c in (p.name for p in root.iterdir()) if (root / c).is_dir())
    assert sorted(metadata) == categories and all(
        metadata[c] == {"id": c, "name": c} for c in categories
    )
    models = []
    for c in categories:
        for m in (root / c / f"{split}.lst").read_text().split("\n"):  # exactly as the original
            if not m and (root / c / f"{split}.lst").read_text() == "":
                continue  # an empty list file: nothing in this split
            with np.load(root / c / m / "points.npz") as z:
                pts = z["points"]
                occ = np.unpackbits(z["occupancies"])[: pts.shape[0]].astype(bool)
                loc, scale = z["loc"], z["scale"]
            with np.load(root / c / m / "pointcloud.npz") as z:
                surf, nrm = z["points"], z["normals"]
            models.append(
                {
                    "id": f"{c}/{m}",
                    "points": pts,
                    "occ": occ,
                    "loc": loc,
                    "scale": scale,
                    "surface": surf,
                    "normals": nrm,
                }
            )
    return models


def test_onet_round_trip(dataset: ds.Dataset, tmp_path: Path) -> None:
    out = export(dataset.root, "onet", tmp_path / "onet")
    assert (out / "ball" / "train.lst").read_text() == "000000"  # no trailing newline
    for split in ("train", "val", "test"):
        models = load_onet(out, split)
        assert sorted(m["id"] for m in models) == sorted(dataset.split(split))
        for m in models:
            inst = dataset.instance(m["id"])
            p, pc = inst.load_points(), inst.load_pointcloud()
            assert m["points"].dtype == np.float32
            np.testing.assert_array_equal(m["points"], p.points)
            np.testing.assert_array_equal(m["occ"], p.occupancies)
            np.testing.assert_allclose(m["loc"], LOC, atol=1e-7)
            assert float(m["scale"]) == pytest.approx(SCALE)
            np.testing.assert_array_equal(m["surface"], pc.points)
            np.testing.assert_array_equal(m["normals"], pc.normals)


def test_onet_y_up_float16_mesh(dataset: ds.Dataset, tmp_path: Path) -> None:
    import trimesh

    out = export(
        dataset.root, "onet", tmp_path / "onet", split="test", y_up=True, float16=True, mesh=True
    )
    assert (out / "ball" / "train.lst").read_text() == "" and (
        out / "ball" / "test.lst"
    ).read_text() == "000002"
    assert not (out / "pebble").exists()
    (m,) = load_onet(out, "test")
    inst = dataset.instance("ball/000002")
    p, pc = inst.load_points(), inst.load_pointcloud()
    assert m["points"].dtype == np.float16 and m["surface"].dtype == np.float16
    # (x, y, z) -> (x, z, -y), for points, normals and loc alike
    expected = np.stack([p.points[:, 0], p.points[:, 2], -p.points[:, 1]], -1)
    np.testing.assert_allclose(m["points"].astype(np.float32), expected, atol=1e-3)
    np.testing.assert_array_equal(m["occ"], p.occupancies)  # labels untouched by the rotation
    np.testing.assert_allclose(
        m["normals"].astype(np.float32), pc.normals @ Z_UP_TO_Y_UP.T, atol=1e-3
    )
    np.testing.assert_allclose(m["loc"], Z_UP_TO_Y_UP @ LOC, atol=1e-6)
    assert m["loc"].dtype == np.float32
    mesh = trimesh.load(out / "ball" / "000002" / "mesh.ply", process=False, force="mesh")
    src = inst.load_mesh()
    np.testing.assert_allclose(mesh.vertices, src.vertices @ Z_UP_TO_Y_UP.T, atol=1e-6)
    # still consistent: rotated points inside the rotated mesh are exactly the occupied ones
    inside = mesh.contains(m["points"].astype(np.float64))
    assert not (inside & ~m["occ"]).any()  # the icosphere is inscribed in the labelled sphere
    assert (inside == m["occ"]).mean() > 0.97
    # outward normals survive the rotation (a proper rotation keeps the winding)
    assert mesh.is_watertight and mesh.volume > 0


# --- IDR -------------------------------------------------------------------------------------


def rq3(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M = U @ Q with U upper triangular (positive diagonal), Q orthonormal: what
    cv2.decomposeProjectionMatrix does for P[:3, :3]."""
    J = np.flipud(np.eye(3))
    q, r = np.linalg.qr((J @ M).T)
    U, Q = J @ r.T @ J, J @ q.T
    D = np.diag(np.sign(np.diag(U)))
    return U @ D, D @ Q


def load_idr(d: Path) -> dict:
    """lioryariv/idr scene_dataset.py + rend_util.load_K_Rt_from_P: P = world_mat @ scale_mat,
    K, R from an RQ decomposition, pose = [R^T | camera centre] in the normalised frame."""
    n = len(sorted((d / "image").glob("*.png")))
    cams = dict(np.load(d / "cameras.npz"))
    out = {"n": n, "K": [], "pose": [], "world_mat": [], "scale_mat": [], "cams": cams}
    for i in range(n):
        world_mat, scale_mat = cams[f"world_mat_{i}"], cams[f"scale_mat_{i}"]
        P = (world_mat @ scale_mat)[:3, :4]
        K, Rw2c = rq3(P[:3, :3])
        centre = -np.linalg.solve(P[:3, :3], P[:, 3])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = Rw2c.T, centre
        out["K"].append(K / K[2, 2])
        out["pose"].append(pose)
        out["world_mat"].append(world_mat)
        out["scale_mat"].append(scale_mat)
    return out


def test_idr_round_trip(dataset: ds.Dataset, tmp_path: Path) -> None:
    out = export(dataset.root, "idr", tmp_path / "idr")
    for inst in dataset.instances():
        d = out / inst.id
        got = load_idr(d)
        views = inst.views()
        assert got["n"] == len(list((d / "mask").glob("*.png"))) == len(views)
        assert sorted(got["cams"]) == sorted(
            [f"world_mat_{i}" for i in range(N_VIEWS)] + [f"scale_mat_{i}" for i in range(N_VIEWS)]
        )
        S = got["scale_mat"][0]
        # the unit sphere holds the object: mesh vertices in the normalised frame have norm < 1
        verts = np.asarray(inst.load_mesh().vertices) * SCALE + LOC
        normed = (verts - S[:3, 3]) / S[0, 0]
        assert np.linalg.norm(normed, axis=1).max() == pytest.approx(1 / 1.1, rel=1e-6)
        np.testing.assert_allclose(S[:3, 3], LOC, atol=1e-6)  # sphere centred on the ball
        for i, v in enumerate(views):
            # K with integer pixel centres; normalised pose mapped back to the world by scale_mat
            np.testing.assert_allclose(
                got["K"][i] + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]), v.K, atol=1e-6
            )
            pose = got["pose"][i]
            np.testing.assert_allclose(pose[:3, :3], v.c2w[:3, :3], atol=1e-6)
            np.testing.assert_allclose(S[:3, :3] @ pose[:3, 3] + S[:3, 3], v.c2w[:3, 3], atol=1e-6)
            # d (x, y, 1) = P (X, 1) in integer-centre pixels: +0.5 gives ours
            pts = PROBES
            proj = np.c_[pts, np.ones(len(pts))] @ got["world_mat"][i].T
            assert_same_projection(pts, v, proj[:, :2] / proj[:, 2:3] + 0.5)
            image = read_png(d / "image" / f"{i:06d}.png")
            mask = read_png(d / "mask" / f"{i:06d}.png")
            alpha = inst.load_rgba(i)[..., 3]
            assert image.shape == (v.height, v.width, 3) and mask.shape == (v.height, v.width)
            np.testing.assert_array_equal(mask > 127.5, alpha >= 128)  # IDR's load_mask threshold
            assert (alpha == 100).sum() == 1 and (mask[alpha == 100] == 0).all()  # soft edge -> out
    assert (out / "ball" / "000000" / "cameras_sphere.npz").read_bytes() == (
        out / "ball" / "000000" / "cameras.npz"
    ).read_bytes()


# --- atomicity and bad input -----------------------------------------------------------------


#: A file each format reads, and how to break it.
BREAK = {"nerf": ds.CAMERAS, "srn": ds.CAMERAS, "idr": ds.CAMERAS, "onet": ds.POINTS}


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_invalid_dataset_leaves_nothing(tmp_path: Path, fmt: str) -> None:
    d = make_dataset(tmp_path / "data", W=16, H=16, shift=(0.0, 0.0))
    bad = d.instance("ball/000001").path(BREAK[fmt])
    if BREAK[fmt] == ds.CAMERAS:
        doc = json.loads(bad.read_text())
        doc["views"][2]["c2w"][0][0] += 2.0  # not a rigid transform
        bad.write_text(json.dumps(doc))
        problem = "views[2]"
    else:
        bad.write_bytes(b"not a zip file")
        problem = "not a readable .npz"
    (tmp_path / "exports").mkdir()
    target = tmp_path / "exports" / fmt
    with pytest.raises(ds.DatasetError) as e:
        export(d.root, fmt, target)
    assert str(e.value).startswith(str(bad)) and problem in str(e.value)
    assert list((tmp_path / "exports").iterdir()) == []  # no output, no temporary sibling either


def test_invalid_manifest(tmp_path: Path) -> None:
    d = make_dataset(tmp_path / "data", W=16, H=16)
    (d.root / ds.MANIFEST).write_text("{")
    with pytest.raises(ds.DatasetError, match=r"manifest\.json: not valid JSON"):
        export(d.root, "nerf", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_missing_image_names_the_file(tmp_path: Path) -> None:
    d = make_dataset(tmp_path / "data", W=16, H=16)
    png = d.instance("ball/000000").path("rgb/000003.png")
    png.unlink()
    with pytest.raises(ds.DatasetError, match=r"000003\.png: file is missing"):
        export(d.root, "idr", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_refuses_to_overwrite(dataset: ds.Dataset, tmp_path: Path) -> None:
    out = tmp_path / "onet"
    out.mkdir()
    export(dataset.root, "onet", out)  # an empty directory is fine
    with pytest.raises(ds.OutputError, match="holds an earlier export"):
        export(dataset.root, "onet", out, split="val")
    assert (out / "ball" / "000000").is_dir()  # untouched
    export(dataset.root, "onet", out, split="val", overwrite=True)
    assert not (out / "ball" / "000000").exists() and (out / "ball" / "000001").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onet"]
    with pytest.raises(ds.OutputError, match="contains the input"):
        export(dataset.root, "onet", dataset.root.parent, overwrite=True)
    with pytest.raises(ds.OutputError, match="is inside the input"):
        export(dataset.root, "onet", dataset.root / "exports", overwrite=True)
    assert not (dataset.root / "exports").exists()


def test_bad_arguments(dataset: ds.Dataset, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown export format"):
        export(dataset.root, "colmap", tmp_path / "x")
    with pytest.raises(ValueError, match="up_axis"):
        export(dataset.root, "nerf", tmp_path / "x", up_axis="x")
    with pytest.raises(ValueError, match="split"):
        export(dataset.root, "nerf", tmp_path / "x", split="training")
    with pytest.raises(TypeError, match="float16"):
        export(dataset.root, "nerf", tmp_path / "x", float16=True)
    assert list(tmp_path.iterdir()) == []


def test_import_pulls_in_no_torch_or_matplotlib() -> None:
    code = (
        f"import sys; sys.path.insert(0, {str(ROOT)!r}); import datagen.exporters, datagen.preview; "
        "bad = [m for m in ('torch', 'matplotlib', 'bpy') if m in sys.modules]; print(bad); sys.exit(bool(bad))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# --- untrusted input: ids and paths stay inside their roots, a user's folder is never replaced ---


def _tree(root: Path) -> dict[str, bytes | str]:
    """Every entry under ``root``: file bytes, link targets, or "dir" (for before/after checks)."""
    import os

    return {
        str(p.relative_to(root)): (
            "link:" + os.readlink(p) if p.is_symlink() else p.read_bytes() if p.is_file() else "dir"
        )
        for p in sorted(root.rglob("*"))
    }


@pytest.fixture()
def data_copy(dataset: ds.Dataset, tmp_path: Path) -> Path:
    import shutil

    root = tmp_path / "data"
    shutil.copytree(dataset.root, root)
    return root


def _cli_export(root: Path, out: Path, *extra: str) -> int:
    from datagen.cli import main

    return main(
        ["export", str(root), "--format", "nerf", str(out), "-o", "flavour=nerfstudio", *extra]
    )


@pytest.mark.parametrize("bad", ["../outside", "ball/../../outside", "/etc"])
def test_export_refuses_ids_that_escape(bad: str, data_copy: Path, tmp_path: Path, capsys) -> None:
    doc = json.loads((data_copy / ds.MANIFEST).read_text())
    doc["instances"][bad] = doc["instances"].pop("ball/000001")
    (data_copy / ds.MANIFEST).write_text(json.dumps(doc))
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "cameras.json").write_text("{}")
    before = _tree(tmp_path)
    assert _cli_export(data_copy, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert f"error: {data_copy / ds.MANIFEST}: instance id {bad!r} must be" in err
    assert _tree(tmp_path) == before


def test_export_refuses_an_image_symlinked_outside(data_copy: Path, tmp_path: Path, capsys) -> None:
    secret = tmp_path / "secret.png"
    png = data_copy / "ball" / "000000" / "rgb" / "000002.png"
    secret.write_bytes(png.read_bytes())
    png.unlink()
    png.symlink_to(secret)
    assert _cli_export(data_copy, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "views[2].rgb 'rgb/000002.png' resolves to" in err and "outside" in err
    assert not (tmp_path / "out").exists()


def test_export_null_near_names_cameras_json(data_copy: Path, tmp_path: Path, capsys) -> None:
    path = data_copy / "ball" / "000000" / ds.CAMERAS
    doc = json.loads(path.read_text())
    doc["views"][0]["near"] = None
    path.write_text(json.dumps(doc))
    assert _cli_export(data_copy, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert f"error: {path}: views[0].near must be a finite number, got None" in err
    assert "--option" not in err
    assert not (tmp_path / "out").exists()


def test_export_overwrite_never_replaces_a_user_folder(
    dataset: ds.Dataset, tmp_path: Path, capsys
) -> None:
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    before = _tree(user)
    assert _cli_export(dataset.root, user, "--overwrite") == 1
    assert f"error: {user}: exists and is not a dataset export" in capsys.readouterr().err
    assert _tree(user) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
