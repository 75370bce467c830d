"""core.texture: the rasteriser, decimation, UV unwrapping, baking from views, glb/obj export,
and baking real Cycles renders (datagen, in a subprocess) that re-render held-out views."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from core.bundle import to_world
from core.metrics import psnr
from core.texture import (
    ViewImage,
    bake_texture,
    bake_vertex_colours,
    blackman_harris_weights,
    decimate,
    downsample,
    load_view_images,
    rasterize,
    rasterize_mesh,
    render_textured,
    render_vertex_colours_rgba,
    sample_texture,
    texture_mesh,
    unwrap,
    view_filter_width,
    write_textured,
)
from datagen import conventions as cv
from datagen.dataset import Instance, composite

ROOT = Path(__file__).resolve().parents[2]

# ----------------------------------------------------------------------------------------------
# Rasteriser


def test_pixel_centre_coverage_of_a_square() -> None:
    # Two triangles covering [1, 4) x [2, 4): the pixels whose centres lie inside, and no others.
    sq = np.array([[[1, 2], [4, 2], [4, 4]], [[1, 2], [4, 4], [1, 4]]], dtype=float)
    r = rasterize(sq, 6, 5)
    expected = np.zeros((5, 6), bool)
    expected[2:4, 1:4] = True
    np.testing.assert_array_equal(r.mask, expected)
    # Barycentrics reproduce the pixel centre.
    ys, xs = np.nonzero(r.mask)
    corners = sq[r.face[r.mask]]
    recon = (corners * r.bary[r.mask][..., None]).sum(1)
    np.testing.assert_allclose(recon, np.stack([xs + 0.5, ys + 0.5], 1), atol=1e-9)


def test_depth_of_a_sphere_matches_ray_casting_and_occlusion_resolves() -> None:
    size = 96
    K = cv.K_from_fov(40, size, size)
    c2w = cv.look_at([2.0, 0.3, 0.4], [0.0, 0.0, 0.0])
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    r = rasterize_mesh(sphere.vertices, sphere.faces, K, c2w, size, size)
    # Analytic ray-sphere intersection through every pixel centre.
    rays = cv.camera_rays(K, size, size).reshape(-1, 3)
    d = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    centre = cv.world_to_camera(np.zeros((1, 3)), c2w)[0]
    b = d @ centre
    disc = b**2 - (centre @ centre - 0.25)
    hit = (disc > 0).reshape(size, size)
    depth = ((b - np.sqrt(np.maximum(disc, 0))) * d[:, 2]).reshape(size, size)
    assert (r.mask != hit).sum() <= 0.01 * hit.sum()  # silhouette pixels only
    # Away from the silhouette (where grazing rays turn tiny radial gaps into large depth gaps),
    # the icosphere's flat faces lie at most their sagitta (~1e-3 here) inside the sphere.
    interior = r.mask & ndimage.binary_erosion(hit, iterations=3)
    assert interior.sum() > 0.7 * hit.sum()
    assert np.abs(r.depth[interior] - depth[interior]).max() < 3e-3
    # A second, nearer sphere occludes the first where they overlap: the z-buffer keeps it.
    near = sphere.copy()
    near.vertices = near.vertices * 0.3 + np.array([1.2, 0.18, 0.24])  # on the line to the eye
    both_meshes = trimesh.util.concatenate([sphere, near])
    r2 = rasterize_mesh(both_meshes.vertices, both_meshes.faces, K, c2w, size, size)
    front = r2.face >= len(sphere.faces)
    assert front.sum() > 50
    assert np.all(r2.depth[front & r.mask] < r.depth[front & r.mask])


# ----------------------------------------------------------------------------------------------
# A textured synthetic object: colour known everywhere (colour_field of the canonical position)


LOC = np.array([0.2, -0.1, 0.6])
SCALE = 1.3


@pytest.fixture(scope="module")
def box_world() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.8)).subdivide().subdivide().subdivide()
    return trimesh.Trimesh(box.vertices * SCALE + LOC, box.faces, process=False)


def _views(synth, mesh, n: int, elevation: float, phase: float, size: int = 80) -> list[ViewImage]:
    out = []
    for v in synth.ring_views(LOC, SCALE, n, size, elevation=elevation, phase=phase):
        rgba, depth, _ = synth.render_view(mesh, LOC, SCALE, v)
        out.append(ViewImage(v.K, v.c2w, v.width, v.height, rgba / 255.0, depth.astype(float)))
    return out


def _heldout_psnr(uvmesh, texture, views: list[ViewImage]) -> list[float]:
    out = []
    for v in views:
        img, mask = render_textured(
            uvmesh.vertices, uvmesh.faces, uvmesh.uv, texture, v.K, v.c2w, v.width, v.height
        )
        fg = mask & (v.rgba[..., 3] > 0)
        assert fg.sum() > 0.1 * fg.size
        out.append(psnr(img[fg], v.rgba[..., :3][fg]))  # foreground only: no free background
    return out


def test_baked_ground_truth_reproduces_held_out_views(synth, box_world) -> None:
    train = (
        _views(synth, box_world, 8, 0.5, 0.0)
        + _views(synth, box_world, 8, -0.3, 0.4)
        + _views(synth, box_world, 3, 2.5, 0.1)
    )
    held_out = _views(synth, box_world, 3, 0.1, 0.9)  # azimuths and elevation not in train
    tm = texture_mesh(box_world.vertices, box_world.faces, train, max_faces=5000, size=256)
    assert tm.bake.stats["coverage"] > 0.99
    scores = _heldout_psnr(tm.mesh, tm.bake.texture, held_out)
    assert min(scores) >= 25.0, scores
    # The visibility test matters: without it, texels on the far side take colours of the near
    # side that hides them, and the held-out views get visibly worse.
    no_depth = bake_texture(tm.mesh, train, size=256, depth_tolerance_px=1e9)
    worse = _heldout_psnr(tm.mesh, no_depth.texture, held_out)
    assert max(worse) < min(scores) - 5.0, (scores, worse)
    print("held-out PSNR", scores, "without the depth test", worse)


def test_views_without_depth_use_the_mesh_own_depth(synth, box_world) -> None:
    train = _views(synth, box_world, 8, 0.5, 0.0) + _views(synth, box_world, 8, -0.3, 0.4)
    uvm = unwrap(box_world.vertices, box_world.faces, resolution=128)
    own = bake_texture(uvm, train, size=128, visibility="mesh")  # depth maps ignored
    for v in train:
        v.depth = None
    bake = bake_texture(uvm, train, size=128)
    np.testing.assert_array_equal(bake.texture, own.texture)
    scores = _heldout_psnr(uvm, bake.texture, _views(synth, box_world, 2, 0.1, 0.9))
    assert min(scores) >= 25.0, scores
    with pytest.raises(ValueError, match="visibility"):
        bake_texture(uvm, train, size=16, visibility="xray")


def test_vertex_colours_bake_the_known_field(synth, box_world) -> None:
    # The bench's baseline: colours at the vertices (no UVs), from the same visibility and weights.
    train = _views(synth, box_world, 8, 0.5, 0.0) + _views(synth, box_world, 8, -0.3, 0.4)
    colours = bake_vertex_colours(box_world.vertices, box_world.faces, train)
    want = synth.colour_field((box_world.vertices - LOC) / SCALE)
    assert np.abs(colours - want).mean() < 0.02, np.abs(colours - want).mean()
    v = train[0]
    rgba = render_vertex_colours_rgba(
        box_world.vertices,
        box_world.faces,
        colours,
        v.K,
        v.c2w,
        v.width,
        v.height,
        supersample=2,
        filter_width=1.5,
    )
    inside = (v.rgba[..., 3] > 0.99) & (rgba[..., 3] > 0.99)
    assert inside.sum() > 0.1 * inside.size
    assert psnr(rgba[..., :3][inside], v.rgba[..., :3][inside]) > 30.0


def test_decimate_and_unwrap(box_world) -> None:
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)  # 20,480 faces
    v, f = decimate(sphere.vertices, sphere.faces, 2000)
    assert 1500 <= len(f) <= 2000
    assert np.abs(np.linalg.norm(v, axis=1) - 0.5).max() < 0.02  # still the sphere
    _, same_f = decimate(sphere.vertices, sphere.faces, 10**6)
    assert len(same_f) == len(sphere.faces)
    uvm = unwrap(v, f, resolution=256)
    assert uvm.uv.min() >= 0.0 and uvm.uv.max() <= 1.0
    assert len(uvm.faces) == len(f)
    np.testing.assert_allclose(uvm.vertices, v[uvm.source])
    # Charts do not overlap: every face gets its own texels, none shared.
    tri = np.stack([uvm.uv[:, 0] * 256, (1 - uvm.uv[:, 1]) * 256], 1)[uvm.faces]
    area = 0.5 * np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    assert area.sum() < 256 * 256


def test_glb_and_obj_carry_the_texture_the_right_way_up(synth, box_world, tmp_path: Path) -> None:
    train = _views(synth, box_world, 8, 0.5, 0.0) + _views(synth, box_world, 8, -0.3, 0.4)
    tm = texture_mesh(box_world.vertices, box_world.faces, train, max_faces=5000, size=128)
    files = write_textured(tm.mesh, tm.bake.texture, tmp_path)
    assert files == {
        "mesh_glb": "mesh.glb",
        "mesh_obj": "mesh.obj",
        "mesh_mtl": "mesh.mtl",
        "texture": "texture.png",
    }
    # Face centroids: their true colour, against the colour the reloaded files assign there.
    rng = np.random.default_rng(0)
    picks = rng.choice(len(tm.mesh.faces), 200, replace=False)

    def check(mesh: trimesh.Trimesh) -> None:
        material = mesh.visual.material
        image = getattr(material, "baseColorTexture", None) or material.image  # glb: PBR
        img = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
        uv_c = mesh.visual.uv[mesh.faces[picks]].mean(1)
        got = sample_texture(img, uv_c)
        p = mesh.vertices[mesh.faces[picks]].mean(1)
        want = synth.colour_field((p - LOC) / SCALE)
        assert np.abs(got - want).mean() < 0.03, np.abs(got - want).mean()

    glb = trimesh.load(tmp_path / "mesh.glb", force="mesh", process=False)
    assert len(glb.faces) == len(tm.mesh.faces)
    # glTF is +Y up; trimesh loads it as written (no axis change for meshes without a node
    # transform), so vertex positions are the world coordinates we wrote.
    np.testing.assert_allclose(
        np.sort(glb.vertices, axis=0), np.sort(tm.mesh.vertices, axis=0), atol=1e-5
    )
    check(glb)
    obj = trimesh.load(tmp_path / "mesh.obj", force="mesh", process=False)
    check(obj)
    assert "map_Kd texture.png" in (tmp_path / "mesh.mtl").read_text()


# ----------------------------------------------------------------------------------------------
# Real renders: datagen's Cycles images (lit, 16 spp, anti-aliased, straight-alpha sRGB PNG)

#: (class, seed, texture): a checkered chair (thin legs and slats: many silhouette pixels) and a
#: mug with a noise texture, default lighting (randomised lights put glossy highlights of small
#: suns into some views, which no view-independent texture reproduces: see bench_texture.py).
REAL = [("chair", 3, "checker"), ("mug", 2, "noise")]
REAL_SETTINGS = {
    "views": 24,
    "resolution": 96,
    "samples": 16,
    "randomize_lights": False,
    "n_points": 2000,
    "n_surface": 5000,
}
HOLDOUT = 6  # views 5, 11, 17, 23 of the 24 on the sphere sampler are held out

RENDER_SCRIPT = """
import json, sys
from datagen.blender.render import render_instance
from datagen.settings import RenderSettings
for cls, seed, texture, settings, out in json.loads(sys.argv[1]):
    render_instance(cls, seed, RenderSettings(texture=texture, **settings), out)
"""


@pytest.fixture(scope="module")
def real_instances(tmp_path_factory) -> list[Instance]:
    """Small real instances rendered by datagen with Cycles, in a subprocess (bpy stays out of
    this torch process)."""
    # Pinned against real Cycles renders: this must run, so a venv without bpy fails here.
    assert importlib.util.find_spec("bpy") is not None, (
        "bpy is not installed in the torch-side venv"
    )
    root = tmp_path_factory.mktemp("real")
    jobs = [(c, seed, tex, REAL_SETTINGS, str(root / c / f"{c}_{seed}")) for c, seed, tex in REAL]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run(
        [sys.executable, "-c", RENDER_SCRIPT, json.dumps(jobs)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return [Instance(Path(out), f"{c}/{Path(out).name}") for c, _, _, _, out in jobs]


def test_blackman_harris_taps_are_cycles_filter() -> None:
    # Cycles' Blackman-Harris filter spans twice its width setting: 1.5 -> 3 px, symmetric.
    for s in (1, 2, 3, 4):
        j, w = blackman_harris_weights(1.5, s)
        x = (j + 0.5) / s if s % 2 == 0 else j / s
        assert np.isclose(w.sum(), 1.0) and np.all(w > 0)
        assert np.abs(x).max() < 1.5 and np.abs(x).max() > 1.5 - 1.0 / s - 1e-9
        np.testing.assert_allclose(w, w[::-1])
        np.testing.assert_allclose((w * x).sum(), 0.0, atol=1e-12)
    # Box and filtered downsampling keep a constant image constant (away from the border).
    img = np.ones((32, 32, 1))
    np.testing.assert_allclose(downsample(img, 4), 1.0)
    np.testing.assert_allclose(downsample(img, 4, 1.5)[2:-2, 2:-2], 1.0)


def _score(tm, view: ViewImage, **render) -> tuple[float, float]:
    """(whole-image, foreground) PSNR of a re-render against the view's image on white.
    Foreground: the pixels the object fully covers in the dataset's image (alpha 1)."""
    img, _ = render_textured(
        tm.vertices,
        tm.faces,
        tm.uv,
        tm.texture,
        view.K,
        view.c2w,
        view.width,
        view.height,
        **render,
    )
    gt = composite(np.round(view.rgba * 255).astype(np.uint8))
    fg = view.rgba[..., 3] > 0.99
    assert fg.sum() > 0.05 * fg.size
    return psnr(img, gt), psnr(img[fg], gt[fg])


def test_baked_ground_truth_reproduces_held_out_cycles_views(
    real_instances, capsys, record_property
) -> None:
    from types import SimpleNamespace

    lines, results = [], {}
    for inst in real_instances:
        views = load_view_images(inst)
        assert len(views) == 24 and all(v.depth is not None for v in views)
        train = [v for i, v in enumerate(views) if i % HOLDOUT != HOLDOUT - 1]
        held = [(i, v) for i, v in enumerate(views) if i % HOLDOUT == HOLDOUT - 1]
        pts = inst.load_points()
        mesh = to_world(inst.load_mesh(), pts.loc, pts.scale)
        tm = texture_mesh(mesh.vertices, mesh.faces, train, max_faces=20_000, size=512)
        assert len(tm.mesh.faces) == len(mesh.faces)  # the ground truth is small: not decimated
        assert tm.bake.stats["coverage"] > 0.8, tm.bake.stats  # undersides no view saw: filled
        width = view_filter_width(inst)
        assert width == 1.5  # datagen's image pass: Blackman-Harris 1.5
        baked = SimpleNamespace(
            vertices=tm.mesh.vertices, faces=tm.mesh.faces, uv=tm.mesh.uv, texture=tm.bake.texture
        )
        no_depth = SimpleNamespace(
            **{
                **vars(baked),
                "texture": bake_texture(tm.mesh, train, size=512, depth_tolerance_px=1e9).texture,
            }
        )
        rows = []
        for i, v in held:
            whole, fg = _score(baked, v, supersample=4, filter_width=width)
            aliased, _ = _score(baked, v)  # one sample per pixel, as before
            _, fg_no_depth = _score(no_depth, v, supersample=4, filter_width=width)
            rows.append((i, whole, fg, aliased, fg_no_depth))
            lines.append(
                f"{inst.id} view {i:2d}: whole {whole:5.2f} dB, foreground {fg:5.2f} dB "
                f"(aliased re-render: whole {aliased:5.2f}; no depth test: foreground "
                f"{fg_no_depth:5.2f})"
            )
        results[inst.id] = rows
        record_property(
            f"psnr_{inst.id}", [(i, round(w, 2), round(f, 2)) for i, w, f, _, _ in rows]
        )
    with capsys.disabled():
        print("\nheld-out PSNR, textured ground truth vs Cycles (20 views baked, 4 held out):")
        print("\n".join("  " + line for line in lines))
    for name, rows in results.items():
        whole, fg, aliased, fg_no_depth = (np.array(c) for c in list(zip(*rows, strict=True))[1:])
        # The test: every held-out view at 25 dB or better, on the whole image.
        assert whole.min() >= 25.0, (name, rows)
        assert fg.mean() >= 25.0, (name, rows)
        # What matters: anti-aliased silhouettes like Cycles' (a re-render with one sample per
        # pixel loses several dB along every edge) and the depth test on the foreground.
        assert whole.mean() > aliased.mean() + 3.0, (name, rows)
        assert fg.mean() > fg_no_depth.mean() + 2.0, (name, rows)
