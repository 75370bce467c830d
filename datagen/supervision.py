"""Ground-truth 3D supervision (bpy-free): occupancy labels and oriented surface point clouds.

Everything here works in the frame of the mesh it is given; for the dataset that is the canonical
unit-cube frame (objects: ``datagen.shapes.generate``; rooms: ``(world - loc) / scale``), so the
``padding`` of the query box is in canonical units, as in Occupancy Networks.

Occupancy has two implementations that must agree (a test checks it):

- :func:`occupancy`, the fast path: libigl's fast winding number (Barnes-Hut, Barill et al.
  2018), inside where the winding number exceeds 0.5. It has no rays to graze edges (what makes
  ray-parity tests flip labels) and degrades gracefully on small defects.
- :func:`occupancy_reference`: trimesh's ``Trimesh.contains`` (ray parity, Embree-backed when
  ``embreex`` is installed; without it, it is about 100 times slower).

Both require a watertight mesh; they raise ``ValueError`` otherwise, because the labels of a
leaky mesh mean nothing and a silent wrong label is worse than a crash at data time.
"""

from __future__ import annotations

from typing import Any

import igl
import numpy as np
import trimesh

from .surface import sample_surface as sample_mesh_surface

#: Query points are labelled in chunks of this many, to bound the memory of the winding number.
CHUNK = 1_000_000
#: libigl accuracy scales (Barnes-Hut beta) of the two winding-number passes, and the band around
#: 0.5 in which the coarse value is not trusted. Measured over 25 generated meshes and rooms
#: (uniform and near-surface queries): coarse-vs-fine error <= 0.27 (< the band 0.45), and the
#: band holds 0.1 - 4 % of uniform queries, so the coarse pass sets the cost.
COARSE_ACCURACY = 1.0
FINE_ACCURACY = 2.0
RECHECK_BAND = 0.45


def _rng(rng: np.random.Generator | int) -> np.random.Generator:
    # default_rng passes a Generator through unchanged and seeds a new one from an int.
    return np.random.default_rng(rng)


def _require_watertight(mesh: trimesh.Trimesh) -> None:
    if not mesh.is_watertight:
        raise ValueError("occupancy needs a watertight mesh (every edge shared by two faces)")


def sample_uniform_points(
    n: int, padding: float = 0.1, *, rng: np.random.Generator | int
) -> np.ndarray:
    """``n`` points uniform in the padded unit cube, float32 (n, 3), canonical units.

    The box is ``[-(1 + padding) / 2, (1 + padding) / 2]^3``: a cube of side ``1 + padding``
    around the unit cube, as Occupancy Networks sample their ``points.npz``.
    """
    box = 1.0 + padding
    return (box * (_rng(rng).random((n, 3)) - 0.5)).astype(np.float32)


def sample_surface(
    mesh: trimesh.Trimesh, n: int, rng: np.random.Generator | int
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform on the surface (area-weighted) and their outward face normals.

    Returns ``(points, normals)``, both float32 (n, 3), in the mesh's frame; normals are unit
    length and point outward for a mesh of positive volume (all meshes of ``datagen.shapes``).
    The sampler is :func:`datagen.surface.sample_surface` (numpy only, the add-on's too).
    """
    points, normals, _ = sample_mesh_surface(mesh.vertices, mesh.faces, n, _rng(rng))
    return points.astype(np.float32), normals.astype(np.float32)


def sample_near_surface_points(
    mesh: trimesh.Trimesh, n: int, sigma: float, rng: np.random.Generator | int
) -> np.ndarray:
    """``n`` surface samples displaced by isotropic Gaussian noise of std ``sigma``, float32 (n, 3).

    ``sigma`` is in the mesh's units (canonical: 0.01 = 1 % of the object's size). These
    concentrate labels where the occupancy changes, which uniform samples hit rarely.
    """
    g = _rng(rng)
    points, _, _ = sample_mesh_surface(mesh.vertices, mesh.faces, n, g)
    return (points + g.normal(0.0, sigma, size=points.shape)).astype(np.float32)


def occupancy(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Inside/outside labels of ``points`` (N, 3) for a watertight ``mesh``: bool (N,).

    Fast path: generalised winding number > 0.5, from libigl's Barnes-Hut fast winding number
    (``igl.FastWindingNumberBVH``, built once per call), in two passes. A coarse pass (accuracy
    scale :data:`COARSE_ACCURACY`) labels every point; the few whose winding number lies within
    :data:`RECHECK_BAND` of 0.5 are evaluated again at libigl's recommended accuracy
    (:data:`FINE_ACCURACY`). On this project's meshes the coarse pass strays from the fine one by
    at most 0.27 (the fine one from an integer by about 0.01), so a point outside the band cannot
    change sides. The points are labelled as given: pass the float32 points you store.
    """
    _require_watertight(mesh)
    verts = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    q = np.ascontiguousarray(np.asarray(points).reshape(-1, 3), dtype=np.float64)
    bvh = igl.FastWindingNumberBVH()
    bvh.init(verts, faces, 2)
    out = np.empty(len(q), dtype=bool)
    for i in range(0, len(q), CHUNK):
        chunk = q[i : i + CHUNK]
        w = bvh.winding_number(chunk, COARSE_ACCURACY)
        unsure = np.flatnonzero(np.abs(w - 0.5) < RECHECK_BAND)
        if len(unsure):
            w[unsure] = bvh.winding_number(np.ascontiguousarray(chunk[unsure]), FINE_ACCURACY)
        out[i : i + CHUNK] = w > 0.5
    return out


def occupancy_reference(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Reference labels for :func:`occupancy`: trimesh's ray-parity ``contains``, bool (N,)."""
    _require_watertight(mesh)
    q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.asarray(mesh.contains(q), dtype=bool)


def make_supervision(
    mesh: trimesh.Trimesh,
    n_points: int = 100_000,
    n_surface: int = 100_000,
    padding: float = 0.1,
    near_surface_fraction: float = 0.0,
    near_surface_sigma: float = 0.01,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Occupancy samples and an oriented surface point cloud for one (canonical-frame) mesh.

    Returns a dict of arrays:

    - ``points``: float32 (n_points, 3); the first ``n_points - n_near`` uniform in the padded
      unit cube, the last ``n_near = round(near_surface_fraction * n_points)`` near the surface
      (std ``near_surface_sigma``). Goes to ``points.npz["points"]``.
    - ``occupancies``: bool (n_points,), labels of exactly the float32 ``points``. Goes to
      ``points.npz["occupancies"]`` (the ONet layout packs it with ``np.packbits``).
    - ``surface_points``: float32 (n_surface, 3) on the surface; ``pointcloud.npz["points"]``.
    - ``normals``: float32 (n_surface, 3) unit outward face normals; ``pointcloud.npz["normals"]``.

    The three random streams (uniform, near-surface, surface) come from independent children of
    ``numpy.random.SeedSequence(seed)``, so changing one count does not change the other samples.
    ``loc``/``scale`` are not added here: they belong to the instance (its ``params``); see
    :func:`to_onet_npz`.
    """
    if not 0.0 <= near_surface_fraction <= 1.0:
        raise ValueError(f"near_surface_fraction must be in [0, 1], got {near_surface_fraction}")
    s_uniform, s_near, s_surface = (
        np.random.default_rng(c) for c in np.random.SeedSequence(seed).spawn(3)
    )
    n_near = round(near_surface_fraction * n_points)
    parts = [sample_uniform_points(n_points - n_near, padding, rng=s_uniform)]
    if n_near:
        parts.append(sample_near_surface_points(mesh, n_near, near_surface_sigma, rng=s_near))
    points = np.concatenate(parts, axis=0)
    surface_points, normals = sample_surface(mesh, n_surface, s_surface)
    return {
        "points": points,
        "occupancies": occupancy(mesh, points),
        "surface_points": surface_points,
        "normals": normals,
    }


def to_onet_npz(
    supervision: dict[str, np.ndarray], loc: Any, scale: float
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The contents of ``points.npz`` and ``pointcloud.npz`` in the Occupancy Networks layout.

    ``occupancies`` are packed with ``np.packbits`` (unpack with
    ``np.unpackbits(a)[:len(points)]``); ``loc`` (3,) and ``scale`` () are float32 and follow
    ``metric = canonical * scale + loc``. Pass the results to ``np.savez``.
    """
    loc_ = np.asarray(loc, dtype=np.float32).reshape(3)
    scale_ = np.float32(scale)
    points_npz = {
        "points": supervision["points"],
        "occupancies": np.packbits(supervision["occupancies"]),
        "loc": loc_,
        "scale": scale_,
    }
    pointcloud_npz = {
        "points": supervision["surface_points"],
        "normals": supervision["normals"],
        "loc": loc_,
        "scale": scale_,
    }
    return points_npz, pointcloud_npz
