"""Rooms: a floor slab, two or three walls and 3-8 furniture objects, as one watertight mesh.

Units are metres throughout (scene-level data keep metric units, see CONVENTIONS.md). The world
frame is Blender's: +Z up; the floor's top is z = 0 and the room is centred on the origin in x, y.
The open side is always the front (-Y), where cameras look in from; the back wall is at +Y.

Parameter space:

=================  ==========================================================================
key                range / choices
=================  ==========================================================================
size_x, size_y     3.0 - 6.0 m (outer floor size)
wall_height        2.4 - 3.0 m above the floor
wall_thickness     0.08 - 0.15 m
floor_thickness    0.08 - 0.15 m (the slab runs from -floor_thickness to 0)
walls              ["back", "left"] | ["back", "right"] | ["back", "left", "right"]
                   (left = -X, right = +X; two walls 0.5, three 0.5)
n_objects_target   3 - 8 (placement draws other objects until it is met or 24 were drawn;
                   at least 3 are always placed)
objects            chair 0.4 | table 0.25 | sofa 0.15 | lamp 0.2, each an instance of
                   :func:`datagen.shapes.generate` (its own seed), yawed about +Z (aligned to
                   a wall +- 5 degrees with probability 0.5, else uniform) and placed on the floor
floor_material     a material as for objects (:func:`.sampling.sample_material`)
wall_material      likewise, for all walls
=================  ==========================================================================

Objects are built at metric size by their classes (a chair is ~0.9 m tall, a table ~0.75 m), so
no rescaling happens here. They never interpenetrate: each object's footprint (the 2D convex hull
of its vertices), grown by :data:`GAP` / 2, must not overlap any other, nor the walls. Each sinks
:data:`SINK` into the floor slab so the union is one connected, watertight solid.
"""

from __future__ import annotations

import json
from typing import Any

import manifold3d as m3d
import numpy as np
import trimesh

from .. import conventions as cv
from . import primitives as g
from .sampling import ParamSampler, sample_material

#: Classes that furnish rooms, and their probabilities (cars and airplanes stay outdoors).
ROOM_CLASSES = ("chair", "table", "sofa", "lamp")
ROOM_CLASS_P = (0.4, 0.25, 0.15, 0.2)
#: Minimum free distance between two objects' footprints, and between objects and walls (m).
GAP = 0.05
#: How deep objects sit in the floor slab (m): enough overlap for the union to fuse them.
SINK = 0.005
#: Poses tried per object before another object is drawn.
POSE_TRIES = 40
#: Objects drawn at most per room (the loop stops earlier once the target is placed).
MAX_DRAWS = 24


def _solid_from_trimesh(mesh: trimesh.Trimesh) -> g.Manifold:
    solid = g.Manifold(
        m3d.Mesh64(np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.uint64))
    )
    if solid.status() != m3d.Error.NoError or solid.is_empty():
        raise g.ShapeBuildError(f"object mesh is not a valid manifold ({solid.status()})")
    return solid


def _footprint(points_xy: np.ndarray) -> np.ndarray:
    """Convex hull (K, 2) of 2D points, counter-clockwise."""
    hull = g.CrossSection.hull_points([tuple(map(float, p)) for p in points_xy])
    return np.asarray(hull.to_polygons()[0], dtype=np.float64)


def _rot_z(yaw_deg: float) -> np.ndarray:
    return g.rot_z(yaw_deg)


def _world_from_canonical(
    yaw_deg: float, t: np.ndarray, loc: np.ndarray, scale: float
) -> np.ndarray:
    """4x4 world-from-canonical matrix: world = R (canonical * scale + loc) + t."""
    r = _rot_z(yaw_deg)
    m = np.eye(4)
    m[:3, :3] = r * scale
    m[:3, 3] = r @ loc + t
    return m


def generate_room(seed: int) -> tuple[dict[str, Any], trimesh.Trimesh, list[dict[str, Any]]]:
    """Room ``seed``: its parameters, the union mesh in metres (world frame) and its objects.

    Returns ``(params, mesh, records)``:

    - ``params`` (JSON-serialisable): ``kind`` ("room"), ``seed``, ``shapes_version``, ``room``
      (sizes and walls), ``floor_material``, ``wall_material``, ``objects`` (per object: class,
      seed, yaw_deg, translation (m), world_from_canonical (4x4 nested list), and ``instance``,
      the object's full parameters as :func:`datagen.shapes.generate` returns them), ``loc``
      (3 floats, m) and ``scale`` (m) with ``canonical = (world - loc) / scale`` inside the unit
      cube, and ``n_faces``.
    - ``mesh``: the watertight union of floor, walls and objects, metres, world frame.
    - ``records``: per object the same entries as ``params["objects"]`` plus ``mesh`` (the
      placed object alone, metres, world frame: exactly its part of the union before fusing)
      and ``footprint`` ((K, 2) convex hull in the floor plane, m).
    """
    # Imported here, not at the top: the package's __init__ imports this module to export it.
    from . import SHAPES_VERSION, bounding_normalisation, generate

    rng = np.random.default_rng(seed)
    s = ParamSampler(rng)
    sx, sy = s.uniform(3.0, 6.0), s.uniform(3.0, 6.0)
    wh, wt, ft = s.uniform(2.4, 3.0), s.uniform(0.08, 0.15), s.uniform(0.08, 0.15)
    walls = s.choice(
        [["back", "left"], ["back", "right"], ["back", "left", "right"]], p=[0.25, 0.25, 0.5]
    )
    floor_material = sample_material(rng)
    wall_material = sample_material(rng)
    n_target = s.integer(3, 8)

    # Free floor area for objects (x0, y0, x1, y1), inside the walls by GAP.
    x0 = -sx / 2 + (wt if "left" in walls else 0.0) + GAP
    x1 = sx / 2 - (wt if "right" in walls else 0.0) - GAP
    y0 = -sy / 2 + GAP
    y1 = sy / 2 - wt - GAP

    placed: list[dict[str, Any]] = []
    shapes: list[g.CrossSection] = []
    for draw in range(MAX_DRAWS):
        if len(placed) >= n_target:
            break
        # Once enough draws failed, fall back to the small classes so that 3 objects always fit.
        small_only = len(placed) < 3 and draw >= MAX_DRAWS // 2
        cls = (
            s.choice(["chair", "lamp"])
            if small_only
            else s.choice(list(ROOM_CLASSES), p=ROOM_CLASS_P)
        )
        obj_seed = int(rng.integers(0, 2**31 - 1))
        inst, canonical = generate(cls, obj_seed)
        loc, scale = np.asarray(inst["loc"]), float(inst["scale"])
        metric = cv.canonical_to_world(canonical.vertices, loc, scale)
        hull_local = _footprint(metric[:, :2])
        for _try in range(POSE_TRIES):
            if s.flag(0.5):
                yaw = 90.0 * s.integer(0, 3) + s.uniform(-5.0, 5.0)
            else:
                yaw = s.uniform(0.0, 360.0)
            r2 = _rot_z(yaw)[:2, :2]
            hull = hull_local @ r2.T
            lo, hi = hull.min(axis=0), hull.max(axis=0)
            if hi[0] - lo[0] > x1 - x0 or hi[1] - lo[1] > y1 - y0:
                continue
            tx = s.uniform(x0 - lo[0], x1 - hi[0])
            ty = s.uniform(y0 - lo[1], y1 - hi[1])
            hull_w = hull + np.array([tx, ty])
            region = g.polygon(hull_w.tolist()).offset(GAP / 2, m3d.JoinType.Round, 2.0, 16)
            if any((region ^ other).area() > 0.0 for other in shapes):
                continue
            t = np.array([tx, ty, -SINK - float(metric[:, 2].min())])
            world_v = metric @ _rot_z(yaw).T + t
            obj_mesh = trimesh.Trimesh(world_v, np.asarray(canonical.faces).copy(), process=False)
            shapes.append(region)
            placed.append(
                {
                    "class": cls,
                    "seed": obj_seed,
                    "yaw_deg": float(yaw),
                    "translation": [float(v) for v in t],
                    "world_from_canonical": _world_from_canonical(yaw, t, loc, scale).tolist(),
                    "instance": inst,
                    "mesh": obj_mesh,
                    "footprint": hull_w,
                }
            )
            break
    if len(placed) < 3:
        raise g.ShapeBuildError(f"room {seed}: placed only {len(placed)} objects")

    floor = g.box_minmax((-sx / 2, -sy / 2, -ft), (sx / 2, sy / 2, 0.0))
    parts = [floor]
    if "back" in walls:
        parts.append(g.box_minmax((-sx / 2, sy / 2 - wt, -ft), (sx / 2, sy / 2, wh)))
    if "left" in walls:
        parts.append(g.box_minmax((-sx / 2, -sy / 2, -ft), (-sx / 2 + wt, sy / 2, wh)))
    if "right" in walls:
        parts.append(g.box_minmax((sx / 2 - wt, -sy / 2, -ft), (sx / 2, sy / 2, wh)))
    parts += [_solid_from_trimesh(rec["mesh"]) for rec in placed]
    mesh = g.to_trimesh(g.union(parts))

    loc, scale = bounding_normalisation(mesh.vertices)
    objects = [{k: v for k, v in rec.items() if k not in ("mesh", "footprint")} for rec in placed]
    params: dict[str, Any] = {
        "kind": "room",
        "seed": int(seed),
        "shapes_version": SHAPES_VERSION,
        "room": {
            "size_x": sx,
            "size_y": sy,
            "wall_height": wh,
            "wall_thickness": wt,
            "floor_thickness": ft,
            "walls": list(walls),
            "n_objects_target": n_target,
        },
        "floor_material": floor_material,
        "wall_material": wall_material,
        "objects": objects,
        "loc": [float(v) for v in loc],
        "scale": float(scale),
        "n_faces": len(mesh.faces),
    }
    json.dumps(params, allow_nan=False)
    return params, mesh, placed
