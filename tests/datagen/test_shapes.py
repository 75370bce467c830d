"""Procedural shapes and rooms: validity, determinism, frames, topology variety, documentation."""

from __future__ import annotations

import functools
import json
import pathlib

import manifold3d as m3d
import numpy as np
import pytest
import trimesh

from datagen.shapes import (
    CLASSES,
    bounding_normalisation,
    generate,
    generate_room,
    rebuild,
    sample_instance,
)
from datagen.shapes import room as room_mod
from datagen.shapes.sampling import TEXTURES

REQUIRED = ("chair", "table", "sofa", "lamp", "mug", "bottle", "car", "airplane")
SEEDS = range(20)
ROOM_SEEDS = range(5)
DOCS = pathlib.Path(__file__).resolve().parents[2] / "docs" / "SHAPES.md"


@functools.cache
def instance(cls: str, seed: int) -> tuple[dict, trimesh.Trimesh]:
    return generate(cls, seed)


@functools.cache
def room(seed: int) -> tuple[dict, trimesh.Trimesh, list]:
    return generate_room(seed)


def min_height(mesh: trimesh.Trimesh) -> float:
    """Smallest triangle height over its longest edge (mesh units)."""
    tri = mesh.triangles
    edges = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)
    return float((2.0 * mesh.area_faces / edges.max(axis=1)).min())


def to_manifold(mesh: trimesh.Trimesh) -> m3d.Manifold:
    mm = m3d.Mesh64(
        np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.uint64)
    )
    return m3d.Manifold(mm)


# --- registry and parameters ------------------------------------------------------------------


def test_registry_has_the_required_classes() -> None:
    assert set(REQUIRED) <= set(CLASSES)
    for name, cls in CLASSES.items():
        assert cls.name == name
        assert "Parameter space" in cls.doc


@pytest.mark.parametrize("cls", REQUIRED)
def test_params_are_plain_json_and_documented(cls: str) -> None:
    doc_text = DOCS.read_text()
    for seed in SEEDS:
        params = sample_instance(cls, seed)
        text = json.dumps(params, allow_nan=False)
        assert json.loads(text) == params
        for key, value in params["shape"].items():
            assert type(value) in (float, int, bool, str), (key, type(value))
            # Every parameter is documented in the class docstring and in docs/SHAPES.md.
            assert key in CLASSES[cls].doc, key
            assert f"`{key}`" in doc_text, key


@pytest.mark.parametrize("cls", REQUIRED)
def test_material_is_sampled_in_range(cls: str) -> None:
    seen = set()
    for seed in SEEDS:
        mat = sample_instance(cls, seed)["material"]
        for key in ("base_color", "secondary_color"):
            c = np.asarray(mat[key])
            assert c.shape == (3,) and np.all((c >= 0.0) & (c <= 1.0))
        assert 0.0 <= mat["roughness"] <= 1.0
        assert mat["texture"] in TEXTURES
        assert mat["texture_scale"] > 0.0
        seen.add(mat["texture"])
    assert len(seen) >= 2


def test_unknown_class_is_a_clear_error() -> None:
    with pytest.raises(KeyError, match="unknown shape class"):
        generate("teapot", 0)


# --- meshes -------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", REQUIRED)
def test_meshes_are_watertight_canonical_volumes(cls: str) -> None:
    for seed in SEEDS:
        params, mesh = instance(cls, seed)
        where = f"{cls} seed {seed}"
        assert mesh.is_watertight, where
        assert mesh.is_winding_consistent, where
        assert mesh.is_volume, where
        assert mesh.volume > 0.0, where  # outward normals
        assert mesh.body_count == 1, where  # one connected solid, no floating parts or voids
        assert 1_000 <= len(mesh.faces) <= 30_000, (where, len(mesh.faces))
        assert params["n_faces"] == len(mesh.faces)
        assert mesh.nondegenerate_faces().all(), where
        assert min_height(mesh) > 1e-8, where
        assert len(np.unique(np.sort(mesh.faces, axis=1), axis=0)) == len(mesh.faces), where
        lo, hi = mesh.bounds
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12, err_msg=where)
        assert abs((hi - lo).max() - 1.0) < 1e-12, where
        assert lo.min() >= -0.5 - 1e-12 and hi.max() <= 0.5 + 1e-12, where


@pytest.mark.parametrize("cls", REQUIRED)
def test_loc_scale_map_canonical_back_to_the_metric_build(cls: str) -> None:
    params, mesh = instance(cls, 3)
    metric = CLASSES[cls].build(params["shape"])
    np.testing.assert_allclose(
        mesh.vertices * params["scale"] + params["loc"], metric.vertices, atol=1e-12
    )
    np.testing.assert_array_equal(mesh.faces, metric.faces)
    # Metric builds stand on the floor, and have plausible real-world sizes.
    assert metric.bounds[0, 2] == 0.0
    size = {"mug": (0.05, 0.2), "bottle": (0.1, 0.4), "car": (3.0, 6.0), "airplane": (10.0, 60.0)}
    lo, hi = size.get(cls, (0.3, 3.5))
    assert lo < params["scale"] < hi


@pytest.mark.parametrize("cls", REQUIRED)
def test_same_seed_same_bytes(cls: str) -> None:
    for seed in (0, 7):
        p1, m1 = instance(cls, seed)
        p2, m2 = generate(cls, seed)  # a fresh build, not the cache
        assert json.dumps(p1, sort_keys=True) == json.dumps(p2, sort_keys=True)
        assert m1.vertices.tobytes() == m2.vertices.tobytes()
        assert m1.faces.tobytes() == m2.faces.tobytes()
        # params.json alone rebuilds the identical mesh.
        m3 = rebuild(json.loads(json.dumps(p1)))
        assert m1.vertices.tobytes() == m3.vertices.tobytes()
        assert m1.faces.tobytes() == m3.faces.tobytes()
    assert json.dumps(instance(cls, 0)[0]) != json.dumps(instance(cls, 1)[0])


# --- topology variety ---------------------------------------------------------------------------


def shapes_of(cls: str) -> list[dict]:
    return [instance(cls, s)[0]["shape"] for s in SEEDS]


def test_chairs_vary_in_topology() -> None:
    shapes = shapes_of("chair")
    assert {p["armrests"] for p in shapes} == {True, False}
    assert len({p["base_type"] for p in shapes}) >= 2
    assert len({p["back_style"] for p in shapes}) >= 2
    assert len({instance("chair", s)[1].euler_number for s in SEEDS}) >= 3


def test_mug_handle_changes_the_genus() -> None:
    by_handle = {True: set(), False: set()}
    for seed in SEEDS:
        params, mesh = instance("mug", seed)
        by_handle[params["shape"]["handle"]].add(mesh.euler_number)
    assert by_handle[True] == {0}  # genus 1: the handle is a real handle
    assert by_handle[False] == {2}  # genus 0


def test_other_classes_vary_in_their_discrete_choices() -> None:
    expect = {
        "table": ("top_shape", "base_type"),
        "sofa": ("n_seats", "arms"),
        "lamp": ("lamp_type", "shade"),
        "bottle": ("section", "cap"),
        "car": ("body_style", "wheel_style"),
        "airplane": ("tail_type", "engines", "wing_position"),
    }
    for cls, keys in expect.items():
        shapes = shapes_of(cls)
        for key in keys:
            assert len({p[key] for p in shapes}) >= 2, (cls, key)
    # Spoked wheels, spoilers and roof racks are handles: the cars' genus varies.
    assert len({instance("car", s)[1].euler_number for s in SEEDS}) >= 2
    assert len({instance("table", s)[1].euler_number for s in SEEDS}) >= 2


# --- frame conventions --------------------------------------------------------------------------


def top_slice(mesh: trimesh.Trimesh, frac: float = 0.1) -> np.ndarray:
    v = mesh.vertices
    return v[v[:, 2] > v[:, 2].max() - frac * np.ptp(v[:, 2])]


@pytest.mark.parametrize("cls", ["chair", "sofa"])
def test_seating_faces_minus_y(cls: str) -> None:
    # The backrest (the top of a chair or sofa) is at +Y, so the front faces -Y.
    for seed in SEEDS:
        mesh = instance(cls, seed)[1]
        assert top_slice(mesh)[:, 1].mean() > 0.05, seed


def test_airplane_nose_points_minus_y() -> None:
    for seed in SEEDS:
        mesh = instance("airplane", seed)[1]
        v = mesh.vertices
        assert np.ptp(v[:, 1]) >= np.ptp(v[:, 2])
        assert top_slice(mesh, 0.2)[:, 1].mean() > 0.2, seed  # the tail fin is aft (+Y)


def test_car_is_long_along_y_and_mug_handle_at_plus_x() -> None:
    for seed in SEEDS:
        car = instance("car", seed)[1]
        assert np.ptp(car.vertices[:, 1]) > 1.4 * np.ptp(car.vertices[:, 0])
        params, mug = instance("mug", seed)
        # The handle widens the box towards +X, so the rim (above the handle) sits at -X.
        rim_x = top_slice(mug, 0.05)[:, 0].mean()
        assert (rim_x < -0.02) if params["shape"]["handle"] else (abs(rim_x) < 1e-3), seed


# --- rooms --------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", ROOM_SEEDS)
def test_room_is_one_watertight_solid(seed: int) -> None:
    params, mesh, records = room(seed)
    assert mesh.is_watertight and mesh.is_volume and mesh.volume > 0.0
    assert mesh.body_count == 1
    assert mesh.nondegenerate_faces().all()
    assert 3 <= len(records) <= 8
    assert len(params["objects"]) == len(records)
    assert 2 <= len(params["room"]["walls"]) <= 3
    json.dumps(params, allow_nan=False)
    # Metric: the room is metres across; loc/scale map it into the unit cube.
    assert 3.0 <= params["room"]["size_x"] <= 6.0 and 3.0 <= params["room"]["size_y"] <= 6.0
    canonical = (mesh.vertices - params["loc"]) / params["scale"]
    assert abs(np.ptp(canonical, axis=0).max() - 1.0) < 1e-12
    assert np.abs(canonical).max() <= 0.5 + 1e-12
    loc, scale = bounding_normalisation(mesh.vertices)
    np.testing.assert_allclose(loc, params["loc"])
    assert scale == params["scale"]


@pytest.mark.parametrize("seed", ROOM_SEEDS)
def test_room_objects_do_not_intersect_and_stand_inside(seed: int) -> None:
    params, _, records = room(seed)
    solids = [to_manifold(r["mesh"]) for r in records]
    for i in range(len(solids)):
        for j in range(i + 1, len(solids)):
            assert (solids[i] ^ solids[j]).volume() == 0.0, (i, j)
    sx, sy = params["room"]["size_x"], params["room"]["size_y"]
    wt = params["room"]["wall_thickness"]
    for r in records:
        v = r["mesh"].vertices
        assert abs(v[:, 2].min() + room_mod.SINK) < 1e-12  # resting on (just in) the floor
        assert v[:, 0].min() > -sx / 2 and v[:, 0].max() < sx / 2
        assert v[:, 1].min() > -sy / 2 and v[:, 1].max() < sy / 2 - wt  # clear of the back wall
        # The record's pose reproduces the placed mesh from the object's canonical mesh.
        canonical = rebuild(r["instance"])
        m = np.asarray(r["world_from_canonical"])
        np.testing.assert_allclose(canonical.vertices @ m[:3, :3].T + m[:3, 3], v, atol=1e-9)
        assert r["class"] in room_mod.ROOM_CLASSES


def test_room_is_deterministic() -> None:
    p1, m1, r1 = room(2)
    p2, m2, r2 = generate_room(2)
    assert json.dumps(p1, sort_keys=True) == json.dumps(p2, sort_keys=True)
    assert m1.vertices.tobytes() == m2.vertices.tobytes()
    assert m1.faces.tobytes() == m2.faces.tobytes()
    assert [r["seed"] for r in r1] == [r["seed"] for r in r2]
    assert json.dumps(room(3)[0]) != json.dumps(p1)
