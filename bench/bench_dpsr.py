"""Bench: the differentiable Poisson solver and SAP's optimisation on the CPU (issue 11's floors).

1. DPSR forward + backward (splat, rfftn solve, shift/scale, and the gradient to points and
   normals) at 128^3 with 20,000 oriented points, best of --repeats; floor 0.5 s on 2 cores.
   Beside it, in the same run, the plain reference formulation (numpy DFT matrices and loops,
   forward only) and the fast path at the reference's size (64^3, 5,000 points).
2. SAP optimisation per object (``core.sap_optim`` defaults: grids 32/64/128, 150/150/60 steps)
   on the first --objects test instances of a dataset from 3,000 noisy points: seconds (floor:
   2 minutes per object), Chamfer-L1 and F@1% against the ground truth, watertight.

    .venv/bin/python bench/bench_dpsr.py [DATASET] [--objects 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.data import noisy_subsample  # noqa: E402
from core.dpsr import dpsr, dpsr_reference  # noqa: E402
from core.evaluate import mesh_scores  # noqa: E402
from core.sap_optim import SAPOptimConfig, reconstruct_cloud  # noqa: E402
from datagen.dataset import Dataset  # noqa: E402
from datagen.provenance import versions  # noqa: E402


def _sphere(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return 0.5 + 0.3 * d, d


def time_dpsr(res: int, n: int, repeats: int, backward: bool) -> float:
    p, d = _sphere(n)
    best = float("inf")
    for _ in range(repeats):
        pts = torch.as_tensor(p, dtype=torch.float32)[None].requires_grad_(backward)
        nrm = torch.as_tensor(d, dtype=torch.float32)[None].requires_grad_(backward)
        t0 = time.perf_counter()
        chi = dpsr(pts, nrm, res)
        if backward:
            (chi * chi).sum().backward()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dataset", nargs="?", default=str(ROOT / "out" / "demo" / "dataset"))
    p.add_argument("--objects", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    print(f"# bench_dpsr: torch threads {torch.get_num_threads()}; versions {versions()}\n")
    fb = time_dpsr(128, 20_000, args.repeats, backward=True)
    fw = time_dpsr(128, 20_000, args.repeats, backward=False)
    print("| DPSR | seconds | |\n|---|---:|---|")
    print(
        f"| 128^3, 20k points, forward + backward | {fb:.3f} | floor 0.5 s: {'holds' if fb <= 0.5 else 'MISSED'} |"
    )
    print(f"| 128^3, 20k points, forward | {fw:.3f} | |")
    small = time_dpsr(64, 5000, args.repeats, backward=False)
    pts, nrm = _sphere(5000)
    t0 = time.perf_counter()
    dpsr_reference(pts, nrm, 64)
    ref = time.perf_counter() - t0
    print(
        f"| 64^3, 5k points, forward: fast / reference (numpy DFT matrices, loops) | {small:.3f} / {ref:.2f} | {ref / small:.0f}x |"
    )
    if not Path(args.dataset).is_dir():
        print(f"\n(no dataset at {args.dataset}: SAP per object skipped)")
        return 0
    dataset = Dataset(args.dataset)
    cfg = SAPOptimConfig()
    print(
        f"\n## SAP optimisation per object ({cfg.grids} grids, {cfg.steps} steps, 3,000 noisy inputs)\n"
    )
    print(
        "| instance | seconds | Chamfer-L1 | F@1% | NC | watertight |\n|---|---:|---:|---:|---:|---|"
    )
    for inst in dataset.instances("test")[: args.objects]:
        cloud = inst.load_pointcloud()
        inputs = noisy_subsample(cloud.points, 3000, 0.005, np.random.default_rng(0))
        t0 = time.perf_counter()
        result = reconstruct_cloud(inputs, cfg)
        seconds = time.perf_counter() - t0
        m = mesh_scores(result.mesh, inst, 100_000)
        print(
            f"| {inst.id} | {seconds:.1f} | {m['chamfer_l1']:.4f} | {m['fscore@0.01']:.3f} | "
            f"{m['normal_consistency']:.3f} | {result.mesh.is_watertight and result.mesh.is_volume} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
