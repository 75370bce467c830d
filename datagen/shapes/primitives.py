"""The geometry kit every shape class builds from: manifold3d solids in metres.

Frame of every build (metric): +Z up, the object stands on z = 0, its front faces -Y, and +X is
on the right of a viewer who faces the object's front (so +X is a sitter's left).

Every solid here is a closed, oriented 2-manifold by construction, and manifold3d's booleans keep
it so: a union of these parts is watertight, free of self-intersections and has no interior faces.
That is why the classes never write triangles by hand.

Circular resolution is always passed explicitly (:func:`segments`), never taken from manifold3d's
global defaults: another caller changing those defaults must not change our meshes, and the
tessellation should follow the size of a feature relative to the whole object, so that a mug
and an airplane look equally smooth once both are normalised to the unit cube.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import manifold3d as m3d
import numpy as np
import trimesh

Manifold = m3d.Manifold
CrossSection = m3d.CrossSection

Vec3 = Sequence[float]


def segments(radius: float, ref: float, edge: float = 0.02, lo: int = 8, hi: int = 64) -> int:
    """Segment count for a circle of ``radius`` (m) in an object of size ``ref`` (m).

    Aims for an edge length of ``edge * ref`` (2 % of the object's size by default), rounded up to
    a multiple of 4 (manifold3d's spheres need that, and it keeps left/right symmetry) and clamped
    to ``[lo, hi]`` so thin rods stay round and large discs stay within the face budget.
    """
    n = math.ceil(2.0 * math.pi * max(radius, 1e-9) / (edge * ref))
    n = max(lo, min(hi, n))
    return 4 * math.ceil(n / 4)


# --- transforms -----------------------------------------------------------------------------


def rot_x(deg: float) -> np.ndarray:
    """3x3 rotation about +X by ``deg`` degrees (right-handed)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    """3x3 rotation about +Y by ``deg`` degrees (right-handed)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> np.ndarray:
    """3x3 rotation about +Z by ``deg`` degrees (right-handed)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def z_to(direction: Vec3) -> np.ndarray:
    """3x3 rotation taking +Z onto the unit vector along ``direction`` (Rodrigues)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, d)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def transform(
    solid: Manifold, rot: np.ndarray | None = None, t: Vec3 = (0.0, 0.0, 0.0)
) -> Manifold:
    """``solid`` rotated by the 3x3 ``rot`` (about the origin), then translated by ``t`` (m)."""
    r = np.eye(3) if rot is None else np.asarray(rot, dtype=float)
    mat = np.hstack([r, np.asarray(t, dtype=float).reshape(3, 1)])
    return solid.transform(mat.tolist())


def mirror_x(solid: Manifold) -> Manifold:
    """Mirror image across the plane x = 0 (manifold3d re-orients the triangles)."""
    return solid.mirror((1.0, 0.0, 0.0))


# --- solids ---------------------------------------------------------------------------------


def box(center: Vec3, size: Vec3) -> Manifold:
    """Axis-aligned box with the given centre and edge lengths (m)."""
    return Manifold.cube(tuple(float(s) for s in size), True).translate(tuple(map(float, center)))


def box_minmax(lo: Vec3, hi: Vec3) -> Manifold:
    """Axis-aligned box spanning the corners ``lo`` and ``hi`` (m)."""
    lo_, hi_ = np.asarray(lo, float), np.asarray(hi, float)
    return box((lo_ + hi_) / 2.0, hi_ - lo_)


def sphere(center: Vec3, radius: float, n: int) -> Manifold:
    """Geodesic sphere with ``n`` segments around its equator."""
    return Manifold.sphere(float(radius), int(n)).translate(tuple(map(float, center)))


def rounded_box(center: Vec3, size: Vec3, radius: float, n: int) -> Manifold:
    """Box with every edge and corner rounded by ``radius``: the hull of eight spheres.

    ``radius`` is clamped below half the smallest side so the hull never degenerates.
    """
    size_ = np.asarray(size, float)
    r = min(float(radius), 0.49 * float(size_.min()))
    if r <= 1e-6:
        return box(center, size)
    half = size_ / 2.0 - r
    c = np.asarray(center, float)
    corners = [
        Manifold.sphere(r, n).translate(tuple(c + half * np.array([sx, sy, sz])))
        for sx in (-1, 1)
        for sy in (-1, 1)
        for sz in (-1, 1)
    ]
    return Manifold.batch_hull(corners)


def plan_rounded_box(center: Vec3, size: Vec3, radius: float, n: int) -> Manifold:
    """Box whose four vertical edges are rounded by ``radius`` (a rounded rectangle extruded in z).

    Table tops and seats read as furniture with crisp top faces; this keeps them flat.
    """
    sx, sy, sz = (float(s) for s in size)
    r = min(float(radius), 0.49 * min(sx, sy))
    if r <= 1e-6:
        return box(center, size)
    rect = CrossSection.square((sx - 2 * r, sy - 2 * r), True).offset(
        r, m3d.JoinType.Round, 2.0, int(n)
    )
    cx, cy, cz = (float(c) for c in center)
    return Manifold.extrude(rect, sz).translate((cx, cy, cz - sz / 2.0))


def cylinder(p0: Vec3, p1: Vec3, r0: float, r1: float | None = None, n: int = 16) -> Manifold:
    """Cylinder (or truncated cone, radius ``r0`` at ``p0`` and ``r1`` at ``p1``) between points."""
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(b - a))
    r1_ = float(r0) if r1 is None else float(r1)
    c = Manifold.cylinder(length, float(r0), r1_, int(n), False)
    return transform(c, z_to(b - a), a)


def capsule(p0: Vec3, p1: Vec3, radius: float, n: int) -> Manifold:
    """Rod with hemispherical ends between two points: the hull of two spheres.

    Chains of capsules sharing end points make bent tubes (sled bases, lamp arms, handles) whose
    joints overlap in full spheres, so their union has no cracks or slivers at the bends.
    """
    return Manifold.batch_hull([sphere(p0, radius, n), sphere(p1, radius, n)])


def polyline_tube(points: Sequence[Vec3], radius: float, n: int) -> Manifold:
    """Union of capsules along a polyline of points (m)."""
    parts = [capsule(points[i], points[i + 1], radius, n) for i in range(len(points) - 1)]
    return union(parts)


def polygon(points: Sequence[Sequence[float]]) -> CrossSection:
    """Simple polygon from 2D points in either winding order (non-zero fill)."""
    pts = [(float(u), float(v)) for u, v in points]
    return CrossSection([pts], m3d.FillRule.NonZero)


def round_corners(cs: CrossSection, radius: float, n: int) -> CrossSection:
    """``cs`` with every convex corner rounded by ``radius`` (inward then outward offset)."""
    if radius <= 0.0:
        return cs
    return cs.offset(-radius, m3d.JoinType.Round, 2.0, int(n)).offset(
        radius, m3d.JoinType.Round, 2.0, int(n)
    )


def revolve(profile: Sequence[Sequence[float]], n: int, degrees: float = 360.0) -> Manifold:
    """Solid of revolution about +Z of a closed ``(r, z)`` profile (r >= 0, metres)."""
    return Manifold.revolve(polygon(profile), int(n), float(degrees))


# Maps the extrusion frame (u, v, w) onto world axes so that the polygon lies in the two other
# axes and w runs along ``axis``; all three are proper rotations (det +1), so no mirror sneaks in.
_EXTRUDE_FRAMES = {
    "x": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),  # (u,v,w) -> (y,z,x)
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),  # (u,v,w) -> (x,z,-y)
    "z": np.eye(3),  # (u,v,w) -> (x,y,z)
}


def extrude(
    poly: Sequence[Sequence[float]] | CrossSection, axis: str, lo: float, hi: float
) -> Manifold:
    """Prism: a 2D polygon swept along ``axis`` from ``lo`` to ``hi`` (m).

    The polygon's coordinates are (y, z) for axis "x", (x, z) for "y" and (x, y) for "z", so a
    car's side profile is written in (y, z) and extruded across the car's width along x.
    """
    cs = poly if isinstance(poly, CrossSection) else polygon(poly)
    prism = Manifold.extrude(cs, float(hi - lo))
    frame = _EXTRUDE_FRAMES[axis]
    if axis == "y":
        # w -> -y, so start the prism at y = hi and let it run down to y = lo.
        return transform(prism, frame, (0.0, float(hi), 0.0))
    offset = np.zeros(3)
    offset["xyz".index(axis)] = float(lo)
    return transform(prism, frame, offset)


def airfoil(chord: float, thickness: float, n: int = 12) -> list[tuple[float, float]]:
    """Symmetric NACA 4-digit section as a closed polygon in (chord, thickness) coordinates.

    The leading edge is at 0 and the trailing edge at ``chord``; ``thickness`` is the maximum
    thickness (m). Cosine spacing puts points where the curvature is (the leading edge); the
    trailing edge is closed (the -0.1036 coefficient) so the section is a simple polygon.
    """
    t = thickness / chord
    beta = np.linspace(0.0, math.pi, n + 1)
    x = (1.0 - np.cos(beta)) / 2.0
    yt = (
        5.0 * t * (0.2969 * np.sqrt(x) - 0.1260 * x - 0.3516 * x**2 + 0.2843 * x**3 - 0.1036 * x**4)
    )
    yt[-1] = 0.0
    upper = [(float(chord * xi), float(chord * yi)) for xi, yi in zip(x, yt, strict=True)]
    lower = [
        (float(chord * xi), float(-chord * yi))
        for xi, yi in zip(x[-2:0:-1], yt[-2:0:-1], strict=True)
    ]
    return upper + lower


def union(parts: Sequence[Manifold]) -> Manifold:
    """Boolean union of all ``parts`` (one batched manifold3d call)."""
    parts = [p for p in parts if not p.is_empty()]
    if len(parts) == 1:
        return parts[0]
    return Manifold.batch_boolean(parts, m3d.OpType.Add)


def difference(solid: Manifold, cutters: Sequence[Manifold]) -> Manifold:
    """``solid`` minus the union of ``cutters``."""
    cutters = [c for c in cutters if not c.is_empty()]
    if not cutters:
        return solid
    return Manifold.batch_boolean([solid, *cutters], m3d.OpType.Subtract)


def intersection(parts: Sequence[Manifold]) -> Manifold:
    """Boolean intersection of all ``parts``."""
    return Manifold.batch_boolean(list(parts), m3d.OpType.Intersect)


def hull(parts: Sequence[Manifold]) -> Manifold:
    """Convex hull of all ``parts``."""
    return Manifold.batch_hull(list(parts))


def bounds(solid: Manifold) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``: the axis-aligned bounding box corners of ``solid`` (m)."""
    b = np.asarray(solid.bounding_box(), dtype=float)
    return b[:3], b[3:]


def on_floor(solid: Manifold) -> Manifold:
    """``solid`` translated along z so that its lowest point is at z = 0."""
    lo, _ = bounds(solid)
    return solid.translate((0.0, 0.0, -float(lo[2])))


def scaled(solid: Manifold, factors: Vec3, about: Vec3 = (0.0, 0.0, 0.0)) -> Manifold:
    """``solid`` scaled per axis by ``factors`` about the point ``about``."""
    a = np.asarray(about, dtype=float)
    return transform(solid.translate(tuple(-a)), np.diag(np.asarray(factors, float)), a)


# --- conversion -----------------------------------------------------------------------------


class ShapeBuildError(RuntimeError):
    """A build produced an empty or broken solid (a bug in a shape class, not in the caller)."""


#: Triangles lower than this (relative to the solid's longest side) count as slivers. Booleans
#: leave them where surfaces nearly touch or an intersection curve passes close to a vertex:
#: needles (two almost coincident vertices) and caps (a vertex almost on the opposite edge).
SLIVER = 1e-6
#: A sliver's edge shorter than this (relative) is collapsed (a needle); otherwise it is a cap
#: and its long edge is flipped.
NEEDLE = 1e-4
#: Longest edge relative to the object's size after refinement: large flat faces (table tops,
#: car sides) get evenly sized triangles instead of a few long ones.
MAX_EDGE = 0.08


def _arrays(solid: Manifold) -> tuple[np.ndarray, np.ndarray]:
    mesh = solid.to_mesh64()
    verts = np.array(np.asarray(mesh.vert_properties)[:, :3], dtype=np.float64)
    faces = np.array(mesh.tri_verts, dtype=np.int64)
    return verts, faces


def _from_arrays(verts: np.ndarray, faces: np.ndarray, tol: float) -> Manifold:
    # manifold3d's constructor validates the result and drops the triangles a collapse emptied.
    mesh = m3d.Mesh64(
        np.array(verts, dtype=np.float64), np.array(faces, dtype=np.uint64), tolerance=tol
    )
    return Manifold(mesh)


def _heights(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle: height over its longest edge, and the index (0-2) of that edge."""
    tri = verts[faces]
    edges = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)  # edge k runs from vertex k to k+1
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    longest = np.argmax(edges, axis=1)
    return area2 / np.maximum(edges.max(axis=1), 1e-300), longest


def _collapse_edges(verts: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Move the end points of each of ``edges`` (E, 2) onto one vertex (union-find, lowest index).

    Coincident vertices make their triangles degenerate; manifold3d's constructor then drops
    those triangles and re-links the neighbours, keeping the mesh manifold.
    """
    parent = np.arange(len(verts))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges.tolist():
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(len(verts))])
    return verts[roots]


def _needle_edges(verts: np.ndarray, faces: np.ndarray, eps: float, needle: float) -> np.ndarray:
    """Edges to collapse: every edge shorter than ``eps``, and the shortest edge of each sliver
    (height < ``eps``) when it is shorter than ``needle`` (a needle, not a cap)."""
    tri = verts[faces]
    lengths = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)
    h, _ = _heights(verts, faces)
    k = np.argmin(lengths, axis=1)
    shortest = lengths[np.arange(len(faces)), k]
    pick = (shortest < eps) | ((h < eps) & (shortest < needle))
    rows = np.flatnonzero(pick)
    a = faces[rows, k[rows]]
    b = faces[rows, (k[rows] + 1) % 3]
    return np.stack([a, b], axis=1)


def _flip_caps(verts: np.ndarray, faces: np.ndarray, eps: float) -> tuple[np.ndarray, int]:
    """Flip the longest edge of each cap sliver (a vertex almost on its opposite edge).

    For a cap (a, b, c) with c nearly on ab and the neighbour (b, a, d), the pair becomes
    (a, d, c) and (d, b, c): the same surface to within the cap's height, with no sliver. A flip
    that would duplicate an existing edge is skipped (it would make the mesh non-manifold).
    """
    faces = faces.copy()
    h, longest = _heights(verts, faces)
    caps = np.flatnonzero(h < eps)
    if len(caps) == 0:
        return faces, 0
    owner = {}
    for i, (a, b, c) in enumerate(faces.tolist()):
        owner[(a, b)], owner[(b, c)], owner[(c, a)] = i, i, i
    flipped = 0
    for i in caps.tolist():
        k = int(longest[i])
        tri = faces[i].tolist()
        a, b, c = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
        j = owner.get((b, a))
        if j is None or j == i:
            continue
        nb = faces[j].tolist()
        d = [v for v in nb if v not in (a, b)]
        if len(d) != 1 or (c, d[0]) in owner or (d[0], c) in owner:
            continue
        d = d[0]
        # The projection of c must fall strictly inside ab, or the flip would fold the surface.
        ab = verts[b] - verts[a]
        t = float(np.dot(verts[c] - verts[a], ab) / max(np.dot(ab, ab), 1e-300))
        if not 0.0 < t < 1.0:
            continue
        for key in ((a, b), (b, c), (c, a), (b, a), (a, d), (d, b)):
            owner.pop(key, None)
        faces[i] = (a, d, c)
        faces[j] = (d, b, c)
        for f_idx, (x, y, z) in ((i, (a, d, c)), (j, (d, b, c))):
            owner[(x, y)], owner[(y, z)], owner[(z, x)] = f_idx, f_idx, f_idx
        flipped += 1
    return faces, flipped


def _clean_slivers(solid: Manifold, eps: float, needle: float) -> Manifold:
    """Collapse needles and flip caps until no triangle is lower than ``eps`` (a few rounds)."""
    for _ in range(6):
        verts, faces = _arrays(solid)
        h, _ = _heights(verts, faces)
        if h.min() >= eps:
            return solid
        progressed = False
        edges = _needle_edges(verts, faces, eps, needle)
        if len(edges):
            collapsed = _from_arrays(_collapse_edges(verts, edges), faces, eps)
            if collapsed.status() == m3d.Error.NoError and not collapsed.is_empty():
                solid, progressed = collapsed, True
                verts, faces = _arrays(solid)
        flipped_faces, n_flip = _flip_caps(verts, faces, eps)
        if n_flip:
            flipped = _from_arrays(verts, flipped_faces, eps)
            if flipped.status() == m3d.Error.NoError and not flipped.is_empty():
                solid, progressed = flipped, True
        if not progressed:
            break
    return solid


def _drop_inner_shells(solid: Manifold) -> Manifold:
    """Fill enclosed voids and drop shells nested inside the main one.

    A void (a shell of negative volume) is invisible to a renderer and reads as interior faces
    to everything else; a positively oriented shell inside another (rare debris of near-tangent
    booleans) double-covers space. Neither changes what the solid looks like from outside.
    """
    comps = solid.decompose()
    if len(comps) == 1:
        return solid
    main = max(comps, key=lambda c: c.volume())
    keep = [main]
    for c in comps:
        if c is main or c.volume() <= 0.0:
            continue
        if (main ^ c).volume() < 0.999 * c.volume():
            keep.append(c)
    return Manifold.compose(keep)


def finish(solid: Manifold) -> Manifold:
    """Clean a finished boolean result, then refine it; all tolerances relative to its size.

    1. Enclosed voids and nested shells are removed (:func:`_drop_inner_shells`).
    2. Sliver triangles are removed: needles (an edge under ``NEEDLE`` x size) are collapsed and
       caps flipped, which moves the surface by at most ``NEEDLE`` x size; manifold3d re-validates
       every step.
    3. Edges longer than ``MAX_EDGE`` x size are split (flat faces get even triangles), then the
       sliver pass runs once more on what the split produced.
    """
    solid = _drop_inner_shells(solid)
    lo, hi = bounds(solid)
    ref = float((hi - lo).max())
    eps, needle = SLIVER * ref, NEEDLE * ref
    solid = _clean_slivers(solid, eps, needle)
    return _clean_slivers(solid.refine_to_length(MAX_EDGE * ref), 0.1 * eps, needle)


def to_trimesh(solid: Manifold) -> trimesh.Trimesh:
    """Exact float64 triangles of ``solid`` as a ``trimesh.Trimesh``, in a canonical order.

    Vertices are sorted lexicographically and faces by their (rotated) index triples, keeping each
    face's winding, so equal geometry always gives byte-equal arrays whatever order manifold3d's
    (possibly parallel) booleans emitted them in. ``process=False``: manifold3d's vertices are
    already shared, and trimesh's merging could only weld distinct vertices that happen to be close.
    """
    if solid.is_empty():
        raise ShapeBuildError(f"empty solid (manifold3d status {solid.status()})")
    mesh = finish(solid).to_mesh64()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    order = np.lexsort((verts[:, 2], verts[:, 1], verts[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    verts = verts[order]
    faces = rank[faces]
    # Rotate each triangle so that its smallest index comes first (winding unchanged).
    shift = np.argmin(faces, axis=1)
    idx = (shift[:, None] + np.arange(3)[None, :]) % 3
    faces = np.take_along_axis(faces, idx, axis=1)
    faces = faces[np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0]))]
    return trimesh.Trimesh(np.ascontiguousarray(verts), np.ascontiguousarray(faces), process=False)
