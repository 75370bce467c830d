"""core.texture: the rasteriser, decimation, UV unwrapping, baking from views, glb/obj export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from core.metrics import psnr
from core.texture import (
    ViewImage,
    bake_texture,
    decimate,
    rasterize,
    rasterize_mesh,
    render_textured,
    sample_texture,
    texture_mesh,
    unwrap,
    write_textured,
)
from datagen import conventions as cv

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
        img, mask = render_textured(uvmesh.vertices, uvmesh.faces, uvmesh.uv, texture, v.K, v.c2w,
                                    v.width, v.height)
        fg = mask & (v.rgba[..., 3] > 0)
        assert fg.sum() > 0.1 * fg.size
        out.append(psnr(img[fg], v.rgba[..., :3][fg]))  # foreground only: no free background
    return out


def test_baked_ground_truth_reproduces_held_out_views(synth, box_world) -> None:
    train = (_views(synth, box_world, 8, 0.5, 0.0) + _views(synth, box_world, 8, -0.3, 0.4)
             + _views(synth, box_world, 3, 2.5, 0.1))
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
    assert files == {"mesh_glb": "mesh.glb", "mesh_obj": "mesh.obj", "mesh_mtl": "mesh.mtl",
                     "texture": "texture.png"}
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
    np.testing.assert_allclose(np.sort(glb.vertices, axis=0), np.sort(tm.mesh.vertices, axis=0), atol=1e-5)
    check(glb)
    obj = trimesh.load(tmp_path / "mesh.obj", force="mesh", process=False)
    check(obj)
    assert "map_Kd texture.png" in (tmp_path / "mesh.mtl").read_text()
