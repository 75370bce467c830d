"""Shape As Points, learning-based: a ConvONet encoder predicts where the surface is (point
offsets) and which way it faces (normals); the differentiable Poisson solver (:mod:`core.dpsr`)
turns them into an indicator grid, trained against the ground truth's (Peng et al. 2021; the
published setting in ``../shared/reference/METHODS.md``).

Shapes and frames: inputs (B, T, 3) noisy surface points in the canonical object frame. Each input
point p gets ``n_offsets`` points p + d_k (|d_k| <= ``offset_scale`` per axis, canonical units,
a tanh keeps them local) and each of those a unit normal, both from ConvONet's local features
(:class:`core.methods.convonet.LocalPoolPointnet` + one :class:`~core.methods.convonet.LocalDecoder`
head queried at the input points): (B, T * K, 3) oriented points. DPSR solves them on the grid's unit cube
(:func:`core.dpsr.unit_from_canonical`) at ``psr_resolution`` with the Gaussian ``psr_sigma``:
chi (B, r, r, r), negative inside, +0.5 at the grid corner. The loss is the mean squared error to
the ground-truth chi: DPSR of the instance's dense oriented surface samples (pointcloud.npz,
100,000 points) with sigma 0, as published; :func:`indicator_grid` makes it and
:class:`IndicatorCache` keeps it on disk by the file's sha256.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from core.dpsr import dpsr, interpolate, marching_cubes, unit_from_canonical
from core.methods.convonet import (
    ConvONetDataConfig,
    ConvONetModelConfig,
    LocalDecoder,
    LocalPoolPointnet,
)
from core.registry import RegistryError, bounded


@dataclass
class SAPNetModelConfig(ConvONetModelConfig):
    """ConvONet's encoder settings (default: the 32^3 grid with its 3D U-Net) and SAP's heads."""

    features: str = "grid"
    n_offsets: int = bounded(7, ge=1)  # points predicted per input point (upsampling)
    offset_scale: float = bounded(0.02, gt=0)  # max offset per axis, canonical units
    psr_resolution: int = bounded(128, ge=8)  # DPSR grid nodes per axis (as published)
    psr_sigma: float = bounded(2.0, ge=0)  # DPSR Gaussian in grid cells (2 at 128^3)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.psr_resolution > 256:
            raise RegistryError(f"model.psr_resolution {self.psr_resolution}: at most 256")


@dataclass
class SAPNetConfig:
    """Learned SAP's settings by concern; data as ConvONet's (3,000 noisy inputs, sigma 0.005;
    n_points are the validation IoU's query points). The optimiser (Adam 5e-4, batch 32) is the
    trainer's."""

    model: SAPNetModelConfig = field(default_factory=SAPNetModelConfig)
    data: ConvONetDataConfig = field(default_factory=ConvONetDataConfig)


class SAPNet(nn.Module):
    """inputs (B, T, 3) -> oriented points (B, T K, 3) x 2 -> chi (B, r, r, r)."""

    def __init__(self, config: SAPNetConfig | None = None):
        super().__init__()
        self.config = config if config is not None else SAPNetConfig()
        m = self.config.model
        self.encoder = LocalPoolPointnet(m)
        # One head at the input points: K offsets and K normals each (6 K numbers). Querying a
        # second head at the K T new points cost five times the rest of a CPU training step.
        self.head = LocalDecoder(m, out_dim=6 * m.n_offsets)

    def oriented_points(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """inputs (B, T, 3) canonical -> points (B, T K, 3) canonical and unit normals (B, T K, 3)."""
        m = self.config.model
        features = self.encoder(inputs)
        b, t = inputs.shape[:2]
        raw = self.head(inputs, features).view(b, t, m.n_offsets, 6)
        offsets = torch.tanh(raw[..., :3]) * m.offset_scale
        points = (inputs[:, :, None] + offsets).reshape(b, t * m.n_offsets, 3)
        normals = raw[..., 3:].reshape(b, t * m.n_offsets, 3)
        return points, F.normalize(normals, dim=-1, eps=1e-8)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return self.indicator(*self.oriented_points(inputs))

    def indicator(self, points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """Canonical oriented points (B, N, 3) x 2 -> chi (B, r, r, r) by DPSR."""
        m = self.config.model
        return dpsr(unit_from_canonical(points), normals, m.psr_resolution, m.psr_sigma)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """MSE between the predicted and the ground-truth indicator grids (the authors' loss)."""
        chi = self(batch["inputs"])
        loss = F.mse_loss(chi, batch["chi"])
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def occupancy_at(self, chi: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Inside (True) at canonical points (B, N, 3) of chi (B, r, r, r): chi < 0 there."""
        return interpolate(chi, unit_from_canonical(points).clamp(0, 1 - 1e-6)) < 0

    @torch.no_grad()
    def mesh(
        self, inputs: torch.Tensor, seconds: dict[str, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """One shape's inputs (T, 3) -> its zero level: canonical vertices (V, 3), faces (F, 3).
        ``seconds``, when given, gets each stage's wall time: ``encode`` (the network, to
        oriented points), ``evaluate`` (DPSR) and ``marching_cubes``."""
        import time

        from core.dpsr import canonical_from_unit

        t0 = time.perf_counter()
        points, normals = self.oriented_points(inputs[None])
        t1 = time.perf_counter()
        chi = self.indicator(points, normals)[0]
        t2 = time.perf_counter()
        verts, faces = marching_cubes(chi)
        out = canonical_from_unit(verts).cpu().numpy().astype(np.float64), faces
        if seconds is not None:
            seconds.update(
                encode=t1 - t0, evaluate=t2 - t1, marching_cubes=time.perf_counter() - t2
            )
        return out


# --- the ground truth -------------------------------------------------------------------------


def indicator_grid(
    points: np.ndarray, normals: np.ndarray, resolution: int, sigma: float = 0.0
) -> np.ndarray:
    """chi (r, r, r) float32 of dense canonical surface points (M, 3) with outward normals:
    DPSR without smoothing (sigma 0), the learned model's target."""
    p = unit_from_canonical(torch.as_tensor(np.asarray(points, np.float32)))[None]
    n = torch.as_tensor(np.asarray(normals, np.float32))[None]
    with torch.no_grad():
        return dpsr(p.clamp(0, 1 - 1e-6), n, resolution, sigma)[0].numpy().astype(np.float32)


def cache_root() -> Path:
    """Where ground-truth grids are kept: ``$NS_CACHE_DIR/psr``, else ``~/.cache/neural-scenes/psr``."""
    base = os.environ.get("NS_CACHE_DIR") or Path.home() / ".cache" / "neural-scenes"
    return Path(base) / "psr"


class IndicatorCache:
    """Ground-truth chi grids by the sha256 of the pointcloud.npz they come from (so a changed
    file never reads a stale grid, and datasets that share a file share its grid), made on first
    use and written atomically; ``root=None``: in memory only."""

    def __init__(self, resolution: int, root: Path | None = None) -> None:
        self.resolution = resolution
        self.root = root
        self.memory: dict[str, np.ndarray] = {}
        self.digests: dict[tuple[str, int, int], str] = {}

    def get(self, pointcloud_path: Path, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        from datagen.dataset import atomic_write_bytes

        path = Path(pointcloud_path)
        st = path.stat()
        stamp = (str(path), st.st_mtime_ns, st.st_size)
        digest = self.digests.get(stamp)
        if digest is None:  # hashed once per file version, not once per training item
            digest = self.digests[stamp] = hashlib.sha256(path.read_bytes()).hexdigest()
        key = f"{digest}-{self.resolution}"
        grid = self.memory.get(key)
        if grid is not None:
            return grid
        cached = None if self.root is None else self.root / f"{key}.npy"
        if cached is not None and cached.is_file():
            try:
                grid = np.load(cached, allow_pickle=False)
            except (OSError, ValueError):
                grid = None  # a damaged cache file is made again
            if grid is not None and grid.shape != (self.resolution,) * 3:
                grid = None
        if grid is None:
            grid = indicator_grid(points, normals, self.resolution)
            if cached is not None:
                import io

                buf = io.BytesIO()
                np.save(buf, grid)
                cached.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_bytes(cached, buf.getvalue())
        self.memory[key] = grid
        return grid
