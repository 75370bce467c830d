"""Bench: ConvONet speed on the CPU against ONet in the same process.

Two tables, printed as markdown:

1. Inference per object, split by stage (encode, MISE evaluation, marching cubes), for the
   checkpoints given (default: the demo's ONet when it exists, the shipped ConvONet and the
   shipped learned SAP) on a dataset's test split. Published on a GPU: 327 ms per object for
   ConvONet, 0.06 s for learned SAP (whose "MISE eval" column is its DPSR solve at 128^3).
2. Training iterations per second per variant (plane64, triplane64, grid32, grid64 and the ONet
   of the paper and of the demo), one batch of real items from the dataset, the step the shared
   trainer takes (forward, loss, backward, Adam step), best of --repeats after a warm-up; the
   ratio column is against the demo's ONet measured in this run.
3. With ``--rooms DATASET``: sliding-window reconstruction of whole rooms by the room model
   (``--room-model``, default the shipped ``convonet-rooms``), seconds by stage and per square
   metre of floor (``params.json`` ``room.size_x * size_y``), and the windows each took.

    .venv/bin/python bench/bench_convonet.py [DATASET] [--checkpoint NAME=PATH ...] [--batch-size 16]
        [--rooms out/train-rooms [--room-split test] [--room-model convonet-rooms]] [--max-rooms N] [--window-keep 64] [--only-rooms]

DATASET defaults to out/demo/dataset (the README demo's). Pin threads as the demo does
(``OMP_NUM_THREADS=2``) for figures comparable to docs/BENCHMARKS.md.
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

from core.data import OccupancyDataset  # noqa: E402
from core.methods.convonet import VARIANTS, ConvONet, ConvONetConfig, ConvONetModelConfig  # noqa: E402
from core.methods.onet import ONet, ONetConfig, ONetModelConfig  # noqa: E402
from core.model_zoo import model_path  # noqa: E402
from core.trainer import load_trained  # noqa: E402
from datagen.dataset import Dataset  # noqa: E402
from datagen.provenance import versions  # noqa: E402

DEFAULT_DATASET = ROOT / "out" / "demo" / "dataset"
DEMO_ONET = ROOT / "out" / "demo" / "onet" / "model_best.pt"


def inference_table(checkpoints: dict[str, Path], dataset: Dataset, split: str) -> list[str]:
    rows = ["| model | objects | encode s | MISE eval s | marching cubes s | total s | points evaluated |",
            "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    base = None
    for name, path in checkpoints.items():
        trained = load_trained(path, "cpu")
        stages: dict[str, list[float]] = {"encode": [], "evaluate": [], "marching_cubes": []}
        totals, evaluated = [], []
        for iid in dataset.split(split):
            inst = dataset.instance(iid)
            rec = trained.spec.reconstruct(
                trained.model, inst, trained.config, trained.spec.options_cls(), trained.device
            )
            for k in stages:
                stages[k].append(rec.extras["seconds_by_stage"][k])
            totals.append(rec.extras["seconds"])
            # SAP-learned evaluates no query points: its "evaluate" stage is the DPSR solve.
            evaluated.append(rec.extras.get("n_evaluated", float("nan")))
        total = float(np.mean(totals))
        base = base or total
        rows.append(
            f"| {name} | {len(totals)} | "
            + " | ".join(f"{np.mean(v):.3f}" for v in stages.values())
            + f" | {total:.3f} ({total / base:.2f}x) | "
            + (f"{np.mean(evaluated):,.0f} |" if np.isfinite(evaluated).all() else "- (DPSR) |")
        )
    return rows


def room_table(
    dataset: Dataset,
    split: str,
    checkpoint: Path,
    max_rooms: int | None = None,
    window_keep: int | None = None,
) -> list[str]:
    """Sliding-window reconstruction time per room and per square metre of its floor."""
    from core.methods.convonet_scene_spec import SceneOptions

    trained = load_trained(checkpoint, "cpu")
    rows = ["| room | floor m^2 | windows | encode s | MISE eval s | marching cubes s | total s | s / m^2 |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    per_m2, totals = [], []
    for iid in dataset.split(split)[:max_rooms]:
        inst = dataset.instance(iid)
        room = inst.params()["room"]
        area = float(room["size_x"]) * float(room["size_y"])
        rec = trained.spec.reconstruct(
            trained.model, inst, trained.config, SceneOptions(window_keep=window_keep),
            trained.device,
        )  # fmt: skip
        st = rec.extras["seconds_by_stage"]
        total = rec.extras["seconds"]
        per_m2.append(total / area)
        totals.append(total)
        rows.append(
            f"| {iid} | {area:.1f} | {rec.extras['windows']} | {st['encode']:.2f} | "
            f"{st['evaluate']:.2f} | {st['marching_cubes']:.2f} | {total:.2f} | "
            f"{total / area:.3f} |"
        )
    rows.append(
        f"| **mean** ({len(totals)} rooms) | | | | | | {np.mean(totals):.2f} | "
        f"{np.mean(per_m2):.3f} |"
    )
    return rows


def _models() -> dict[str, torch.nn.Module]:
    models: dict[str, torch.nn.Module] = {}
    demo = ONetModelConfig(c_dim=128, encoder_hidden=128, decoder_hidden=128)
    models["onet (demo: c_dim 128, hidden 128)"] = ONet(ONetConfig(model=demo))
    models["onet (paper: c_dim 512)"] = ONet(ONetConfig())
    for name, settings in VARIANTS.items():
        models[f"convonet {name}"] = ConvONet(
            ConvONetConfig(model=ConvONetModelConfig(**settings))  # type: ignore[arg-type]
        )
    return models


def training_table(dataset: Dataset, batch_size: int, repeats: int, skip: set[str]) -> list[str]:
    items = OccupancyDataset(dataset, "train", n_points=2048, n_inputs=3000, check=False)
    batch_items = [items[(0, i % len(items))] for i in range(batch_size)]
    batch = {
        k: torch.as_tensor(np.stack([b[k] for b in batch_items]))
        for k in ("inputs", "points", "occ")
    }
    rows = [
        "| model | parameters | s per iteration | it/s | vs demo ONet |",
        "|---|---:|---:|---:|---:|",
    ]
    base = None
    for name, model in _models().items():
        if any(s in name for s in skip):
            continue
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        times = []
        for i in range(repeats + 1):
            t0 = time.perf_counter()
            loss, _ = model.loss(batch)  # type: ignore[operator]
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i:  # the first step warms up allocators and oneDNN kernels
                times.append(time.perf_counter() - t0)
        best = min(times)
        base = base or best
        n = sum(p.numel() for p in model.parameters())
        rows.append(f"| {name} | {n:,} | {best:.3f} | {1 / best:.2f} | {base / best:.2f}x |")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dataset", nargs="?", default=str(DEFAULT_DATASET))
    p.add_argument("--split", default="test")
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="a checkpoint to time (default: the shipped convonet-objects and the demo's ONet)",
    )
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--skip", action="append", default=[], help="skip training variants containing this"
    )
    p.add_argument("--rooms", default=None, help="a dataset of rooms to time sliding windows on")
    p.add_argument("--room-split", default="test")
    p.add_argument("--room-model", default="convonet-rooms", help="shipped name or checkpoint")
    p.add_argument("--max-rooms", type=int, default=None, help="time the first N rooms")
    p.add_argument("--window-keep", type=int, default=None, help="cells per window and axis")
    p.add_argument("--only-rooms", action="store_true", help="only the rooms table")
    p.add_argument("--only-inference", action="store_true", help="only the inference table")
    args = p.parse_args(argv)
    if args.rooms:
        ckpt = Path(args.room_model)
        if not ckpt.exists():
            ckpt = model_path(args.room_model)
        print(f"## Rooms by sliding windows ({args.rooms}, {args.room_split} split, {ckpt}, "
              f"window_keep {args.window_keep or 'of the model'})\n")  # fmt: skip
        print(
            "\n".join(
                room_table(
                    Dataset(args.rooms), args.room_split, ckpt, args.max_rooms, args.window_keep
                )
            )
            + "\n"
        )
        if args.only_rooms:
            return 0
    dataset = Dataset(args.dataset)
    checkpoints = dict(kv.split("=", 1) for kv in args.checkpoint)
    if not checkpoints:
        if DEMO_ONET.exists():
            checkpoints["onet (demo, 100 it)"] = str(DEMO_ONET)
        checkpoints["convonet-objects (shipped)"] = str(model_path("convonet-objects"))
        checkpoints["sap-objects (shipped)"] = str(model_path("sap-objects"))
    print(f"# bench_convonet: {dataset.root}, torch threads {torch.get_num_threads()}")
    print(f"versions: {versions()}\n")
    print(f"## Inference per object ({args.split} split, MISE 32^3 + 2 refinements, CPU)\n")
    print(
        "\n".join(
            inference_table({k: Path(v) for k, v in checkpoints.items()}, dataset, args.split)
        )
    )
    if args.only_inference:
        return 0
    print(f"\n## Training step, batch {args.batch_size}, 2,048 queries, 3,000 inputs (CPU)\n")
    print("\n".join(training_table(dataset, args.batch_size, args.repeats, set(args.skip))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
