"""Bench: ONet against ConvONet variants on one dataset, at the same iteration counts and at the
same CPU time (issue 10's fidelity table), with a curve PNG.

Each method trains once with the shared trainer (validation on the val split selects
model_best.pt, as `core eval` scores a run); at every mark of ``--iterations`` the best model so
far (``--score last``: the weights at the mark) reconstructs the test split and is scored: IoU, Chamfer-L1, normal consistency,
F-score@1% (canonical frame, as in the ONet/ConvONet evaluation). The "same CPU time" table takes,
for each budget of ``--seconds``, each method's last mark whose training time fits in it.
A method stops before a mark its training time so far projects past ``--max-seconds``, so a slow
variant costs no more than a fast one.

    .venv/bin/python -u bench/bench_fidelity.py DATASET --iterations 25 100 200 400 \\
        [--methods onet plane64 triplane64 grid32] [--seconds 300 600 1200] \\
        [--max-seconds 1200] [--per-class 3] [--threads 1] [--png out/fidelity.png]

Method names: ``onet`` (the demo's CPU-sized ONet: c_dim and hidden 128, lr 1e-3), the ConvONet
variants of ``core.methods.convonet.VARIANTS``, ``scene`` (``convonet-scene``, the room model:
a local 32^3 grid U-Net on crops of a 5 cm lattice, sliding windows over the whole room) and
``sap`` (``sap-learned`` with the 3-plane 64^2 encoder, DPSR at 128^3: issue 11's convergence
table against ``triplane64``). Every
method gets the same batch (``--batch-size``, default 16), lr (``--lr``, default 5e-4 for
ConvONet) and data.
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

from core.checkpoint import BEST, LAST  # noqa: E402
from core.cli import split_options  # noqa: E402
from core.evaluate import mesh_scores  # noqa: E402
from core.methods.convonet import VARIANTS, ConvONetConfig, ConvONetModelConfig  # noqa: E402
from core.methods.convonet_scene_spec import ConvONetSceneConfig  # noqa: E402
from core.methods.onet import ONetConfig, ONetModelConfig  # noqa: E402
from core.methods.sap_net import SAPNetConfig, SAPNetModelConfig  # noqa: E402
from core.model_zoo import model_path  # noqa: E402
from core.registry import config_fields, get_method, replace_paths  # noqa: E402
from core.trainer import TrainConfig, Trainer, load_trained  # noqa: E402
from datagen.dataset import Dataset  # noqa: E402
from datagen.provenance import versions  # noqa: E402

KEYS = ("iou", "chamfer_l1", "normal_consistency", "fscore@0.01")


def method_setup(
    name: str, lr: float | None, n_inputs: int | None = None
) -> tuple[str, object, float]:
    """(registered method, config, lr) of a bench method name; ``n_inputs`` noisy input points
    per shape when given (rooms: 10,000 as published), else each method's default."""
    if name == "onet":
        cpu = ONetModelConfig(c_dim=128, encoder_hidden=128, decoder_hidden=128)
        method, config, default_lr = "onet", ONetConfig(model=cpu), 1e-3
    elif name == "scene":
        method, config, default_lr = "convonet-scene", ConvONetSceneConfig(), 5e-4
    elif name == "sap":  # learned SAP with the shipped sap-objects' encoder: 3 planes of 64^2
        model = SAPNetModelConfig(features="triplane", plane_resolution=64)
        method, config, default_lr = "sap-learned", SAPNetConfig(model=model), 5e-4
    elif name in VARIANTS:
        model = ConvONetModelConfig(**VARIANTS[name])  # type: ignore[arg-type]
        method, config, default_lr = "convonet", ConvONetConfig(model=model), 5e-4
    else:
        raise SystemExit(f"unknown method {name!r}: onet, scene, sap or one of {sorted(VARIANTS)}")
    if n_inputs is not None:
        config = dataclasses.replace(
            config, data=dataclasses.replace(config.data, n_inputs=n_inputs)
        )
    return method, config, lr or default_lr


def score(
    best: Path, instances: list, n_samples: int, options: list[str] | None = None
) -> dict[str, float]:
    """Mean metrics of the checkpoint ``best`` on ``instances`` (over the non-empty meshes);
    ``options``: reconstruction options (``KEY=VALUE``, as ``core -o``), each given to the
    methods that have it."""
    trained = load_trained(best, "cpu")
    spec = get_method(trained.spec.name)
    known = config_fields(spec.options_cls)
    mine = [kv for kv in options or [] if kv.partition("=")[0].replace("-", "_") in known]
    opts = replace_paths(spec.options_cls(), split_options(mine, spec)[1])
    rows, empty = [], 0
    for inst in instances:
        rec = spec.reconstruct(trained.model, inst, trained.config, opts, trained.device)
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
    p.add_argument("--methods", nargs="*", default=["onet", "plane64", "triplane64", "grid32"])
    p.add_argument("--iterations", type=int, nargs="+", default=[200, 600])
    p.add_argument("--seconds", type=float, nargs="*", default=[])
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--max-instances", type=int, default=None)
    p.add_argument(
        "--per-class", type=int, default=None, help="score the first N test instances per class"
    )
    p.add_argument("--max-seconds", type=float, default=None, help="training time per method")
    p.add_argument("--threads", type=int, default=None, help="torch threads")
    p.add_argument("--n-inputs", type=int, default=None, help="noisy input points per shape")
    p.add_argument(
        "-o", "--option", action="append", default=[], metavar="KEY=VALUE",
        help="a reconstruction option for the methods that have it (e.g. window_keep=64)",
    )  # fmt: skip
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="also score a model trained elsewhere (a shipped model's name or a checkpoint), at "
        "the iteration and training time its checkpoint records",
    )
    p.add_argument(
        "--score",
        choices=("best", "last"),
        default="best",
        help="score the best model so far by validation (as `core eval` scores a run) or the "
        "weights at the mark (a convergence curve: the best-by-validation model may not move)",
    )
    p.add_argument("--n-samples", type=int, default=100_000)
    p.add_argument("--png", default=None, help="write the curves here")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    dataset = Dataset(args.dataset)
    instances = dataset.instances("test")
    if args.per_class:
        seen: dict[str, int] = {}
        keep = []
        for inst in instances:
            cls = inst.id.split("/")[0]
            if seen.get(cls, 0) < args.per_class:
                keep.append(inst)
                seen[cls] = seen.get(cls, 0) + 1
        instances = keep
    instances = instances[: args.max_instances]
    marks = sorted(args.iterations)
    options = args.option
    results: dict[str, list[dict]] = {}
    for name in args.methods:
        method, config, lr = method_setup(name, args.lr, args.n_inputs)
        with tempfile.TemporaryDirectory(prefix=f"bench-fid-{name}-") as out:
            train = TrainConfig(
                iterations=marks[0], out=out, seed=args.seed, device="cpu",
                validate_every=min(100, marks[0]), checkpoint_every=10**9, log_every=50,
                val_points=20_000, progress_bar=False, lr=lr, batch_size=args.batch_size,
            )  # fmt: skip
            trainer = Trainer(method, dataset, train, config)
            rows = []
            for mark in marks:
                if rows and args.max_seconds is not None:
                    projected = rows[-1]["seconds"] * mark / rows[-1]["iterations"]
                    if projected > args.max_seconds:
                        print(f"{name}: stops at {rows[-1]['iterations']} iterations ({mark} "
                              f"would take ~{projected:.0f} s)", file=sys.stderr, flush=True)  # fmt: skip
                        break
                trainer.train_config = dataclasses.replace(trainer.train_config, iterations=mark)
                trainer.fit()
                t0 = time.perf_counter()
                rows.append(
                    {"iterations": mark, "seconds": trainer.elapsed,
                     **score(Path(out) / (BEST if args.score == "best" else LAST), instances,
                             args.n_samples, options),
                     "eval_seconds": time.perf_counter() - t0}
                )  # fmt: skip
                print(f"{name} @ {mark}: {rows[-1]}", file=sys.stderr, flush=True)
            results[name] = rows
    for spec in args.checkpoint:
        name, _, where = spec.partition("=")
        path = Path(where) if Path(where).exists() else model_path(where)
        doc = torch.load(path, weights_only=True, map_location="cpu")
        t0 = time.perf_counter()
        row = {"iterations": int(doc["iteration"]), "seconds": float(doc["elapsed"]),
               **score(path, instances, args.n_samples, options), "eval_seconds": 0.0}  # fmt: skip
        row["eval_seconds"] = time.perf_counter() - t0
        print(f"{name} ({path}) @ {row['iterations']}: {row}", file=sys.stderr, flush=True)
        results[name] = [row]
    print(f"## Fidelity on `{args.dataset}` ({len(instances)} test instances)\n")
    print("command: " + " ".join([Path(sys.executable).name, *sys.argv]) + "\n")
    print(
        f"batch {args.batch_size}, torch threads {torch.get_num_threads()}, scored: "
        f"{'the best model so far by validation' if args.score == 'best' else 'the weights at each mark'}"
        f"; versions {versions()}\n"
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
