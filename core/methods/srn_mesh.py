"""A mesh from an SRN: depth from many views, back-projected to oriented points, surfaced by the
differentiable Poisson solver (:mod:`core.dpsr`) and marching cubes, so SRN results go into the
same mesh-metric table as ONet, ConvONet and SAP and into Blender as a mesh.

Inputs per view (canonical frame, :mod:`core.rays`): ray origins and unit directions (H W, 3),
the marcher's final distances t (H W,) and the rendered colours (H W, 3) in [0, 1]. SRN has no
alpha, so the foreground is where the render is not the white background (any channel below
``white``) and the point lies in the canonical cube padded by 0.1. Normals come from the depth
map: the cross product of the differences to the right and lower neighbours' points, turned to
face the camera; pixels whose neighbours are background or across a depth jump get none.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from core.dpsr import canonical_from_unit, dpsr, marching_cubes, unit_from_canonical


def oriented_points(
    origins: np.ndarray,
    directions: np.ndarray,
    t: np.ndarray,
    rgb: np.ndarray,
    width: int,
    height: int,
    white: float = 0.95,
    jump: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """One view's foreground points (M, 3) and unit normals (M, 3) facing its camera."""
    p = (origins + t[:, None] * directions).reshape(height, width, 3)
    colour = rgb.reshape(height, width, 3)
    fg = (colour.min(-1) < white) & (np.abs(p) <= 0.55).all(-1) & (t.reshape(height, width) > 0)
    dx = p[:-1, 1:] - p[:-1, :-1]
    dy = p[1:, :-1] - p[:-1, :-1]
    n = np.cross(dx, dy)
    ok = fg[:-1, :-1] & fg[:-1, 1:] & fg[1:, :-1]
    ok &= (np.linalg.norm(dx, axis=-1) < jump) & (np.linalg.norm(dy, axis=-1) < jump)
    length = np.linalg.norm(n, axis=-1)
    ok &= length > 1e-12
    n = n[ok] / length[ok][:, None]
    d = directions.reshape(height, width, 3)[:-1, :-1][ok]
    n = np.where(((n * d).sum(-1) > 0)[:, None], -n, n)  # facing the camera
    return p[:-1, :-1][ok], n


def mesh_from_points(
    points: np.ndarray, normals: np.ndarray, resolution: int = 128, sigma: float = 2.0
) -> trimesh.Trimesh:
    """DPSR of canonical oriented points and its zero level: a closed canonical mesh (empty when
    there are no points)."""
    if len(points) == 0:
        return trimesh.Trimesh()
    u = unit_from_canonical(torch.as_tensor(points, dtype=torch.float32))[None].clamp(0, 1 - 1e-6)
    n = torch.as_tensor(normals, dtype=torch.float32)[None]
    with torch.no_grad():
        chi = dpsr(u, n, resolution, sigma)[0]
        verts, faces = marching_cubes(chi)
    return trimesh.Trimesh(
        canonical_from_unit(verts).numpy().astype(np.float64), faces, process=True
    )
