"""Mesh extraction from occupancy fields: dense grids, MISE, marching cubes.

An occupancy function `fn` maps query points (M, 3) float32 numpy, in the object frame, to
occupancy probabilities (M,) numpy; "inside" is probability > threshold. Grids span the cube
[-box_size/2, box_size/2]^3 (the ONet code's box, side 1 + padding 0.1) with lattice points on
both faces: lattice index i of a grid with n cells per axis sits at box_size * (i / n - 0.5).
Arrays are indexed [x, y, z].

MISE (Multiresolution IsoSurface Extraction) follows the authors' `im2mesh/utils/libmise`, written
here in vectorised numpy instead of Cython: evaluate the corner lattice of a resolution0^3 voxel
grid, subdivide every leaf voxel whose closed box holds evaluated points on both sides of the
threshold, evaluate only the new corners, and repeat until nothing is left to subdivide; then fill
the unevaluated lattice points and run marching cubes on the full grid. Because a leaf is also
subdivided when a point on its boundary, evaluated for a refined neighbour, disagrees with its
corners, refinement creeps along the surface into voxels whose own corners missed it.

Like the authors' generator, marching cubes runs on log-odds (the network's logits), not on
probabilities: a sigmoid of a signed distance is linear in log-odds, so vertices interpolate
better.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal

import numpy as np
import trimesh
from scipy import ndimage
from skimage import measure

OccupancyFn = Callable[[np.ndarray], np.ndarray]

# Probabilities are clipped before log-odds so saturated float32 outputs (exactly 0 or 1) stay
# finite; |logit| <= 13.8 is far from any threshold one would use.
_PROB_EPS = 1e-6


#: Peak bytes per lattice point of a dense or MISE extraction: the float64 values, their float64
#: log-odds, marching cubes' own float copy and MISE's masks (measured peaks stay below this).
GRID_BYTES_PER_POINT = 32


def grid_points_per_axis(
    method: str, resolution0: int, upsampling_steps: int, resolution: int | None = None
) -> int:
    """Lattice points per axis that ``extract_mesh`` with these settings fills."""
    if method == "dense" and resolution is not None:
        return int(resolution)
    return int(resolution0) * 2 ** int(upsampling_steps) + 1


def available_memory_bytes() -> int:
    """Memory this process may still use: MemAvailable on Linux, else physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    import os

    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def grid_memory_problem(points_per_axis: int, available: int | None = None) -> str | None:
    """None if a grid of ``points_per_axis``^3 lattice points fits in memory, else why not
    (so a command can refuse it before minutes of work instead of swapping or being killed)."""
    need = GRID_BYTES_PER_POINT * points_per_axis**3
    have = available_memory_bytes() if available is None else available
    if need <= have:
        return None
    return (
        f"a {points_per_axis}^3 extraction grid needs about {need / 2**30:.1f} GiB, "
        f"{have / 2**30:.1f} GiB are available; lower the resolution"
    )


def lattice_to_world(index: np.ndarray, n_cells: int, box_size: float = 1.1) -> np.ndarray:
    """Integer lattice indices (M, 3) of a grid with n_cells per axis -> points (M, 3) float32."""
    return (box_size * (np.asarray(index, dtype=np.float64) / n_cells - 0.5)).astype(np.float32)


def _evaluate(fn: OccupancyFn, points: np.ndarray, batch: int) -> np.ndarray:
    """fn on points (M, 3) float32 in chunks of `batch` -> (M,) float64."""
    out = np.empty(points.shape[0], dtype=np.float64)
    for start in range(0, points.shape[0], batch):
        chunk = points[start : start + batch]
        values = np.asarray(fn(chunk), dtype=np.float64).reshape(-1)
        if values.shape[0] != chunk.shape[0]:
            raise ValueError(f"fn returned {values.shape[0]} values for {chunk.shape[0]} points")
        out[start : start + batch] = values
    return out


def dense_grid_values(
    fn: OccupancyFn, resolution: int, box_size: float = 1.1, batch: int = 100_000
) -> np.ndarray:
    """Evaluate fn on resolution^3 lattice points spanning [-box_size/2, box_size/2]^3.

    resolution counts points per axis (so resolution - 1 cells); MISE at resolution0 * 2^steps
    cells matches resolution = resolution0 * 2^steps + 1. Returns values (R, R, R) float64,
    values[i, j, k] at lattice point (i, j, k). Points are generated per batch, so memory stays at
    one batch of points.
    """
    if resolution < 2:
        raise ValueError("resolution must be at least 2 points per axis")
    n = resolution
    values = np.empty(n**3, dtype=np.float64)
    for start in range(0, n**3, batch):
        flat = np.arange(start, min(start + batch, n**3))
        index = np.stack(np.unravel_index(flat, (n, n, n)), axis=1)
        values[flat] = _evaluate(fn, lattice_to_world(index, n - 1, box_size), batch)
    return values.reshape(n, n, n)


def marching_cubes(
    values: np.ndarray, threshold: float, box_size: float = 1.1
) -> tuple[np.ndarray, np.ndarray]:
    """Iso-surface of a lattice field, occupied where values > threshold, in the box's frame.

    values: (Rx, Ry, Rz) samples at the lattice points of the box [-box_size/2, box_size/2]^3
    (both faces included), finite. The grid is padded with one layer far below the threshold, as
    the authors' generator does, so shapes cut by the box are closed by caps on the box faces.
    Returns vertices (V, 3) float64 and faces (F, 3) int64, wound so that normals point out of
    the occupied region. Both are empty when no surface crosses the grid.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 3 or min(values.shape) < 2:
        raise ValueError(f"expected a 3D grid of at least 2^3 points, got {values.shape}")
    # The caps' vertices land (v - threshold) / (v - pad) of a cell outside the box face. The
    # authors pad with -1e6 (on logits); a pad 1e3 times the field's spread below the threshold
    # keeps caps within 1e-3 cell of the face whatever the field's scale, yet keeps the 2-3
    # vertices cut from one boundary point apart by more than trimesh's merge tolerance, so the
    # mesh stays watertight after trimesh's default processing.
    spread = float(np.max(np.abs(values - threshold)))
    pad = threshold - 1e3 * (spread if spread > 0 else 1.0)
    padded = np.pad(values, 1, mode="constant", constant_values=pad)
    if not (padded.max() > threshold):
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    spacing = tuple(box_size / (s - 1) for s in values.shape)
    verts, faces, _, _ = measure.marching_cubes(
        padded,
        level=threshold,
        spacing=spacing,
        gradient_direction="descent",
        allow_degenerate=False,
    )
    # skimage's winding (checked on a sphere: negative signed volume) puts the normals into the
    # larger-valued region, i.e. inward; reverse it so they point out of the occupied region.
    faces = faces[:, ::-1]
    # Undo the one-layer padding, then move the lattice origin to the box corner.
    verts = verts - np.asarray(spacing) - box_size / 2
    return verts.astype(np.float64), faces.astype(np.int64)


def _logit(p: np.ndarray | float) -> np.ndarray:
    p = np.clip(p, _PROB_EPS, 1 - _PROB_EPS)
    return np.log(p) - np.log1p(-p)


def _any_corner(mask: np.ndarray) -> np.ndarray:
    """Lattice mask (n+1)^3 -> cell mask n^3: cell is True if any of its 8 corners is."""
    n = mask.shape[0] - 1
    out = np.zeros((n, n, n), dtype=bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                out |= mask[i : i + n, j : j + n, k : k + n]
    return out


def _corners(cells: np.ndarray) -> np.ndarray:
    """Cell mask n^3 -> lattice mask (n+1)^3 of the corners of the True cells."""
    n = cells.shape[0]
    out = np.zeros((n + 1, n + 1, n + 1), dtype=bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                out[i : i + n, j : j + n, k : k + n] |= cells
    return out


def _pool2(cells: np.ndarray) -> np.ndarray:
    """Cell mask (2n)^3 -> n^3: a coarse cell is True if any of its 8 children is."""
    out = cells[0::2, 0::2, 0::2].copy()
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                if i or j or k:
                    # Strided slices: much faster than reshape(...).any(axis=(1, 3, 5)).
                    out |= cells[i::2, j::2, k::2]
    return out


def _forward_fill_nan(a: np.ndarray, axis: int) -> np.ndarray:
    """Replace each NaN by the nearest non-NaN value at a lower index along axis (if any)."""
    shape = [1, 1, 1]
    shape[axis] = a.shape[axis]
    index = np.where(np.isnan(a), 0, np.arange(a.shape[axis]).reshape(shape))
    np.maximum.accumulate(index, axis=axis, out=index)
    return np.take_along_axis(a, index, axis=axis)


def mise_grid(
    fn: OccupancyFn,
    resolution0: int = 32,
    upsampling_steps: int = 2,
    threshold: float = 0.2,
    box_size: float = 1.1,
    batch: int = 100_000,
    dilation: int = 0,
) -> tuple[np.ndarray, int]:
    """MISE up to the filled fine grid: returns values (R+1, R+1, R+1) and the points evaluated.

    R = resolution0 * 2^upsampling_steps cells per axis. Evaluated lattice points hold fn's
    probabilities; the others are filled, as the authors' `to_dense`, by copying the nearest
    evaluated value at a lower index along x, then y, then z. Every unevaluated point lies in an
    unrefined leaf whose evaluated points all sit on one side of the threshold, and so does the
    value it receives, so the inside/outside label of every lattice point matches what fn would
    have given wherever the refinement found the surface.

    dilation: extra rings of leaf voxels (26-neighbourhood, same level) subdivided around each
    straddling voxel; 0 is the authors' behaviour. Raise it for thin parts a coarse grid may miss.
    """
    if resolution0 < 1 or upsampling_steps < 0:
        raise ValueError("resolution0 must be >= 1 and upsampling_steps >= 0")
    depth = upsampling_steps
    n_fine = resolution0 * 2**depth
    values = np.full((n_fine + 1,) * 3, np.nan)
    # leaves[l]: which voxels of level l (resolution0 * 2^l per axis) are leaves of the octree.
    leaves = [np.zeros((resolution0 * 2**level,) * 3, dtype=bool) for level in range(depth + 1)]
    leaves[0][:] = True
    n_evaluated = 0

    def evaluate(mask: np.ndarray) -> int:
        index = np.argwhere(mask)
        if len(index):
            values[tuple(index.T)] = _evaluate(fn, lattice_to_world(index, n_fine, box_size), batch)
        return len(index)

    stride0 = 2**depth
    need = np.zeros(values.shape, dtype=bool)
    need[::stride0, ::stride0, ::stride0] = True
    n_evaluated += evaluate(need)

    structure = np.ones((3, 3, 3), dtype=bool)
    while True:
        # A fine cell "sees" a side if any of its corners was evaluated on that side; a leaf
        # straddles if the fine cells inside it (i.e. the points of its closed box) see both.
        known = ~np.isnan(values)
        pos = _any_corner(known & (values >= threshold))
        neg = _any_corner(known & (values <= threshold))
        need[:] = False
        subdivided = False
        for level in reversed(range(depth)):
            # Pool the fine-cell masks up one level at a time: level `level` has 2^(depth-level)
            # fine cells per voxel side.
            pos, neg = _pool2(pos), _pool2(neg)
            if not leaves[level].any():
                continue
            size = 2 ** (depth - level)
            split = leaves[level] & pos & neg
            if dilation and split.any():
                split = leaves[level] & ndimage.binary_dilation(
                    split, structure=structure, iterations=dilation
                )
            if not split.any():
                continue
            subdivided = True
            leaves[level] &= ~split
            children = split.repeat(2, axis=0).repeat(2, axis=1).repeat(2, axis=2)
            leaves[level + 1] |= children
            half = size // 2
            need[::half, ::half, ::half] |= _corners(children)
        if not subdivided:
            break
        n_evaluated += evaluate(need & ~known)

    for axis in range(3):
        values = _forward_fill_nan(values, axis)
    return values, n_evaluated


def mise(
    fn: OccupancyFn,
    resolution0: int = 32,
    upsampling_steps: int = 2,
    threshold: float = 0.2,
    box_size: float = 1.1,
    batch: int = 100_000,
    dilation: int = 0,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Multiresolution IsoSurface Extraction; see mise_grid for the arguments.

    Returns vertices (V, 3) float64 in the object frame, faces (F, 3) int64 (outward normals),
    and the number of points fn evaluated (at most (resolution0 * 2^steps + 1)^3, the dense count).
    """
    values, n_evaluated = mise_grid(
        fn, resolution0, upsampling_steps, threshold, box_size, batch, dilation
    )
    vertices, faces = marching_cubes(_logit(values), float(_logit(threshold)), box_size)
    return vertices, faces, n_evaluated


def extract_mesh(
    fn: OccupancyFn,
    method: Literal["mise", "dense"] = "mise",
    resolution0: int = 32,
    upsampling_steps: int = 2,
    threshold: float = 0.2,
    box_size: float = 1.1,
    batch: int = 100_000,
    resolution: int | None = None,
) -> trimesh.Trimesh:
    """Extract a mesh of {fn > threshold} in the object frame.

    "mise": see mise(). "dense": evaluate every point of a grid of `resolution` points per axis
    (default resolution0 * 2^upsampling_steps + 1, the lattice MISE refines to). The returned
    mesh is not processed (vertices as extracted) and carries
    metadata["n_evaluated"], metadata["extraction"] and the seconds spent evaluating fn
    (metadata["seconds_evaluate"]) and in marching cubes (metadata["seconds_marching_cubes"]).
    """
    t0 = time.perf_counter()
    if method == "mise":
        values, n_evaluated = mise_grid(
            fn, resolution0, upsampling_steps, threshold, box_size, batch
        )
    elif method == "dense":
        if resolution is None:
            resolution = resolution0 * 2**upsampling_steps + 1
        values = dense_grid_values(fn, resolution, box_size, batch)
        n_evaluated = values.size
    else:
        raise ValueError(f"unknown extraction method {method!r}")
    t1 = time.perf_counter()
    vertices, faces = marching_cubes(_logit(values), float(_logit(threshold)), box_size)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.metadata["n_evaluated"] = int(n_evaluated)
    mesh.metadata["extraction"] = method
    mesh.metadata["seconds_evaluate"] = t1 - t0
    mesh.metadata["seconds_marching_cubes"] = time.perf_counter() - t1
    return mesh
