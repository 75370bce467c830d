"""ConvONet on scenes: a grid model on a metric voxel lattice, encoded window by window.

The object model sees one cube of ``R`` cells around a shape. A scene (a room) is larger than any
cube the model was trained on, so here the feature volume lives on a lattice of fixed voxel size
in scene units (metres) that covers the whole scene, :class:`VolumeFrame`, and the encoder runs
on windows of it (the authors' sliding window for scenes). Two choices make every window agree
with a whole-scene pass, so the stitched volume has no seams:

- positions enter the PointNet and the decoder as offsets inside their voxel (the authors'
  ``map2local`` of their crop models), so a point's features do not depend on where a window
  starts, and the local max-pooling and scatter use the lattice's own cells;
- the 3D U-Net is local (``model.unet3d_norm = "none"``: group norm's statistics would span the
  window), each window keeps only the voxels farther than the U-Net's reach
  (:func:`core.methods.convonet.unet3d_radius`) from its cut sides, windows start on multiples of
  the U-Net's pooling factor, and windows are clipped to the scene lattice, whose own border is
  where the whole-scene pass pads with zeros too.

Frames: points and queries (N, 3) in scene units; the lattice's cell (i, j, k) covers
``origin + voxel * ([i, i + 1) x [j, j + 1) x [k, k + 1))``; a :class:`VolumeFrame` is a box of
its cells; feature volumes are (1, C, nz, ny, nx).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from core.methods.convonet import ConvONet, scatter_mean, unet3d_radius


@dataclass(frozen=True)
class VolumeFrame:
    """Cells [start, start + shape) (per axis x y z) of the lattice of side ``voxel`` anchored at
    ``origin`` (the corner of the lattice's cell (0, 0, 0)).

    Windows of one scene share ``origin`` and differ in ``start``, so every window computes a
    point's cell as the same float ``(p - origin) / voxel`` minus an integer, and a point on a
    cell boundary lands in the same cell in every window.
    """

    origin: tuple[float, float, float]
    voxel: float
    shape: tuple[int, int, int]
    start: tuple[int, int, int] = (0, 0, 0)

    @classmethod
    def covering(
        cls, lo: np.ndarray, hi: np.ndarray, voxel: float, multiple: int = 1
    ) -> VolumeFrame:
        """The cells that cover the box [lo, hi] of the lattice anchored at the scene's origin,
        each side a multiple of ``multiple`` cells (the U-Net's pooling factor)."""
        start = np.floor(np.asarray(lo, np.float64) / voxel).astype(int)
        stop = np.floor(np.asarray(hi, np.float64) / voxel).astype(int) + 1
        n = -(-(stop - start) // multiple) * multiple
        return cls(
            (0.0, 0.0, 0.0), float(voxel), tuple(int(v) for v in n), tuple(int(v) for v in start)
        )

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    def window(self, lo: np.ndarray, hi: np.ndarray) -> VolumeFrame:
        """The cells [lo, hi) of this frame (per axis x y z, relative to its start)."""
        return VolumeFrame(
            self.origin,
            self.voxel,
            tuple(int(b - a) for a, b in zip(lo, hi, strict=True)),
            tuple(int(s + a) for s, a in zip(self.start, lo, strict=True)),
        )

    def continuous(self, p: torch.Tensor) -> torch.Tensor:
        """(..., 3) scene points -> coordinates in this frame's cells (cell i spans [i, i + 1))."""
        origin = torch.as_tensor(self.origin, dtype=p.dtype, device=p.device)
        start = torch.as_tensor(self.start, dtype=p.dtype, device=p.device)
        return (p - origin) / self.voxel - start  # minus an integer: exact, the same cells


def _local(u: torch.Tensor) -> torch.Tensor:
    """Lattice coordinates -> the offset inside the voxel, in [0, 1) (what the networks see)."""
    return u - torch.floor(u)


def encode_volume(model: ConvONet, points: torch.Tensor, frame: VolumeFrame) -> torch.Tensor:
    """Feature volume (1, C, nz, ny, nx) of the scene points (T, 3) that fall in ``frame``;
    points outside it are left out (not clamped onto its border, as the object model does)."""
    enc = model.encoder
    u = frame.continuous(points)
    cells = torch.floor(u).long()
    n = torch.as_tensor(frame.shape, device=points.device)
    inside = ((cells >= 0) & (cells < n)).all(-1)
    cells, u = cells[inside], u[inside]
    nx, ny, nz = frame.shape
    c_dim = model.config.model.c_dim
    if len(cells) == 0:
        volume = points.new_zeros(1, c_dim, nz, ny, nx)
    else:
        index = (cells[:, 0] + nx * (cells[:, 1] + ny * cells[:, 2]))[None]
        feats, _ = enc.point_features(_local(u)[None], {"grid": index}, frame.n_cells)
        volume = scatter_mean(feats.transpose(1, 2), index, frame.n_cells)
        volume = volume.reshape(1, c_dim, nz, ny, nx)
    return enc.unets["grid"](volume)


def decode_volume(
    model: ConvONet, features: torch.Tensor, frame: VolumeFrame, queries: torch.Tensor
) -> torch.Tensor:
    """Occupancy logits (N,) at scene points (N, 3), trilinear in the feature volume of
    ``frame`` (borders replicated outside it)."""
    u = frame.continuous(queries)
    size = torch.as_tensor(frame.shape, dtype=u.dtype, device=u.device)
    vgrid = (2 * u / size - 1)[None, :, None, None]  # (1, N, 1, 1, 3), x y z -> W H D
    c = F.grid_sample(features, vgrid, mode="bilinear", padding_mode="border", align_corners=False)
    c = c.reshape(1, features.shape[1], -1).transpose(1, 2)
    return model.decoder.mlp(_local(u)[None], c)[0]


def window_margin(model: ConvONet) -> int:
    """Cells a window must keep beyond the voxels it contributes: the U-Net's reach, rounded up
    to the pooling factor."""
    levels = model.config.model.unet3d_levels
    f = 2 ** (levels - 1)
    return int(math.ceil(unet3d_radius(levels) / f) * f)


def sliding_window_features(
    model: ConvONet, points: torch.Tensor, frame: VolumeFrame, keep: int = 32
) -> tuple[torch.Tensor, int]:
    """The scene's feature volume (1, C, nz, ny, nx), computed on windows that each contribute a
    block of ``keep`` cells per axis (a multiple of the pooling factor) and see
    :func:`window_margin` cells more on every side (clipped to the lattice). Returns the volume
    and the number of windows. Equals ``encode_volume(model, points, frame)`` to float
    rounding when the model's U-Net is local (``unet3d_norm="none"``)."""
    if model.config.model.unet3d_norm != "none":
        raise ValueError("sliding windows need a local U-Net (model.unet3d_norm='none')")
    f = 2 ** (model.config.model.unet3d_levels - 1)
    if keep % f or any(n % f for n in frame.shape):
        raise ValueError(f"keep {keep} and the lattice {frame.shape} must be multiples of {f}")
    margin = window_margin(model)
    nx, ny, nz = frame.shape
    out = points.new_zeros(1, model.config.model.c_dim, nz, ny, nx)
    shape = np.asarray(frame.shape)
    starts = [range(0, n, keep) for n in frame.shape]
    count = 0
    for i in starts[0]:
        for j in starts[1]:
            for k in starts[2]:
                a = np.array([i, j, k])
                b = np.minimum(a + keep, shape)
                lo = np.maximum(a - margin, 0)
                hi = np.minimum(b + margin, shape)
                fea = encode_volume(model, points, frame.window(lo, hi))
                s = a - lo  # where the kept block starts inside the window
                e = s + (b - a)
                out[:, :, a[2] : b[2], a[1] : b[1], a[0] : b[0]] = fea[
                    :, :, s[2] : e[2], s[1] : e[1], s[0] : e[0]
                ]
                count += 1
    return out, count
