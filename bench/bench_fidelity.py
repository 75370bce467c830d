"""Bench: ONet against ConvONet variants on one dataset, at the same iteration counts and at the
same CPU time (issue 10's fidelity table), with a curve PNG.

Each method trains once with the shared trainer (validation on the val split selects
model_best.pt, as `core eval` scores a run); at every mark of ``--iterations`` the best model so
far reconstructs the test split (MISE) and is scored: IoU, Chamfer-L1, normal consistency,
F-score@1% (canonical frame, as in the ONet/ConvONet evaluation). The "same CPU time" table takes,
for each budget of ``--seconds``, each method's last mark whose training time fits in it.

    .venv/bin/python bench/bench_fidelity.py DATASET --iterations 200 600 1200 \\
        [--methods onet plane64 triplane64 grid32] [--seconds 600 1800] [--png out/fidelity.png]

Method names: ``onet`` (the demo's CPU-sized ONet: c_dim and hidden 128, lr 1e-3) and the
ConvONet variants of ``core.methods.convonet.VARIANTS``. Every method gets the same batch
(``--batch-size``, default 16), lr (``--lr``, default 5e-4 for ConvONet) and data.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.checkpoint import BEST  # noqa: E402
from core.evaluate import mesh_scores  # noqa: E402
from core.methods.convonet import VARIANTS, ConvONetConfig, ConvONetModelConfig  # noqa: E402
from core.methods.occupancy_spec import OccupancyOptions  # noqa: E402
from core.methods.onet import ONetConfig, ONetModelConfig  # noqa: E402
from core.registry import get_method  # noqa: E402
from core.trainer import TrainConfig, Trainer, load_trained  # noqa: E402
from datagen.dataset import Dataset  # noqa: E402
from datagen.provenance import versions  # noqa: E402

KEYS = ("iou", "chamfer_l1", "normal_consistency", "fscore@0.01")


def method_setup(name: str, lr: float | None) -> tuple[str, object, float]:
    """(registered method, config, lr) of a bench method name."""
    if name == "onet":
        cpu = ONetModelConfig(c_dim=128, encoder_hidden=128, decoder_hidden=128)
        return "onet", ONetConfig(model=cpu), lr or 1e-3
    if name not in VARIANTS:
        raise SystemExit(f"unknown method {name!r}: onet or one of {sorted(VARIANTS)}")
    model = ConvONetModelConfig(**VARIANTS[name])  # type: ignore[arg-type]
    return "convonet", ConvONetConfig(model=model), lr or 5e-4


def score(out: Path, instances: list, n_samples: int) -> dict[str, float]:
    trained = load_trained(out / BEST, "cpu")
    spec = get_method(trained.spec.name)
    rows, empty = [], 0
    for inst in instances:
        rec = spec.reconstruct(
            trained.model, inst, trained.config, OccupancyOptions(), trained.device
        )
        if len(rec.mesh.faces) == 0:
            empty += 1
            continue
        rows.append(mesh_scores(rec.mesh, inst, n_samples=n_samples))
    out_scores = {k: float(np.mean([r[k] for r in rows])) if rows else float("nan") for k in KEYS}
    return {**out_scores, "n_empty": empty}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dataset")
    p.add_argument("--methods", nargs="+", default=["onet", "plane64", "triplane64", "grid32"])
    p.add_argument("--iterations", type=int, nargs="+", default=[200, 600])
    p.add_argument("--seconds", type=float, nargs="*", default=[])
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--max-instances", type=int, default=None)
    p.add_argument("--n-samples", type=int, default=100_000)
    p.add_argument("--png", default=None, help="write the curves here")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    dataset = Dataset(args.dataset)
    instances = dataset.instances("test")[: args.max_instances]
    marks = sorted(args.iterations)
    results: dict[str, list[dict]] = {}
    for name in args.methods:
        method, config, lr = method_setup(name, args.lr)
        with tempfile.TemporaryDirectory(prefix=f"bench-fid-{name}-") as out:
            train = TrainConfig(
                iterations=marks[0], out=out, seed=args.seed, device="cpu",
                validate_every=min(100, marks[0]), checkpoint_every=10**9, log_every=50,
                val_points=20_000, progress_bar=False, lr=lr, batch_size=args.batch_size,
            )  # fmt: skip
            trainer = Trainer(method, dataset, train, config)
            rows = []
            for mark in marks:
                trainer.train_config = dataclasses.replace(trainer.train_config, iterations=mark)
                trainer.fit()
                t0 = time.perf_counter()
                rows.append(
                    {"iterations": mark, "seconds": trainer.elapsed,
                     **score(Path(out), instances, args.n_samples),
                     "eval_seconds": time.perf_counter() - t0}
                )  # fmt: skip
                print(f"{name} @ {mark}: {rows[-1]}", file=sys.stderr, flush=True)
            results[name] = rows
    print(f"## Fidelity on `{args.dataset}` ({len(instances)} test instances)\n")
    print(
        f"batch {args.batch_size}, torch threads {torch.get_num_threads()}; versions {versions()}\n"
    )
    print("### Same iterations\n")
    print("| method | iterations | train s | IoU | Chamfer-L1 | NC | F@1% | empty |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, rows in results.items():
        for r in rows:
            print(
                f"| {name} | {r['iterations']} | {r['seconds']:.0f} | "
                + " | ".join(f"{r[k]:.4f}" for k in KEYS)
                + f" | {r['n_empty']} |"
            )
    if args.seconds:
        print("\n### Same CPU time (each method's last mark within the budget)\n")
        print("| budget s | method | iterations | IoU | Chamfer-L1 | NC | F@1% |")
        print("|---:|---|---:|---:|---:|---:|---:|")
        for budget in args.seconds:
            for name, rows in results.items():
                fit = [r for r in rows if r["seconds"] <= budget]
                if fit:
                    r = fit[-1]
                    print(
                        f"| {budget:.0f} | {name} | {r['iterations']} | "
                        + " | ".join(f"{r[k]:.4f}" for k in KEYS)
                        + " |"
                    )
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for name, rows in results.items():
            axes[0].plot(
                [r["iterations"] for r in rows], [r["iou"] for r in rows], "o-", label=name
            )
            axes[1].plot([r["seconds"] for r in rows], [r["iou"] for r in rows], "o-", label=name)
        axes[0].set_xlabel("iterations")
        axes[1].set_xlabel("training seconds (CPU)")
        for ax in axes:
            ax.set_ylabel("test IoU")
            ax.grid(alpha=0.3)
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(args.png, dpi=120)
        print(f"\ncurves: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
