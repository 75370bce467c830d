"""The differentiable Poisson solver of Shape As Points (Peng et al., NeurIPS 2021), batched.

An oriented point cloud becomes an indicator-like field chi on a periodic grid:

1. splat the normals onto the grid's nodes with trilinear weights (:func:`splat`, periodic);
2. in the spectral domain, ``chi~ = g~_sigma(k) * (i w . v~) / (-|w|^2)`` with ``w = 2 pi k``
   (the divergence of the normal field divided by the Laplacian), the DC term set to 0, and the
   Gaussian ``g~_sigma(k) = exp(-0.5 (2 sigma |k| / r)^2)`` of the authors' code (sigma in grid
   cells; 0 disables it). For even r the divergence leaves out each axis's Nyquist frequency
   (the usual spectral derivative of a real signal; the authors' rfftn code keeps it with the
   sign rfftfreq gives it, which makes the result depend on which axis is the half-spectrum
   one);
3. inverse FFT; shift chi so its mean at the input points is 0 and scale it so the grid's corner
   node is +0.5: outside positive, inside negative, the surface at chi = 0.

Frames and shapes: points (B, N, 3) in the unit cube [0, 1)^3 (the grid's frame: node (i, j, k)
sits at (i, j, k) / r, and the grid wraps around), normals (B, N, 3) outward; grids (B, r, r, r)
indexed [x, y, z]. :func:`unit_from_canonical` maps the canonical object frame into it with a
margin, since a shape touching the border would wrap onto the opposite side.

Everything is differentiable in points and normals (torch.fft; gradcheck in float64 in
tests/core/test_dpsr.py); :func:`dpsr_reference` is a plain numpy formulation (explicit DFT
matrices, a loop per point) that the fast path is tested against.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import torch

#: Canonical objects (the cube of side 1 + padding 0.1) are placed in a cube of this side inside
#: the unit grid, leaving room so the periodic field does not wrap onto the shape.
CANONICAL_SPAN = 1.1 / 0.8


def unit_from_canonical(p: torch.Tensor, span: float = CANONICAL_SPAN) -> torch.Tensor:
    """Canonical points -> the grid's unit cube: ``p / span + 0.5``."""
    return p / span + 0.5


def canonical_from_unit(u: torch.Tensor, span: float = CANONICAL_SPAN) -> torch.Tensor:
    return (u - 0.5) * span


def _corners(points: torch.Tensor, res: int):
    """For each point, its 8 surrounding nodes (B, N, 8) flat indices (periodic) and trilinear
    weights (B, N, 8), corner (i, j, k) in {0, 1}^3 at position 4 i + 2 j + k."""
    x = points * res
    base = torch.floor(x)
    frac = x - base  # (B, N, 3)
    base = base.long()
    lo = base % res
    hi = (base + 1) % res
    # Per axis: the two node coordinates and their weights, (2, B, N) each.
    node = [torch.stack((lo[..., a], hi[..., a])) for a in range(3)]
    wt = [torch.stack((1 - frac[..., a], frac[..., a])) for a in range(3)]
    idx = (node[0][:, None, None] * res + node[1][None, :, None]) * res + node[2][None, None, :]
    w = wt[0][:, None, None] * wt[1][None, :, None] * wt[2][None, None, :]  # (2, 2, 2, B, N)
    return idx.reshape(8, *points.shape[:-1]).movedim(0, -1), w.reshape(
        8, *points.shape[:-1]
    ).movedim(0, -1)


def splat(points: torch.Tensor, values: torch.Tensor, res: int) -> torch.Tensor:
    """Trilinear, periodic splatting: points (B, N, 3) in [0, 1), values (B, N, C) ->
    grid (B, C, r, r, r); each value is shared among its 8 surrounding nodes by its weights."""
    b, _, c = values.shape
    idx, w = _corners(points, res)  # (B, N, 8)
    contrib = values.transpose(1, 2)[..., None] * w[:, None]  # (B, C, N, 8)
    flat = idx.reshape(b, 1, -1).expand(-1, c, -1)
    # Scattered straight into the (B, C, r^3) layout the FFT reads: no transposed copy of it.
    grid = values.new_zeros(b, c, res**3).scatter_add(2, flat, contrib.reshape(b, c, -1))
    return grid.view(b, c, res, res, res)


def interpolate(grid: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear, periodic interpolation (the adjoint of :func:`splat`): grid (B, r, r, r) at
    points (B, N, 3) in [0, 1) -> (B, N)."""
    b, res = grid.shape[0], grid.shape[1]
    idx, w = _corners(points, res)
    vals = grid.reshape(b, -1).gather(1, idx.reshape(b, -1)).reshape(idx.shape)
    return (vals * w).sum(-1)


def frequencies(res: int, dtype: torch.dtype, device: torch.device | None = None) -> torch.Tensor:
    """Integer frequencies (r, r, r // 2 + 1, 3) of rfftn over a grid of r nodes per axis."""
    k = torch.fft.fftfreq(res, d=1.0 / res, dtype=dtype, device=device)
    kz = torch.fft.rfftfreq(res, d=1.0 / res, dtype=dtype, device=device)
    return torch.stack(torch.meshgrid(k, k, kz, indexing="ij"), -1)


def gaussian_filter(k: torch.Tensor, res: int, sigma: float) -> torch.Tensor:
    """The authors' spectral Gaussian exp(-0.5 (2 sigma |k| / r)^2) on frequencies (..., 3)."""
    return torch.exp(-0.5 * (2.0 * sigma * torch.linalg.vector_norm(k, dim=-1) / res) ** 2)


@functools.lru_cache(maxsize=8)
def _spectral_operator(res: int, sigma: float, dtype: torch.dtype, device: str) -> torch.Tensor:
    """(3, r, r, r // 2 + 1) complex: the spectrum of the normal field's three components maps
    to chi's by ``(op * spec).sum(0)``: the divergence ``i w_d``, the Gaussian, the inverse
    Laplacian ``-1 / |w|^2``, and 0 at DC. Made once per grid (it costs as much as the solve)."""
    k = frequencies(res, dtype, torch.device(device))
    w = 2.0 * math.pi * k  # d/dx in the unit cube is multiplication by i w
    # The first derivative of a real signal's Nyquist mode (even r) is not real: its i w is 0.
    wd = torch.where(k.abs() == res / 2, torch.zeros_like(w), w)
    lap = -(w**2).sum(-1)
    lap[0, 0, 0] = 1.0  # the DC term is set to 0 below; avoid 0 / 0
    scalar = 1.0 / lap
    if sigma > 0:
        scalar = scalar * gaussian_filter(k, res, sigma)
    scalar[0, 0, 0] = 0.0
    return (1j * wd * scalar[..., None]).permute(3, 0, 1, 2).contiguous()


def solve(v: torch.Tensor, sigma: float) -> torch.Tensor:
    """The spectral Poisson solve: normal field (B, 3, r, r, r) -> chi (B, r, r, r), zero mean
    (no shift or scale)."""
    op = _spectral_operator(v.shape[-1], float(sigma), v.dtype, str(v.device))
    return _SpectralSolve.apply(v, op)


class _SpectralSolve(torch.autograd.Function):
    """chi = irfftn(sum_d op_d * rfftn(v_d)): a circular convolution of each normal component
    with a real kernel (op is Hermitian), so its adjoint is the convolution with the mirrored
    kernel, ``irfftn(conj(op_d) * rfftn(g))``. Written out because autograd's rule for rfftn
    runs full complex FFTs of all three components: this backward costs what the forward does
    (one real FFT of g, three inverse ones). gradcheck in float64 checks it."""

    @staticmethod
    def forward(ctx, v: torch.Tensor, op: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(op)
        res = v.shape[-1]
        spec = torch.fft.rfftn(v, dim=(2, 3, 4))  # (B, 3, r, r, r//2+1)
        return torch.fft.irfftn((op[None] * spec).sum(1), s=(res, res, res), dim=(1, 2, 3))

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        (op,) = ctx.saved_tensors
        res = g.shape[-1]
        spec = torch.fft.rfftn(g, dim=(1, 2, 3))[:, None]  # (B, 1, r, r, r//2+1)
        return torch.fft.irfftn(op.conj()[None] * spec, s=(res, res, res), dim=(2, 3, 4)), None


def dpsr(
    points: torch.Tensor,
    normals: torch.Tensor,
    res: int,
    sigma: float = 2.0,
    shift: bool = True,
    scale: bool = True,
) -> torch.Tensor:
    """chi (B, r, r, r) of oriented points (B, N, 3) in [0, 1) with normals (B, N, 3); see the
    module doc. sigma: the Gaussian's width in grid cells (the authors': 2 at 128^3)."""
    chi = solve(splat(points, normals, res), sigma)
    if shift:
        chi = chi - interpolate(chi, points).mean(1)[:, None, None, None]
    if scale:
        chi = 0.5 * chi / chi[:, 0, 0, 0].abs()[:, None, None, None]
    return chi


def dpsr_reference(
    points: np.ndarray, normals: np.ndarray, res: int, sigma: float = 2.0
) -> np.ndarray:
    """The same field for one shape (N, 3), written out plainly: a Python loop splats each
    point, dense DFT matrices transform (no FFT), the frequencies are the full complex grid.
    float64; (r, r, r). Slow: for tests on small grids."""
    v = np.zeros((3, res, res, res))
    for p, nrm in zip(np.asarray(points, np.float64), np.asarray(normals, np.float64), strict=True):
        x = p * res
        base = np.floor(x).astype(int)
        f = x - base
        for off in itertools.product((0, 1), repeat=3):
            w = np.prod([f[a] if off[a] else 1 - f[a] for a in range(3)])
            i, j, k = (base + np.array(off)) % res
            v[:, i, j, k] += w * nrm
    n = np.arange(res)
    kk = np.where(n < (res + 1) // 2, n, n - res)  # integer frequencies, numpy's fftfreq order
    dft = np.exp(-2j * np.pi * np.outer(kk, n) / res)  # forward, rows: frequency
    # optimize=True contracts one axis at a time (r^4 work); unoptimised einsum loops r^7 times.
    spec = np.einsum("ai,bj,ck,dijk->dabc", dft, dft, dft, v, optimize=True)
    kx, ky, kz = np.meshgrid(kk, kk, kk, indexing="ij")
    w = 2 * np.pi * np.stack([kx, ky, kz])
    wd = np.where(np.abs(np.stack([kx, ky, kz])) == res / 2, 0.0, w)  # no Nyquist derivative
    div = (1j * wd * spec).sum(0)
    if sigma > 0:
        div *= np.exp(-0.5 * (2 * sigma * np.sqrt(kx**2 + ky**2 + kz**2) / res) ** 2)
    lap = -(w**2).sum(0)
    lap[0, 0, 0] = 1.0
    phi = div / lap
    phi[0, 0, 0] = 0
    inv = np.conj(dft) / res
    chi = np.einsum("ai,bj,ck,abc->ijk", inv, inv, inv, phi, optimize=True).real
    # shift and scale, with the same trilinear periodic interpolation written as a loop
    vals = []
    for p in np.asarray(points, np.float64):
        x = p * res
        base = np.floor(x).astype(int)
        f = x - base
        s = 0.0
        for off in itertools.product((0, 1), repeat=3):
            w8 = np.prod([f[a] if off[a] else 1 - f[a] for a in range(3)])
            s += w8 * chi[tuple((base + np.array(off)) % res)]
        vals.append(s)
    chi = chi - np.mean(vals)
    return 0.5 * chi / abs(chi[0, 0, 0])


def field_gradient(chi: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """The gradient of chi (r, r, r) at points (V, 3) in [0, 1): central differences on the
    periodic grid (per unit of the cube), trilinearly interpolated. (V, 3)."""
    res = chi.shape[0]
    grads = [(torch.roll(chi, -1, a) - torch.roll(chi, 1, a)) * (res / 2.0) for a in range(3)]
    return torch.stack([interpolate(g[None], points[None])[0] for g in grads], -1)


def _zero_level(chi: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """scikit-image marching cubes of chi (r, r, r) at 0: vertices (V, 3) in the unit cube (node
    i at i / r), faces (F, 3) oriented outward (towards positive chi).

    The grid is padded with one layer of +0.5 (outside) on every side, so the mesh is closed
    even where negative chi reaches the grid's border (an untrained network's field, points
    pushed to the seam): it is capped there instead of left open. Where the field is positive
    at the border, as DPSR's is for a shape inside the grid, the caps are empty and the result
    is the plain zero level."""
    from skimage import measure

    res = chi.shape[0]
    grid = np.pad(chi.detach().cpu().double().numpy(), 1, mode="constant", constant_values=0.5)
    verts, faces, _, _ = measure.marching_cubes(grid, level=0.0, allow_degenerate=False)
    # scikit-image's default winding ("descent") already faces towards increasing chi: outward.
    return (verts - 1.0) / res, np.ascontiguousarray(faces)


class _MarchingCubesBackward(torch.autograd.Function):
    """Identity on the vertices in forward; SAP's rule from vertex gradients to chi in backward."""

    @staticmethod
    def forward(ctx, chi: torch.Tensor, verts: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(chi, verts)
        return verts.clone()

    @staticmethod
    def backward(ctx, grad_v: torch.Tensor):  # type: ignore[override]
        chi, v = ctx.saved_tensors
        n = field_gradient(chi.detach(), v)
        n = n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp(min=1e-12)
        dchi = -(grad_v * n).sum(-1)  # (V,): dv/dchi = -n
        # Cap vertices past the last node wrap to the first (the splat is periodic).
        grid = splat((v % 1.0)[None], dchi[None, :, None], chi.shape[0])[0, 0]
        return grid, None


def marching_cubes(chi: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
    """The zero level of chi (r, r, r): vertices (V, 3) in the unit cube, differentiable in chi
    by SAP's rule (a vertex moves against the outward normal n when chi grows under it,
    ``dv/dchi = -n``, the gradient splatted to the vertex's 8 grid nodes with trilinear
    weights), and faces (F, 3) int64, outward."""
    verts, faces = _zero_level(chi)
    v = torch.as_tensor(verts, dtype=chi.dtype, device=chi.device)
    return _MarchingCubesBackward.apply(chi, v), faces
