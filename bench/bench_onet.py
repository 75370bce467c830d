"""Bench: the ONet baseline on a dataset, within fixed training-time budgets.

One training run (the shared trainer, ONet from ``core.methods.onet``); when its training time
reaches each budget, every test instance (or the first --max-instances) is reconstructed with the best model so far
(model_best.pt, as `core eval` scores a run) and
scored: IoU, Chamfer-L1, normal consistency, F-score@1% (canonical frame, as in the ONet/ConvONet
evaluation). At the last budget, each object is also extracted by MISE and by a dense grid at the
same effective resolution in the same process, and the seconds per object and points evaluated
are reported. Prints markdown tables.

    .venv/bin/python bench/bench_onet.py [DATASET] [--budgets 60 180] [--set model.c_dim=128 ...] [--lr 1e-3]

DATASET defaults to out/demo/dataset (the README's demo dataset). ``--set PATH=VALUE`` changes an
ONetConfig field (model.c_dim, data.n_points, ...; the defaults are the paper's pointcloud configuration, which trains slowly on a
CPU). Training time includes validation and checkpointing, as in a real run.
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
from core.cli import parse_value  # noqa: E402
from core.evaluate import mesh_scores  # noqa: E402
from core.methods.onet import ONetConfig  # noqa: E402
from core.methods.onet_spec import ONetOptions  # noqa: E402
from core.registry import config_fields, get_method, replace_paths  # noqa: E402
from core.trainer import TrainConfig, Trainer, load_trained  # noqa: E402
from datagen.dataset import Dataset  # noqa: E402
from datagen.provenance import versions  # noqa: E402

DEFAULT_DATASET = ROOT / "out" / "demo" / "dataset"


def evaluate(model, config, device, instances: list, n_samples: int, extraction: str) -> dict:
    spec = get_method("onet")
    rows = []
    for inst in instances:
        rec = spec.reconstruct(model, inst, config, ONetOptions(extraction=extraction), device)
        m = mesh_scores(rec.mesh, inst, n_samples=n_samples)
        rows.append(
            {**m, "seconds": rec.extras["seconds"], "n_evaluated": rec.extras["n_evaluated"]}
        )
    keys = ("iou", "chamfer_l1", "normal_consistency", "fscore@0.01", "seconds", "n_evaluated")
    return {k: float(np.nanmean([r[k] for r in rows])) for k in keys}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dataset", nargs="?", default=str(DEFAULT_DATASET))
    p.add_argument(
        "--budgets",
        type=float,
        nargs="+",
        default=[30.0, 90.0],
        help="training-time budgets in seconds (default 30 90)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="ONetConfig field by path, e.g. model.c_dim=128 (repeatable)",
    )
    p.add_argument("--lr", type=float, default=None, help="trainer lr (default: ONet's 1e-4)")
    p.add_argument(
        "--batch-size", type=int, default=None, help="trainer batch (default: ONet's 64)"
    )
    p.add_argument(
        "--max-instances", type=int, default=None, help="score the first N test instances"
    )
    p.add_argument("--n-samples", type=int, default=100_000, help="mesh samples for the metrics")
    p.add_argument("--val-points", type=int, default=20_000)
    p.add_argument("--validate-every", type=int, default=200)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if not Path(args.dataset).is_dir():
        print(
            f"error: {args.dataset}: no dataset (render one: python -m datagen render {args.dataset})",
            file=sys.stderr,
        )
        return 1
    if args.threads:
        torch.set_num_threads(args.threads)
    fields = config_fields(ONetConfig)
    overrides = {}
    for pair in args.set:
        key, _, value = pair.partition("=")
        if key not in fields:
            p.error(f"--set {key}: ONetConfig has {', '.join(fields)}")
        overrides[key] = parse_value(fields[key].tp, value, key)
    config = replace_paths(ONetConfig(), overrides)
    dataset = Dataset(args.dataset)
    instances = dataset.instances("test")[: args.max_instances]
    with tempfile.TemporaryDirectory(prefix="bench-onet-") as out:
        train = TrainConfig(
            iterations=10**9,
            out=out,
            seed=args.seed,
            device=args.device,
            validate_every=args.validate_every,
            checkpoint_every=10**9,
            log_every=50,
            val_points=args.val_points,
            progress_bar=False,
            lr=args.lr,
            batch_size=args.batch_size,
        )
        trainer = Trainer("onet", dataset, train, config)
        n_params = sum(p.numel() for p in trainer.model.parameters())
        rows = []
        for budget in sorted(args.budgets):
            trainer.train_config = dataclasses.replace(trainer.train_config, max_seconds=budget)
            trainer.fit()
            t_eval = time.perf_counter()
            # Scored as `core eval` scores a run: the model selected on validation (model_best.pt).
            best = (
                load_trained(Path(out) / BEST, args.device) if (Path(out) / BEST).exists() else None
            )
            model = best.model if best else trainer.model
            scores = evaluate(model, config, trainer.device, instances, args.n_samples, "mise")
            rows.append(
                {
                    "budget": budget,
                    "iterations": trainer.iteration,
                    "elapsed": trainer.elapsed,
                    "best_val_iou": trainer.best["value"],
                    **scores,
                    "eval_seconds": time.perf_counter() - t_eval,
                }
            )
        dense = evaluate(model, config, trainer.device, instances, args.n_samples, "dense")

    print(
        f"## ONet on `{args.dataset}` ({len(dataset.split('train'))} train / "
        f"{len(instances)} scored test instances)\n"
    )
    print(
        f"device {trainer.device}, torch threads {torch.get_num_threads()}, {n_params:,} parameters, "
        f"batch {trainer.train_config.batch_size}, lr {trainer.train_config.lr}, "
        f"config overrides {overrides or 'none (paper pointcloud config)'}; "
        f"versions {versions()}\n"
    )
    print("| budget (s) | iterations | it/s | best val IoU | IoU | Chamfer-L1 | NC | F@1% |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        best = "n/a" if r["best_val_iou"] is None else f"{r['best_val_iou']:.3f}"
        print(
            f"| {r['budget']:.0f} | {r['iterations']} | {r['iterations'] / r['elapsed']:.2f} | "
            f"{best} | {r['iou']:.3f} | {r['chamfer_l1']:.4f} | {r['normal_consistency']:.3f} | "
            f"{r['fscore@0.01']:.3f} |"
        )
    last = rows[-1]
    ex = config.extraction
    res = ex.resolution0 * 2**ex.upsampling_steps
    print(
        f"\n### Extraction at {res}^3 effective ({ex.resolution0}^3 + "
        f"{ex.upsampling_steps} refinements), same model (model_best.pt), same run\n"
    )
    print("| extraction | s / object | points evaluated | IoU | Chamfer-L1 |")
    print("|---|---:|---:|---:|---:|")
    for name, r in (("MISE", last), ("dense", dense)):
        print(
            f"| {name} | {r['seconds']:.2f} | {r['n_evaluated']:,.0f} | {r['iou']:.3f} | "
            f"{r['chamfer_l1']:.4f} |"
        )
    print(
        f"\nMISE / dense: {last['seconds'] / dense['seconds']:.2f}x the time, "
        f"{last['n_evaluated'] / dense['n_evaluated']:.3f}x the points."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
