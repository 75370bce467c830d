"""Shape As Points, optimisation-based: fit oriented source points whose Poisson surface
(:mod:`core.dpsr`) matches a point cloud, oriented or not, noisy or partial.

As published (``../shared/reference/METHODS.md``): source points start on a small sphere; each
step solves DPSR, extracts the zero level with marching cubes (:func:`core.dpsr.marching_cubes`,
SAP's backward pass), samples points on that mesh and minimises the Chamfer distance between
them and the input; grids go coarse to fine, and the source points are resampled on the current
mesh at every stage change and every ``resample_every`` steps. The input's normals are never
used (the loss sees positions only), so unoriented clouds work.

Frame: inputs and the returned mesh in the canonical object frame; internally the grid's unit
cube (:func:`core.dpsr.unit_from_canonical`). The result is the zero level of a periodic field
that is positive at the grid's border, so it is closed: :func:`reconstruct_cloud` checks that the
mesh is watertight and a volume and says so in its stats.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from core.dpsr import (
    CANONICAL_SPAN,
    canonical_from_unit,
    dpsr,
    marching_cubes,
    unit_from_canonical,
)
from core.registry import bounded, check_config


@dataclass
class SAPOptimConfig:
    """CPU-sized defaults; the paper's schedule is grids 32/64/128/256 with 1000/1000/1000/200
    steps and about 20,000 source points."""

    grids: tuple[int, ...] = (32, 64, 128)
    steps: tuple[int, ...] = (150, 150, 60)
    n_source: int = bounded(5000, ge=16)  # source (oriented) points
    n_mesh_samples: int = bounded(5000, ge=16)  # points sampled on the mesh per step
    n_target: int = bounded(10000, ge=16)  # input points used by the loss (subsampled)
    sigma: float = bounded(2.0, ge=0)  # DPSR Gaussian, in grid cells
    lr: float = bounded(2e-3, gt=0)
    init_radius: float = bounded(0.15, gt=0, lt=0.5)  # unit-cube units
    resample_every: int = bounded(100, ge=1)
    chunk: int = bounded(2048, ge=1)  # rows per distance block in the Chamfer loss
    seed: int = bounded(0, ge=0)

    def __post_init__(self) -> None:
        check_config(self)
        if len(self.grids) != len(self.steps) or not self.grids:
            raise ValueError("grids and steps must be non-empty and of the same length")


def chamfer(a: torch.Tensor, b: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """Symmetric Chamfer distance (mean Euclidean nearest-neighbour distance each way, averaged)
    between (N, 3) and (M, 3), differentiable in both. Neighbours come from scipy's kd-tree on
    the CPU and from blocks of ``chunk`` rows of ``torch.cdist`` on CUDA."""

    def one_way(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        # Nearest neighbours without autograd, then the distances to them with it: the same
        # values and gradient as min over the distance matrix, without differentiating N x M
        # distances (the backward pass of cdist dominated a SAP step).
        with torch.no_grad():
            if x.is_cuda:  # blocks of the distance matrix on the GPU
                nearest = torch.cat(
                    [torch.cdist(x[i : i + chunk], y).argmin(1) for i in range(0, len(x), chunk)]
                )
            else:  # a kd-tree on the CPU: milliseconds where the distance matrix takes a second
                from scipy.spatial import cKDTree

                _, idx = cKDTree(y.double().numpy()).query(x.double().numpy())
                nearest = torch.as_tensor(idx, dtype=torch.long)
        return torch.linalg.vector_norm(x - y[nearest], dim=-1).mean()

    return 0.5 * (one_way(a, b) + one_way(b, a))


def sample_mesh(
    verts: torch.Tensor, faces: np.ndarray, n: int, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """n points on the mesh (differentiable in verts), faces drawn by area; and their unit face
    normals (no gradient). (n, 3) each."""
    f = torch.as_tensor(faces, dtype=torch.long, device=verts.device)
    tri = verts[f]  # (F, 3, 3)
    cross = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    area = torch.linalg.vector_norm(cross, dim=-1).detach()
    pick = torch.multinomial(area / area.sum(), n, replacement=True, generator=gen)
    r1 = torch.rand(n, 1, generator=gen, dtype=verts.dtype).sqrt()
    r2 = torch.rand(n, 1, generator=gen, dtype=verts.dtype)
    t = tri[pick]
    pts = (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2]
    nrm = (cross[pick] / area[pick, None].clamp(min=1e-20)).detach()
    return pts, nrm


def _sphere(n: int, radius: float, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    d = torch.randn(n, 3, generator=gen, dtype=torch.float32)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    return 0.5 + radius * d, d


@dataclass
class SAPResult:
    mesh: trimesh.Trimesh  # canonical frame
    stats: dict[str, object] = field(default_factory=dict)


def reconstruct_cloud(
    points: np.ndarray,
    config: SAPOptimConfig | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> SAPResult:
    """Fit SAP to a canonical point cloud (M, 3); returns the canonical mesh and stats (final
    Chamfer in canonical units, steps, seconds, watertight, is_volume).

    progress(step, total, loss) is called after every step (for tqdm or the add-on). Same seed,
    same mesh: the fit runs with torch's deterministic algorithms (:func:`core.nn.deterministic_algorithms`)."""
    from core.nn import deterministic_algorithms

    with deterministic_algorithms():
        return _reconstruct_cloud(points, config or SAPOptimConfig(), progress)


def _reconstruct_cloud(
    points: np.ndarray,
    cfg: SAPOptimConfig,
    progress: Callable[[int, int, float], None] | None,
) -> SAPResult:
    gen = torch.Generator().manual_seed(cfg.seed)
    target_all = torch.as_tensor(np.asarray(points, np.float32))
    if len(target_all) > cfg.n_target:
        idx = torch.randperm(len(target_all), generator=gen)[: cfg.n_target]
        target_all = target_all[idx]
    target = unit_from_canonical(target_all)
    src, nrm = _sphere(cfg.n_source, cfg.init_radius, gen)
    total = sum(cfg.steps)
    step = 0
    t0 = time.perf_counter()
    loss = torch.tensor(float("nan"))  # the last step's Chamfer (unit-cube units)
    for res, n_steps in zip(cfg.grids, cfg.steps, strict=True):
        src = src.detach().requires_grad_()
        nrm = nrm.detach().requires_grad_()
        opt = torch.optim.Adam([src, nrm], lr=cfg.lr)
        for k in range(n_steps):
            normals = nrm / torch.linalg.vector_norm(nrm, dim=-1, keepdim=True).clamp(min=1e-8)
            chi = dpsr(src[None], normals[None], res, cfg.sigma)[0]
            verts, faces = marching_cubes(chi)
            if len(faces) == 0:
                raise RuntimeError("SAP: the surface vanished (no zero level); lower lr")
            samples, _ = sample_mesh(verts, faces, cfg.n_mesh_samples, gen)
            loss = chamfer(samples, target, cfg.chunk)
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():
                src.clamp_(0.02, 0.98)  # keep the field's support away from the periodic seam
            step += 1
            if progress:
                progress(step, total, float(loss.detach()))
            if (k + 1) % cfg.resample_every == 0 and k + 1 < n_steps:
                src, nrm = _resample(src, nrm, res, cfg, gen)
                src.requires_grad_()
                nrm.requires_grad_()
                opt = torch.optim.Adam([src, nrm], lr=cfg.lr)
        src, nrm = _resample(src, nrm, res, cfg, gen)
    with torch.no_grad():
        normals = nrm / torch.linalg.vector_norm(nrm, dim=-1, keepdim=True).clamp(min=1e-8)
        chi = dpsr(src[None], normals[None], cfg.grids[-1], cfg.sigma)[0]
        verts, faces = marching_cubes(chi)
    mesh = trimesh.Trimesh(
        canonical_from_unit(verts).numpy().astype(np.float64), faces, process=True
    )
    return SAPResult(
        mesh=mesh,
        stats={
            "chamfer_final": float(loss.detach()) * CANONICAL_SPAN,  # unit-cube -> canonical units
            "steps": step,
            "seconds": time.perf_counter() - t0,
            "watertight": bool(mesh.is_watertight),
            "is_volume": bool(mesh.is_volume),
        },
    )


def _resample(src, nrm, res, cfg, gen):
    """New source points and normals sampled on the current mesh."""
    with torch.no_grad():
        normals = nrm / torch.linalg.vector_norm(nrm, dim=-1, keepdim=True).clamp(min=1e-8)
        chi = dpsr(src[None], normals[None], res, cfg.sigma)[0]
        verts, faces = marching_cubes(chi)
        p, n = sample_mesh(verts, faces, cfg.n_source, gen)
    return p.detach(), n.detach()
