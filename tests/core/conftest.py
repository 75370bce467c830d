"""Tiny synthetic datasets in the project's format, built from analytic shapes.

Each instance is a sphere or a box in the canonical frame (longest side 1), placed in the world
with a loc and scale. points.npz labels come from the analytic inside test, pointcloud.npz from
analytic surface samples with outward normals, mesh.ply from trimesh.creation, and the views
(RGBA PNG, planar depth EXR, world normal EXR) from core.texture's rasteriser, colouring every
surface point with the smooth field :func:`colour_field` of its canonical position, so a test
knows the true colour of every surface point.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from datagen import conventions as cv
from datagen import dataset as ds

# Two of the machine's cores are shared with other jobs; tests must not spread out.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

PAD = 0.55  # half side of the padded unit cube (1 + padding 0.1) holding points.npz


def colour_field(p: np.ndarray) -> np.ndarray:
    """Smooth sRGB colour (N, 3) in [0.1, 0.9] of canonical positions (N, 3)."""
    p = np.asarray(p, dtype=np.float64)
    return np.stack(
        [
            0.5 + 0.4 * np.sin(3.0 * p[:, 0] + 0.5),
            0.5 + 0.4 * np.sin(2.5 * p[:, 1] - 0.3 + 2.0 * p[:, 2]),
            0.5 + 0.4 * np.cos(3.5 * p[:, 2] + 1.0 * p[:, 0]),
        ],
        axis=1,
    )


@dataclass
class Shape:
    """An analytic shape in the canonical frame: "sphere" (radius 0.5) or "box" (extents, max 1);
    or "mesh": a watertight canonical-frame ``solid`` (e.g. a datagen room), labelled and sampled
    by datagen's own supervision functions."""

    kind: str
    extents: tuple[float, float, float] = (1.0, 1.0, 1.0)
    solid: trimesh.Trimesh | None = None

    def inside(self, p: np.ndarray) -> np.ndarray:
        if self.kind == "mesh":
            from datagen.supervision import occupancy

            return occupancy(self.solid, p)
        if self.kind == "sphere":
            return np.linalg.norm(p, axis=1) < 0.5
        return np.all(np.abs(p) < np.asarray(self.extents) / 2, axis=1)

    def surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n points on the surface with outward unit normals."""
        if self.kind == "mesh":
            from datagen.supervision import sample_surface

            return sample_surface(self.solid, n, rng)
        if self.kind == "sphere":
            nrm = rng.normal(size=(n, 3))
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
            return 0.5 * nrm, nrm
        e = np.asarray(self.extents)
        areas = np.array([e[1] * e[2], e[0] * e[2], e[0] * e[1]] * 2)
        face = rng.choice(6, size=n, p=areas / areas.sum())
        axis, sign = face % 3, np.where(face < 3, 1.0, -1.0)
        pts = (rng.uniform(-0.5, 0.5, size=(n, 3))) * e
        pts[np.arange(n), axis] = sign * e[axis] / 2
        nrm = np.zeros((n, 3))
        nrm[np.arange(n), axis] = sign
        return pts, nrm

    def mesh(self) -> trimesh.Trimesh:
        if self.kind == "mesh":
            return self.solid
        if self.kind == "sphere":
            return trimesh.creation.icosphere(subdivisions=3, radius=0.5)
        # Subdivided so that the box has enough vertices for decimation/texturing tests.
        box = trimesh.creation.box(extents=self.extents)
        return box.subdivide().subdivide().subdivide()


@dataclass
class InstanceSpec:
    iid: str
    shape: Shape
    loc: tuple[float, float, float] = (0.0, 0.0, 0.5)
    scale: float = 1.0
    split: str = "train"
    seed: int = 0
    # Per-instance overrides to build bad inputs: "pointcloud_points" replaces the surface points.
    overrides: dict = field(default_factory=dict)


def ring_views(
    loc: np.ndarray,
    scale: float,
    n: int,
    size: int,
    fov: float = 40.0,
    elevation: float = 0.35,
    distance: float = 2.4,
    phase: float = 0.0,
) -> list[ds.View]:
    """n cameras on a ring around loc, looking at it, at ``distance * scale``."""
    views = []
    K = cv.K_from_fov(fov, size, size)
    for k in range(n):
        a = phase + 2 * np.pi * k / n
        d = np.array([np.cos(a), np.sin(a), elevation])
        eye = np.asarray(loc) + distance * scale * d / np.linalg.norm(d)
        views.append(
            ds.View(
                K=K,
                c2w=cv.look_at(eye, loc),
                width=size,
                height=size,
                near=0.5 * distance * scale,
                far=1.5 * distance * scale,
            )
        )
    return views


def render_view(
    world_mesh: trimesh.Trimesh, loc: np.ndarray, scale: float, view: ds.View
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgba uint8 (H, W, 4), planar depth (H, W), world normals (H, W, 3)) of a mesh whose
    surface colour is colour_field(canonical position)."""
    from core.texture import face_normals, interpolate, rasterize_mesh

    r = rasterize_mesh(
        world_mesh.vertices, world_mesh.faces, view.K, view.c2w, view.width, view.height
    )
    mask = r.mask
    rgba = np.zeros((view.height, view.width, 4), dtype=np.uint8)
    normal = np.zeros((view.height, view.width, 3), dtype=np.float32)
    if mask.any():
        world = interpolate(r, world_mesh.faces, world_mesh.vertices)
        colour = colour_field((world - loc) / scale)
        rgba[mask, :3] = np.round(colour * 255).astype(np.uint8)
        rgba[mask, 3] = 255
        normal[mask] = face_normals(world_mesh.vertices, world_mesh.faces)[r.face[mask]]
    return rgba, r.depth.astype(np.float32), normal


def write_instance(
    root: Path, spec: InstanceSpec, n_points: int, n_surface: int, n_views: int, image_size: int
) -> None:
    from PIL import Image

    rng = np.random.default_rng(spec.seed)
    loc = np.asarray(spec.loc, dtype=np.float64)
    with ds.atomic_instance_dir(root / spec.iid, ds.is_instance_dir) as tmp:
        ds.atomic_write_json(
            tmp / ds.PARAMS,
            {"kind": spec.shape.kind, "extents": list(spec.shape.extents), "seed": spec.seed},
        )
        mesh = spec.shape.mesh()
        ds.atomic_write_bytes(tmp / ds.MESH, mesh.export(file_type="ply"))
        pts = rng.uniform(-PAD, PAD, size=(n_points, 3)).astype(np.float32)
        ds.write_points(
            tmp / ds.POINTS,
            ds.Points(pts, spec.shape.inside(pts), loc.astype(np.float32), spec.scale),
        )
        surf, nrm = spec.shape.surface(n_surface, rng)
        surf = spec.overrides.get("pointcloud_points", surf)
        nrm = spec.overrides.get("pointcloud_normals", nrm)
        # Written with np.savez directly: the writer would (rightly) keep us from saving bad data.
        np.savez(
            tmp / ds.POINTCLOUD,
            points=np.asarray(surf, np.float32),
            normals=np.asarray(nrm, np.float32),
            loc=loc.astype(np.float32),
            scale=np.float32(spec.scale),
        )
        views = ring_views(loc, spec.scale, n_views, image_size, phase=0.3 * spec.seed)
        world = trimesh.Trimesh(mesh.vertices * spec.scale + loc, mesh.faces, process=False)
        for i, v in enumerate(views):
            rgba, depth, normal = render_view(world, loc, spec.scale, v)
            (tmp / "rgb").mkdir(exist_ok=True)
            Image.fromarray(rgba).save(tmp / f"rgb/{i:06d}.png")
            ds.write_depth(tmp / f"depth/{i:06d}.exr", depth)
            ds.write_normal(tmp / f"normal/{i:06d}.exr", normal)
            v.rgb, v.depth, v.normal = (
                f"rgb/{i:06d}.png",
                f"depth/{i:06d}.exr",
                f"normal/{i:06d}.exr",
            )
        ds.write_cameras(tmp / ds.CAMERAS, views)


DEFAULT_INSTANCES = (
    InstanceSpec(
        "sphere/000000", Shape("sphere"), loc=(0.1, -0.2, 0.5), scale=1.2, split="train", seed=1
    ),
    InstanceSpec(
        "box/000000",
        Shape("box", (1.0, 0.6, 0.4)),
        loc=(0.0, 0.3, 0.4),
        scale=0.8,
        split="train",
        seed=2,
    ),
    InstanceSpec(
        "box/000001",
        Shape("box", (0.5, 1.0, 0.7)),
        loc=(-0.2, 0.0, 0.6),
        scale=1.0,
        split="train",
        seed=3,
    ),
    InstanceSpec(
        "sphere/000001", Shape("sphere"), loc=(0.0, 0.0, 0.7), scale=1.4, split="val", seed=4
    ),
    InstanceSpec(
        "box/000002",
        Shape("box", (0.8, 0.9, 1.0)),
        loc=(0.3, 0.1, 0.5),
        scale=0.9,
        split="test",
        seed=5,
    ),
)


def make_synthetic_dataset(
    root: Path,
    instances: tuple[InstanceSpec, ...] | list[InstanceSpec] = DEFAULT_INSTANCES,
    n_points: int = 4096,
    n_surface: int = 20_000,
    n_views: int = 6,
    image_size: int = 48,
) -> ds.Dataset:
    """Write a dataset at ``root`` and return it opened (validated by the reader)."""
    root = Path(root)
    manifest = ds.new_manifest(
        seed=11,
        settings={"synthetic": True, "views": n_views},
        classes=sorted({s.iid.split("/")[0] for s in instances}),
        generator_version="tests",
        blender_version=None,
    )
    for s in instances:
        write_instance(root, s, n_points, n_surface, n_views, image_size)
        manifest["instances"][s.iid] = {"seed": s.seed, "status": "complete"}
    ds.atomic_write_json(root / ds.MANIFEST, manifest)
    ds.write_splits(root, {sp: [s.iid for s in instances if s.split == sp] for sp in ds.SPLITS})
    return ds.Dataset(root)


@pytest.fixture(scope="session", autouse=True)
def _private_cache_dir(tmp_path_factory: pytest.TempPathFactory):
    """Learned SAP's ground-truth grids go to a session temporary, never the user's cache."""
    old = os.environ.get("NS_CACHE_DIR")
    os.environ["NS_CACHE_DIR"] = str(tmp_path_factory.mktemp("ns-cache"))
    yield
    if old is None:
        os.environ.pop("NS_CACHE_DIR", None)
    else:
        os.environ["NS_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A read-only 5-instance dataset (3 train, 1 val, 1 test), shared by the session.
    Tests that change files copy it first (``copy_dataset``)."""
    root = tmp_path_factory.mktemp("synthetic") / "dataset"
    make_synthetic_dataset(root)
    return root


@pytest.fixture()
def copy_dataset(synthetic_dataset: Path, tmp_path: Path) -> Callable[[], Path]:
    """Returns a function that copies the shared dataset into this test's tmp_path."""

    def copy() -> Path:
        dst = tmp_path / "dataset-copy"
        shutil.copytree(synthetic_dataset, dst)
        return dst

    return copy


@pytest.fixture()
def make_dataset() -> Callable[..., ds.Dataset]:
    """The dataset builder itself, for tests that need other instances or sizes."""
    return make_synthetic_dataset


@pytest.fixture()
def synth():
    """This module's helpers (Shape, InstanceSpec, colour_field, ring_views, render_view,
    make_synthetic_dataset), since pytest's importlib mode cannot import a conftest by name."""
    import types

    return types.SimpleNamespace(
        Shape=Shape,
        InstanceSpec=InstanceSpec,
        colour_field=colour_field,
        ring_views=ring_views,
        render_view=render_view,
        make_synthetic_dataset=make_synthetic_dataset,
        DEFAULT_INSTANCES=DEFAULT_INSTANCES,
        TINY_ONET=dict(TINY_ONET),
        TINY_TRAIN=dict(TINY_TRAIN),
    )


#: A tiny ONet (a few thousand parameters) for fast trainer and CLI tests.
TINY_ONET = {
    "model.c_dim": 16,
    "model.encoder_hidden": 16,
    "model.decoder_hidden": 16,
    "data.n_points": 256,
    "data.n_inputs": 128,
    "extraction.resolution0": 8,
    "extraction.upsampling_steps": 1,
    "extraction.eval_batch": 20_000,
}
#: The trainer settings the tiny ONet trains with (the paper's batch 64 would be slow here).
TINY_TRAIN = {"lr": 1e-3, "batch_size": 2}


@pytest.fixture()
def tiny_onet_config():
    from core.methods.onet import ONetConfig
    from core.registry import replace_paths

    return replace_paths(ONetConfig(), TINY_ONET)


@pytest.fixture()
def tiny_onet_flags() -> list[str]:
    """TINY_ONET as ``train onet`` flags."""
    out = []
    for k, v in {**TINY_ONET, **TINY_TRAIN}.items():
        out += [f"--{k.replace('_', '-')}", str(v)]
    return out
