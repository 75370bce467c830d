"""Procedural shape classes (bpy-free): seeded parameters -> watertight metric mesh -> unit cube.

Usage::

    from datagen.shapes import CLASSES, generate
    params, mesh = generate("chair", seed=7)      # mesh in the canonical frame
    metric = CLASSES["chair"].build(params["shape"])  # the same solid in metres

Every class builds its solid as a manifold3d boolean union of closed primitives, so the mesh is
watertight, self-intersection free and has no interior faces by construction; Blender renders
exactly this mesh (no modifiers), so the ground-truth mesh is the rendered geometry.

Frames (see ``docs/SHAPES.md``):
    metric     what ``build`` returns: metres, +Z up, standing on z = 0, front facing -Y.
    canonical  what ``generate`` returns: the tight bounding box centred at the origin with its
               longest side exactly 1 (inside [-0.5, 0.5]^3); same axes (+Z up, front -Y).
    ``metric = canonical * scale + loc`` with ``params["loc"]`` (3 floats, m) and
    ``params["scale"]`` (float, m), as ``loc``/``scale`` in Occupancy Networks' npz files.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

from .. import conventions as cv
from . import airplane, bottle, car, chair, lamp, mug, sofa, table
from .primitives import Manifold, ShapeBuildError, to_trimesh
from .sampling import sample_material

#: Bumped whenever a class's parameter space or build changes what a given seed produces.
SHAPES_VERSION = "1"


@dataclass(frozen=True)
class ShapeClass:
    """One procedural object class.

    ``sample_params(rng)`` draws a JSON-serialisable parameter dict; ``build(params)`` turns it
    into the metric mesh, deterministically; ``build_manifold`` returns the manifold3d solid
    (rooms place and union solids before converting). ``doc`` documents the parameter space.
    """

    name: str
    sample_params: Callable[[np.random.Generator], dict[str, Any]]
    build_manifold: Callable[[dict[str, Any]], Manifold]
    doc: str

    def build(self, params: dict[str, Any]) -> trimesh.Trimesh:
        """Metric mesh (m, +Z up, standing on z = 0, front -Y) of the shape ``params``."""
        mesh = to_trimesh(self.build_manifold(params))
        # Cleaning may lift the lowest vertex by a hair; "standing on z = 0" stays exact.
        mesh.vertices[:, 2] -= mesh.vertices[:, 2].min()
        return mesh


def _register(module: Any) -> ShapeClass:
    return ShapeClass(
        module.NAME, module.sample_params, module.build_manifold, module.__doc__ or ""
    )


#: Registry of object classes by name.
CLASSES: dict[str, ShapeClass] = {
    c.name: c for c in map(_register, (chair, table, sofa, lamp, mug, bottle, car, airplane))
}


def bounding_normalisation(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """``(loc, scale)`` of the tight bounding box of ``vertices`` (N, 3).

    ``loc`` (3,) is the box centre and ``scale`` its longest side, so that
    ``canonical = (vertices - loc) / scale`` lies in [-0.5, 0.5]^3 with one side of length 1
    (:func:`datagen.conventions.canonical_frame`).
    """
    return cv.canonical_frame(vertices)


def to_canonical(mesh: trimesh.Trimesh, loc: Any, scale: float) -> trimesh.Trimesh:
    """``mesh`` mapped by ``(v - loc) / scale`` (faces unchanged, no processing)."""
    verts = cv.world_to_canonical(mesh.vertices, loc, scale)
    return trimesh.Trimesh(verts, np.asarray(mesh.faces).copy(), process=False)


def sample_instance(class_name: str, seed: int) -> dict[str, Any]:
    """The parameters of instance ``seed`` of ``class_name``, without building it.

    Shape parameters are drawn first, then the material, all from
    ``numpy.random.default_rng(seed)``.
    """
    if class_name not in CLASSES:
        raise KeyError(f"unknown shape class {class_name!r}; known: {sorted(CLASSES)}")
    rng = np.random.default_rng(seed)
    shape = CLASSES[class_name].sample_params(rng)
    material = sample_material(rng)
    return {
        "class": class_name,
        "seed": int(seed),
        "shapes_version": SHAPES_VERSION,
        "shape": shape,
        "material": material,
    }


def generate(class_name: str, seed: int) -> tuple[dict[str, Any], trimesh.Trimesh]:
    """Instance ``seed`` of ``class_name``: its parameters and its mesh in the canonical frame.

    Returns ``(params, mesh)``. ``params`` (JSON-serialisable) holds ``class``, ``seed``,
    ``shapes_version``, ``shape`` (the class parameters), ``material`` (base_color and
    secondary_color in linear RGB, roughness, texture, texture_scale), ``loc`` (3 floats, m) and
    ``scale`` (float, m) with ``metric = canonical * scale + loc``, and ``n_faces``. ``mesh`` is
    watertight with outward normals, +Z up, front facing -Y, inside [-0.5, 0.5]^3 with its longest
    bounding-box side equal to 1.
    """
    params = sample_instance(class_name, seed)
    metric = CLASSES[class_name].build(params["shape"])
    loc, scale = bounding_normalisation(metric.vertices)
    params["loc"] = [float(x) for x in loc]
    params["scale"] = float(scale)
    params["n_faces"] = len(metric.faces)
    # Fail here, not in a renderer hours later, if a value is not plain JSON.
    json.dumps(params, allow_nan=False)
    return params, to_canonical(metric, loc, scale)


def rebuild(params: dict[str, Any]) -> trimesh.Trimesh:
    """The canonical mesh described by a ``params`` dict from :func:`generate` (or its JSON)."""
    metric = CLASSES[params["class"]].build(params["shape"])
    return to_canonical(metric, params["loc"], params["scale"])


# Last, because room.py uses generate() and the helpers above.
from .room import generate_room  # noqa: E402

__all__ = [
    "CLASSES",
    "SHAPES_VERSION",
    "ShapeBuildError",
    "ShapeClass",
    "bounding_normalisation",
    "generate",
    "generate_room",
    "rebuild",
    "sample_instance",
    "to_canonical",
]
