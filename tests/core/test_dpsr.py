"""The differentiable Poisson solver: against a plain reference, on a sphere, and gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.dpsr import dpsr, dpsr_reference, interpolate, splat


def _sphere(n: int, radius: float = 0.3, centre=(0.5, 0.5, 0.5), seed: int = 0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(centre) + radius * d, d


def test_splat_and_interpolate_are_adjoint_and_conserve_mass() -> None:
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 50, 3, generator=g, dtype=torch.float64)
    vals = torch.randn(2, 50, 1, generator=g, dtype=torch.float64)
    grid = torch.randn(2, 8, 8, 8, generator=g, dtype=torch.float64)
    s = splat(pts, vals, 8)[:, 0]
    torch.testing.assert_close(s.sum((1, 2, 3)), vals.sum((1, 2)))  # weights sum to 1 per point
    # <splat(v), g> == <v, interpolate(g)>
    lhs = (s * grid).sum((1, 2, 3))
    rhs = (vals[..., 0] * interpolate(grid, pts)).sum(1)
    torch.testing.assert_close(lhs, rhs)


@pytest.mark.parametrize("sigma", [0.0, 2.0])
def test_fast_solver_equals_the_plain_reference(sigma: float) -> None:
    p, n = _sphere(300, 0.25, (0.45, 0.55, 0.5))
    ref = dpsr_reference(p, n, 12, sigma)
    fast = dpsr(torch.as_tensor(p)[None], torch.as_tensor(n)[None], 12, sigma)[0].numpy()
    np.testing.assert_allclose(fast, ref, atol=1e-10)


def test_sphere_sign_and_zero_level() -> None:
    res, radius = 64, 0.3
    p, n = _sphere(20000, radius)
    chi = dpsr(torch.as_tensor(p)[None], torch.as_tensor(n)[None], res, sigma=2.0)[0]
    c = res // 2
    assert chi[c, c, c] < -0.3  # inside negative (the authors' code gives -0.52 at 128^3)
    assert chi[0, 0, 0] == pytest.approx(0.5)  # corner +0.5
    assert interpolate(chi[None], torch.as_tensor(p)[None]).mean().abs() < 1e-9  # shifted
    # The zero crossing along rays from the centre lies within one voxel of the sphere.
    rng = np.random.default_rng(1)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.linspace(0.05, 0.45, 401)
    ray = 0.5 + d[:, None, :] * t[None, :, None]  # (200, 401, 3)
    vals = interpolate(chi[None], torch.as_tensor(ray.reshape(1, -1, 3)))[0].reshape(200, 401)
    vals = vals.numpy()
    first = np.argmax(vals > 0, axis=1)  # first sample outside
    assert (vals[:, 0] < 0).all() and (first > 0).all()
    crossing = t[first]
    assert np.abs(crossing - radius).max() < 1.0 / res


def test_batched_equals_one_by_one() -> None:
    a = _sphere(500, 0.2, seed=1)
    b = _sphere(500, 0.3, (0.4, 0.5, 0.55), seed=2)
    pts = torch.as_tensor(np.stack([a[0], b[0]]))
    nrm = torch.as_tensor(np.stack([a[1], b[1]]))
    both = dpsr(pts, nrm, 16)
    for i in range(2):
        torch.testing.assert_close(both[i], dpsr(pts[i : i + 1], nrm[i : i + 1], 16)[0])


def test_gradcheck_in_points_and_normals() -> None:
    p, n = _sphere(20, 0.25, seed=3)
    pts = torch.as_tensor(p, dtype=torch.float64)[None].requires_grad_()
    nrm = torch.as_tensor(n, dtype=torch.float64)[None].requires_grad_()
    w = torch.randn(1, 6, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def f(pp, nn):
        return (dpsr(pp, nn, 6, sigma=1.0) * w).sum()

    assert torch.autograd.gradcheck(f, (pts, nrm), eps=1e-6, atol=1e-5)


def _sdf_sphere(res: int, radius: float) -> torch.Tensor:
    x = torch.arange(res, dtype=torch.float64) / res
    gx, gy, gz = torch.meshgrid(x, x, x, indexing="ij")
    return torch.sqrt((gx - 0.5) ** 2 + (gy - 0.5) ** 2 + (gz - 0.5) ** 2) - radius


def _mean_radius(chi: torch.Tensor) -> torch.Tensor:
    from core.dpsr import marching_cubes

    v, _ = marching_cubes(chi)
    return torch.linalg.vector_norm(v - 0.5, dim=-1).mean()


def test_marching_cubes_mesh_is_closed_and_outward() -> None:
    import trimesh

    from core.dpsr import marching_cubes

    v, f = marching_cubes(_sdf_sphere(32, 0.3))
    mesh = trimesh.Trimesh(v.numpy(), f, process=True)
    assert mesh.is_watertight and mesh.volume > 0  # outward faces give a positive volume
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 0.3**3, rel=0.02)


@pytest.mark.parametrize("field", ["uniform", "tilt"])
def test_marching_cubes_backward_matches_finite_differences(field: str) -> None:
    """dL/d(eps) for chi + eps * g, L the mesh's mean vertex radius: SAP's backward pass summed
    against g, and central finite differences of the real extraction. chi is a signed distance
    in cube units, where dv/dchi = -n is the true derivative of a vertex along the normal."""
    res = 48
    chi = _sdf_sphere(res, 0.3).requires_grad_()
    x = torch.arange(res, dtype=torch.float64) / res
    gx, _, _ = torch.meshgrid(x, x, x, indexing="ij")
    g = torch.ones_like(gx) if field == "uniform" else (gx - 0.5)
    (grad,) = torch.autograd.grad(_mean_radius(chi), chi)
    analytic = float((grad * g).sum())
    eps = 1e-3
    with torch.no_grad():
        fd = float((_mean_radius(chi + eps * g) - _mean_radius(chi - eps * g)) / (2 * eps))
    if field == "uniform":
        assert analytic == pytest.approx(-1.0, rel=0.02)  # the sphere shrinks by eps
    assert analytic == pytest.approx(fd, rel=0.05, abs=0.01)
