"""Bench: the differentiable Poisson solver and SAP's optimisation on the CPU (issue 11's floors).

1. DPSR forward + backward (splat, rfftn solve, shift/scale, and the gradient to points and
   normals) at 128^3 with 20,000 oriented points, best of --repeats; floor 0.5 s on 2 cores.
   Beside it, in the same run, the plain reference formulation (numpy DFT matrices and loops,
   forward only) and the fast path at the reference's size (64^3, 5,000 points).
2. SAP optimisation per object (``core.sap_optim`` defaults: grids 32/64/128, 150/150/60 steps,
   or ``--sap-grids`` / ``--sap-steps``) on the first --objects instances of --split of a
   dataset from 3,000 noisy points (sigma 0.005, no normals): seconds (floor: 2 minutes per
   object), IoU, Chamfer-L1, NC and F@1% against the ground truth, watertight. The peers in the
   same run, on the same noisy points: screened Poisson (Kazhdan & Hoppe's code through
   pymeshlab, depth 7 = 128^3, its defaults otherwise) *with their ground-truth normals*, which
   SAP never sees, and *with normals estimated from the points* (pymeshlab's k-nearest-neighbour
   PCA normals, k 10, oriented by its spanning-tree propagation), the fair peer for unoriented
   input. pymeshlab is a bench-only dependency: ``.venv/bin/pip install -r requirements/bench.txt``.

    .venv/bin/python bench/bench_dpsr.py [DATASET] [--objects 4] [--repeats 3]
    # the peer table: 20 procedural instances, 5 per class, one view each (the bench reads meshes
    # and point clouds only), all splits
    .venv/bin/python -m datagen render out/peer20 --instances 5 --views 1 --resolution 32 --seed 2
    .venv/bin/python -u bench/bench_dpsr.py out/peer20 --split all --objects 20 --skip-solver \
        --sap-grids 32 64 --sap-steps 100 100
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


def screened_poisson(points: np.ndarray, normals: np.ndarray, depth: int = 7):
    """Screened Poisson surface reconstruction (pymeshlab) of oriented points, as a trimesh."""
    import pymeshlab
    import trimesh

    ms = pymeshlab.MeshSet()
    ms.add_mesh(
        pymeshlab.Mesh(
            vertex_matrix=np.asarray(points, np.float64),
            v_normals_matrix=np.asarray(normals, np.float64),
        )
    )
    ms.generate_surface_reconstruction_screened_poisson(depth=depth)
    m = ms.current_mesh()
    return trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True)


def estimated_normals(points: np.ndarray, k: int = 10) -> np.ndarray:
    """Unit normals estimated from the points alone (pymeshlab: PCA of the k nearest neighbours,
    orientation propagated over a spanning tree), (N, 3)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, np.float64)))
    ms.compute_normal_for_point_clouds(k=k)
    n = ms.current_mesh().vertex_normal_matrix()
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dataset", nargs="?", default=str(ROOT / "out" / "demo" / "dataset"))
    p.add_argument("--objects", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--split", default="test", help="train, val, test or all")
    p.add_argument("--skip-solver", action="store_true", help="no DPSR timings (part 1)")
    p.add_argument("--sap-grids", type=int, nargs="+", default=None)
    p.add_argument("--sap-steps", type=int, nargs="+", default=None)
    args = p.parse_args(argv)
    print(f"# bench_dpsr: torch threads {torch.get_num_threads()}; versions {versions()}\n")
    if not args.skip_solver:
        solver_timings(args.repeats)
    if not Path(args.dataset).is_dir():
        print(f"\n(no dataset at {args.dataset}: SAP per object skipped)")
        return 0
    cfg = SAPOptimConfig()
    if args.sap_grids or args.sap_steps:
        cfg = SAPOptimConfig(
            grids=tuple(args.sap_grids or cfg.grids), steps=tuple(args.sap_steps or cfg.steps)
        )
    peers(Dataset(args.dataset), args.split, args.objects, cfg)
    return 0


def solver_timings(repeats: int) -> None:
    fb = time_dpsr(128, 20_000, repeats, backward=True)
    fw = time_dpsr(128, 20_000, repeats, backward=False)
    print("| DPSR | seconds | |\n|---|---:|---|")
    print(
        f"| 128^3, 20k points, forward + backward | {fb:.3f} | floor 0.5 s: {'holds' if fb <= 0.5 else 'MISSED'} |"
    )
    print(f"| 128^3, 20k points, forward | {fw:.3f} | |")
    small = time_dpsr(64, 5000, repeats, backward=False)
    pts, nrm = _sphere(5000)
    t0 = time.perf_counter()
    dpsr_reference(pts, nrm, 64)
    ref = time.perf_counter() - t0
    print(
        f"| 64^3, 5k points, forward: fast / reference (numpy DFT matrices, loops) | {small:.3f} / {ref:.2f} | {ref / small:.0f}x |"
    )


def peers(dataset: Dataset, split: str, objects: int, cfg: SAPOptimConfig) -> None:
    """Part 2: SAP against screened Poisson with true and with estimated normals."""
    try:
        import pymeshlab
    except ImportError:
        print("\n(pymeshlab missing: pip install -r requirements/bench.txt; no Poisson baseline)")
        pymeshlab = None
    print(
        f"\n## Per object: SAP ({cfg.grids} grids, {cfg.steps} steps) from 3,000 noisy points "
        "without normals; screened Poisson (depth 7) from the same points with true normals and "
        "with estimated ones\n"
    )
    cols = ("iou", "chamfer_l1", "normal_consistency", "fscore@0.01")
    print(
        "| instance | method | seconds | IoU | Chamfer-L1 | NC | F@1% | watertight |\n"
        "|---|---|---:|---:|---:|---:|---:|---|"
    )
    names = ("SAP", "screened Poisson, true normals", "screened Poisson, estimated normals")
    rows: dict[str, list[dict[str, float]]] = {name: [] for name in names}
    chosen = dataset.instances(None if split == "all" else split)[:objects]
    for inst in chosen:
        cloud = inst.load_pointcloud()
        rng = np.random.default_rng(0)
        idx = rng.choice(len(cloud.points), 3000, replace=False)
        inputs = noisy_subsample(cloud.points[idx], None, 0.005, rng)
        runs = [("SAP", lambda x=inputs: reconstruct_cloud(x, cfg).mesh)]
        if pymeshlab is not None:
            runs.append((names[1], lambda x=inputs, n=cloud.normals[idx]: screened_poisson(x, n)))
            runs.append((names[2], lambda x=inputs: screened_poisson(x, estimated_normals(x))))
        for name, run in runs:
            t0 = time.perf_counter()
            mesh = run()
            seconds = time.perf_counter() - t0
            m = mesh_scores(mesh, inst, 100_000)
            tight = bool(mesh.is_watertight and mesh.is_volume)
            rows[name].append(
                {"seconds": seconds, "watertight": tight, **{k: m.get(k, np.nan) for k in cols}}
            )
            print(
                f"| {inst.id} | {name} | {seconds:.1f} | {m.get('iou', np.nan):.3f} | "
                f"{m['chamfer_l1']:.4f} | {m['normal_consistency']:.3f} | {m['fscore@0.01']:.3f} | "
                f"{tight} |"
            )
    for name, rs in rows.items():
        if rs:
            mean = {k: float(np.nanmean([r[k] for r in rs])) for k in ("seconds", *cols)}
            tight = sum(r["watertight"] for r in rs)
            print(
                f"| **mean of {len(rs)}** | {name} | {mean['seconds']:.1f} | {mean['iou']:.3f} | "
                f"{mean['chamfer_l1']:.4f} | {mean['normal_consistency']:.3f} | "
                f"{mean['fscore@0.01']:.3f} | {tight}/{len(rs)} |"
            )
    sap = np.mean([r["chamfer_l1"] for r in rows["SAP"]]) if rows["SAP"] else np.nan
    for name in names[1:]:
        if rows[name]:
            spsr = np.mean([r["chamfer_l1"] for r in rows[name]])
            print(f"\nChamfer-L1 SAP / {name}: {sap / spsr:.2f}x (<= 1: SAP at least as good)")


if __name__ == "__main__":
    sys.exit(main())
