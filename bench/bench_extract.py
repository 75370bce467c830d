"""Seconds per object for MISE vs dense mesh extraction at the same effective resolution.

Two occupancy functions: an analytic torus (a sigmoid of its signed distance; evaluation is almost
free, so this measures MISE's own bookkeeping) and a small ONet trained for a few seconds on a
sphere (evaluation dominates, as in real use). Both methods end on the same (R0 * 2^steps + 1)^3
lattice; the table gives wall seconds, the seconds spent inside the occupancy function, points
evaluated, the ratios MISE / dense, and how far the two meshes' vertices are apart (in fine cells).

    .venv/bin/python bench/bench_extract.py                 # 128^3 effective, CPU-sized ONet
    .venv/bin/python bench/bench_extract.py --paper-onet    # the paper's ONet size (slow on CPU)
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.extract import extract_mesh
from core.methods.onet import ONet, ONetConfig, ONetModelConfig


def torus_occupancy(p: np.ndarray) -> np.ndarray:
    """Probability of a torus (major 0.3, minor 0.1, axis z), 100 log-odds per unit distance."""
    ring = np.linalg.norm(p[:, :2], axis=1) - 0.3
    return 1.0 / (1.0 + np.exp(100.0 * (np.hypot(ring, p[:, 2]) - 0.1)))


def trained_onet(config: ONetConfig, steps: int, device: torch.device) -> Callable:
    """Train ONet briefly on a sphere (radius 0.35) and return its occupancy function."""
    torch.manual_seed(0)
    model = ONet(config).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)

    def sphere_inputs(batch: int) -> torch.Tensor:
        dirs = torch.randn(batch, config.data.n_inputs, 3, generator=gen)
        return (0.35 * dirs / dirs.norm(dim=-1, keepdim=True)).to(device)

    for _ in range(steps):
        points = (1.1 * (torch.rand(8, 512, 3, generator=gen) - 0.5)).to(device)
        batch = {
            "inputs": sphere_inputs(8),
            "points": points,
            "occ": (points.norm(dim=-1) < 0.35).float(),
        }
        opt.zero_grad()
        loss, stats = model.loss(batch)
        loss.backward()
        opt.step()
    print(f"ONet trained {steps} steps on a sphere: batch IoU {stats['iou']:.3f}")
    return model.predict_occupancy_fn(sphere_inputs(1))


def timed(fn: Callable) -> tuple[Callable, list[float]]:
    """Wrap fn to accumulate the seconds spent inside it."""
    spent = [0.0]

    def wrapper(p: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        out = fn(p)
        spent[0] += time.perf_counter() - start
        return out

    return wrapper, spent


def bench(name: str, fn: Callable, args: argparse.Namespace) -> None:
    rows = {}
    for method in ("mise", "dense"):
        wrapped, spent = timed(fn)
        start = time.perf_counter()
        mesh = extract_mesh(
            wrapped, method, args.resolution0, args.steps, args.threshold, batch=args.batch
        )
        rows[method] = (time.perf_counter() - start, spent[0], mesh.metadata["n_evaluated"], mesh)
    cell = 1.1 / (args.resolution0 * 2**args.steps)
    v_m, v_d = rows["mise"][3].vertices, rows["dense"][3].vertices
    gap = (
        max(cKDTree(v_d).query(v_m)[0].max(), cKDTree(v_m).query(v_d)[0].max()) / cell
        if len(v_m) and len(v_d)
        else float("nan")
    )
    for method, (sec, fn_sec, n_eval, mesh) in rows.items():
        print(
            f"{name:>6} {method:>5}: {sec:8.3f} s  (in fn {fn_sec:8.3f} s)  "
            f"{n_eval:>9} points  {len(mesh.faces):>7} faces"
        )
    (s_m, _, n_m, _), (s_d, _, n_d, _) = rows["mise"], rows["dense"]
    print(
        f"{name:>6} MISE/dense: seconds {s_m / s_d:.3f}, points {n_m / n_d:.3f}; "
        f"speed-up {s_d / s_m:.1f}x; max vertex gap {gap:.3g} fine cells"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution0", type=int, default=32)
    parser.add_argument("--steps", type=int, default=2, help="MISE upsampling steps")
    parser.add_argument("--threshold", type=float, default=0.2)
    parser.add_argument("--batch", type=int, default=100_000, help="points per fn call")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--train-steps", type=int, default=100)
    parser.add_argument(
        "--paper-onet",
        action="store_true",
        help="c_dim 512, encoder 512, decoder 256 (default: 128 / 128 / 128)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(
        ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    )
    effective = args.resolution0 * 2**args.steps
    print(
        f"effective resolution {effective}^3 cells ({effective + 1}^3 lattice points), "
        f"threshold {args.threshold}, device {device}, torch threads {args.threads}"
    )
    bench("torus", torus_occupancy, args)
    config = (
        ONetConfig()
        if args.paper_onet
        else ONetConfig(model=ONetModelConfig(c_dim=128, encoder_hidden=128, decoder_hidden=128))
    )
    config.extraction.eval_batch = args.batch
    m = config.model
    print(
        f"ONet c_dim {m.c_dim}, encoder hidden {m.encoder_hidden}, decoder hidden {m.decoder_hidden}"
    )
    bench("onet", trained_onet(config, args.train_steps, device), args)


if __name__ == "__main__":
    main()
