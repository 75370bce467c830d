"""Area-weighted surface sampling and face normals of a triangle mesh, numpy only.

The one surface sampler of the project: :mod:`datagen.supervision` (the renderer's
``pointcloud.npz`` and near-surface occupancy samples) and the Blender add-on's "render selection"
(in Blender's bundled Python, which has no trimesh) both call :func:`sample_surface`.

It reproduces ``trimesh.sample.sample_surface`` draw for draw and bit for bit (same random
stream, same arithmetic; a test pins it), so datasets rendered before it replaced trimesh's have
the same samples. Face normals are trimesh's ``face_normals`` likewise: the unit cross product of
the edges ``v1 - v0`` and ``v2 - v1``, outward for a counter-clockwise (outward) winding.
"""

from __future__ import annotations

import numpy as np

#: Cross products shorter than this count as a degenerate face (trimesh's ``TOL_ZERO``).
ZERO_CROSS = float(np.finfo(np.float64).resolution * 100)


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be (M, 3) integer indices, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices must lie in [0, {len(v)}), got {f.min()}..{f.max()}")
    return v, f


def face_crosses(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3) cross products ``(v1 - v0) x (v2 - v1)`` of each triangle (length = 2 x area)."""
    v, f = _triangles(vertices, faces)
    tri = v[f]
    edges = tri[:, 1:, :] - tri[:, :2, :]
    return np.cross(edges[:, 0], edges[:, 1])


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) triangle areas."""
    c = face_crosses(vertices, faces)
    return np.sqrt((c**2).sum(axis=1)) / 2.0


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M, 3) unit face normals (right-hand rule on the winding); (0, 0, 0) for faces of zero
    area."""
    c = face_crosses(vertices, faces)
    norm = np.sqrt(np.dot(c * c, [1.0, 1.0, 1.0]))
    valid = norm > ZERO_CROSS
    inv = np.zeros_like(norm)
    inv[valid] = norm[valid] ** -1
    return c * inv.reshape((-1, 1))


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator | int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points uniform on the surface (area-weighted) with their faces' unit normals.

    Returns ``(points (n, 3) float64, normals (n, 3) float64, face_index (n,))``, in the frame of
    ``vertices``. ``rng``: a Generator (drawn from, so one stream can feed several calls) or a
    seed. Raises ValueError when the mesh has no area to sample.
    """
    v, f = _triangles(vertices, faces)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    crosses = face_crosses(v, f)
    area = np.sqrt((crosses**2).sum(axis=1)) / 2.0
    if len(f) == 0 or not np.isfinite(area).all() or not area.sum() > 0:
        raise ValueError("the mesh has no surface area to sample (no faces, or all of area 0)")
    random = np.random.default_rng(rng).random
    weight_cum = np.cumsum(area)
    face_index = np.searchsorted(weight_cum, random(n) * weight_cum[-1])
    origins = v[f[:, 0]]
    vectors = v[f[:, 1:]].copy()
    vectors -= np.tile(origins, (1, 2)).reshape((-1, 2, 3))
    origins, vectors = origins[face_index], vectors[face_index]
    lengths = random((len(vectors), 2, 1))
    # Two uniform numbers fill a parallelogram; fold the half beyond the diagonal back.
    outside = lengths.sum(axis=1).reshape(-1) > 1.0
    lengths[outside] -= 1.0
    lengths = np.abs(lengths)
    points = (vectors * lengths).sum(axis=1) + origins
    return points, face_normals(v, f)[face_index], face_index


__all__ = ["face_areas", "face_crosses", "face_normals", "sample_surface"]


def flat_extent(points: np.ndarray, tol: float = 1e-6) -> str | None:
    """ "point", "line" or "plane" when a cloud (N, 3) spans no volume: its spread across its
    thinnest directions (singular values of the centred points, from up to 20,000 of them) is
    below ``tol`` of its largest; None otherwise. A closed surface of such a cloud is degenerate,
    so the point-cloud readers refuse it (``core.cloud_input``, the add-on's vertex clouds)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sample = pts[:: max(1, len(pts) // 20_000)]
    s = np.linalg.svd(sample - sample.mean(0), compute_uv=False)
    if len(s) < 3 or not s[0] > 0:
        return "point"
    if s[1] <= tol * s[0]:
        return "line"
    if s[2] <= tol * s[0]:
        return "plane"
    return None
