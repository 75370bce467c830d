"""Train, evaluate and ship the project's trained models (``models/<name>/``), with model cards.

    .venv/bin/python scripts/ship_model.py run convonet-objects    # render, train, evaluate, ship
    .venv/bin/python scripts/ship_model.py card convonet-objects   # evaluate and ship a finished run

Every step is the project's own command (``python -m datagen render``, ``python -m core train``,
``python -m core eval``), run as a subprocess exactly as the card records it, so anyone can rerun
it from the card. ``run`` resumes: the render keeps finished instances and training continues
from its checkpoint. Same seed, same result: the same thread count and AVX2 pins as the demo.

A card (``card.json`` and ``README.md``) records: the commands, the training data (seed, classes,
split sizes, the sha256 of the files training read), iterations, training wall time, the machine,
and the evaluation table on held-out instances (the training dataset's test split, whose seeds
training never saw, and the README demo's test split).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from core.model_zoo import CARD_FILE, CARD_KIND, MODEL_FILE, MODELS_DIR  # noqa: E402

PY = ".venv/bin/python"
#: The demo's environment pins (scripts/demo.sh): two threads, AVX2 kernels whatever the CPU.
PINS = {
    "OMP_NUM_THREADS": "2",
    "MKL_NUM_THREADS": "2",
    "ATEN_CPU_CAPABILITY": "avx2",
    "MKL_CBWR": "AVX2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
}
#: The README demo's dataset command (scripts/demo.sh step 1): its test split is held out.
DEMO_RENDER = [
    "-m", "datagen", "render", "out/demo/dataset", "--classes", "chair,table,mug,lamp",
    "--instances", "6", "--views", "16", "--seed", "0",
]  # fmt: skip

#: The object models' training data: 200 seed-1 instances (instance seeds derive from (root
#: seed, class, index), so none is one of the demo's seed-0 instances), one 64 px view each (training reads only points.npz, half of them near the
#: surface for thin lamp poles, and pointcloud.npz).
TRAIN_OBJECTS_RENDER = [
    "-m", "datagen", "render", "out/train-objects", "--classes", "chair,table,mug,lamp",
    "--instances", "50", "--views", "1", "--resolution", "64", "--samples", "4",
    "--seed", "1", "--near-surface", "0.5", "--workers", "2", "--no-progress",
]  # fmt: skip

#: The room model's training data: 60 seed-1 rooms (floor, 2-3 walls, 3-8 furniture objects; 42
#: train / 6 val / 12 test), one 32 px view each (training reads points.npz, half of it near the
#: surface, and pointcloud.npz).
TRAIN_ROOMS_RENDER = [
    "-m", "datagen", "render", "out/train-rooms", "--instances", "0", "--rooms", "60",
    "--views", "1", "--resolution", "32", "--samples", "4", "--seed", "1",
    "--near-surface", "0.5", "--workers", "2", "--no-progress",
]  # fmt: skip

#: The SRN class model's data: 30 seed-4 plain-material mugs (21 train / 3 val / 6 test), 16 views
#: each at 64 px, the resolution it trains at (SRN reads cameras.json and the RGB images).
TRAIN_SRN_MUGS_RENDER = [
    "-m", "datagen", "render", "out/train-srn-mugs", "--classes", "mug", "--instances", "30",
    "--views", "16", "--resolution", "64", "--texture", "none", "--seed", "4",
    "--points", "20000", "--surface-points", "20000", "--workers", "1", "--no-progress",
]  # fmt: skip

MODELS: dict[str, dict[str, Any]] = {
    "convonet-objects": {
        "summary": "3-plane 64^2 ConvONet for chairs, tables, mugs and lamps from 3,000 noisy points",
        "data": "out/train-objects",
        "run": "out/models/convonet-objects",
        "render": TRAIN_OBJECTS_RENDER,
        "train": [
            "-m", "core", "train", "convonet", "--dataset", "out/train-objects",
            "--out", "out/models/convonet-objects", "--iterations", "800",
            "--validate-every", "100", "--checkpoint-every", "50", "--threads", "2",
            "--batch-size", "16", "--lr", "5e-4", "--val-points", "20000", "--seed", "0",
            "--model.features", "triplane", "--model.plane-resolution", "64",
            "--no-progress-bar",
        ],
    },
    "sap-objects": {
        "summary": "learned Shape As Points (3-plane 64^2 encoder, DPSR at 128^3) for chairs, "
        "tables, mugs and lamps from 3,000 noisy points",
        "data": "out/train-objects",
        "run": "out/models/sap-objects",
        # The same 200 seed-1 instances as convonet-objects, so the two models are compared on
        # the same data and held-out seeds.
        "render": TRAIN_OBJECTS_RENDER,
        # CPU-sized: batch 8 (published 32) and the 3-plane encoder (published: the 32^3 grid,
        # whose 3D U-Net is 4x slower per step here); DPSR at 128^3 with sigma 2 as published.
        "train": [
            "-m", "core", "train", "sap-learned", "--dataset", "out/train-objects",
            "--out", "out/models/sap-objects", "--iterations", "150",
            "--validate-every", "50", "--checkpoint-every", "25", "--threads", "2",
            "--batch-size", "8", "--lr", "5e-4", "--val-points", "20000", "--seed", "0",
            "--model.features", "triplane", "--model.plane-resolution", "64",
            "--no-progress-bar",
        ],
        # Ground-truth indicator grids (DPSR of each shape's 100,000 surface samples) are kept here.
        "environment": {"NS_CACHE_DIR": "out/cache"},
        "note": "Far from converged: 150 CPU iterations, validation IoU still rising (0.282, "
        "0.292, 0.305 at 50, 100, 150). Its predicted points stay on the input, so Chamfer-L1 is "
        "at ConvONet's level, but its normals are not learned yet (NC 0.67), so inside and "
        "outside are often confused (IoU 0.32 against ConvONet's 0.66 after 800 iterations). "
        "Training shared the two cores with other jobs, so the wall time is about twice a quiet "
        "run's. Retrain with the same command and a larger --iterations (on a GPU) for a useful "
        "model.",
    },
    "convonet-rooms": {
        "summary": "ConvONet for whole rooms: a local 32^3 grid U-Net trained on crops of a 5 cm "
        "lattice (1.6 m), applied by sliding windows over the room, from 10,000 noisy points",
        "data": "out/train-rooms",
        "run": "out/models/convonet-rooms",
        "render": TRAIN_ROOMS_RENDER,
        # CPU-sized: batch 8 (published 32), one thread so that a second job can share the two
        # cores; the crop model's defaults otherwise (convonet_scene_spec).
        "train": [
            "-m", "core", "train", "convonet-scene", "--dataset", "out/train-rooms",
            "--out", "out/models/convonet-rooms", "--iterations", "250",
            "--validate-every", "50", "--checkpoint-every", "25", "--threads", "1",
            "--batch-size", "8", "--lr", "5e-4", "--val-points", "20000", "--seed", "0",
            "--no-progress-bar",
        ],
        "threads": 1,
        # Objects are not rooms: the demo's object split is no evaluation set for this model.
        "eval_sets": ("heldout",),
        # Windows contributing 64 cells per axis (128^3 with the U-Net's reach): the same field as
        # the default 32, about 3.4x faster (convonet_scene_spec.SceneOptions).
        "eval_options": ["-o", "window_keep=64"],
        "note": "Not converged: 250 CPU iterations, validation IoU still rising (0.473, 0.552, "
        "0.586, 0.591, 0.621 at 50 to 250; crop IoU, the volumetric IoU of one fixed crop per "
        "validation room). Trained on one thread while another job used the other core, about "
        "19 s per iteration. Retrain with the same command and a larger --iterations (or batch "
        "32 as published, on a GPU) for a better model.",
    },
    "srn-mugs": {
        "summary": "SRN class model (hypernetwork over auto-decoded latents, LSTM ray marcher) "
        "for plain-material mugs at 64 px, for few-shot novel views of unseen mugs",
        "data": "out/train-srn-mugs",
        "run": "out/models/srn-mugs",
        "render": TRAIN_SRN_MUGS_RENDER,
        # CPU-sized: phi, hypernetwork and generator 64 wide and latents of 64 (published 256),
        # lr 5e-4 (published 5e-5 for days on a GPU), and the marcher starting 1.0 canonical
        # units from the camera (published 0.05), nearer datagen's surfaces (cameras 1.7-2.0
        # units from the centre; about the same as 0.05 in single-scene tests).
        "train": [
            "-m", "core", "train", "srn", "--dataset", "out/train-srn-mugs",
            "--out", "out/models/srn-mugs", "--iterations", "6000",
            "--validate-every", "500", "--checkpoint-every", "250", "--threads", "1",
            "--batch-size", "4", "--lr", "5e-4", "--val-points", "20000", "--seed", "0",
            "--val-instances", "6", "--model.latent-dim", "64", "--model.phi-hidden", "64",
            "--model.hyper-hidden", "64", "--model.generator-hidden", "64",
            "--model.init-depth", "1.0", "--data.resolution", "64", "--no-progress-bar",
        ],
        "threads": 1,
        "note": "Not converged: validation PSNR (held-out views of training instances) still "
        "rising at 6,000 iterations (24.4, 21.9, 25.0, 23.3, 25.2, 25.5 dB from 3,500 on). "
        "Trained on one thread while other jobs used the other core (2.1 it/s); the run was "
        "stopped once at iteration 4,000 and resumed from its checkpoint (resume is exact: "
        "iteration 4,020's loss matched the first attempt's to every digit). Its rays start "
        "1.0 canonical units off the camera, so it suits datagen's camera rigs (cameras "
        "1.7-2.0 units from the object).",
        "eval_sets": ("heldout",),
        "eval_options": ["-o", "shots=2"],
        "extra_evals": {"heldout-1shot": ["-o", "shots=1"]},
    },
}  # fmt: skip


def _pins(name: str | None) -> dict[str, str]:
    """The environment pins of model ``name``'s commands (its thread count if it sets one)."""
    threads = MODELS.get(name or "", {}).get("threads")
    if threads is None:
        return dict(PINS)
    return {**PINS, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def _run(argv: list[str], extra_env: dict[str, str] | None = None, name: str | None = None) -> None:
    print("+", PY, " ".join(argv), flush=True)
    env = {**os.environ, **_pins(name), **(extra_env or {})}
    subprocess.run([PY, *argv], cwd=ROOT, env=env, check=True)


def machine(name: str | None = None) -> dict[str, Any]:
    """What the card says about where training ran."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "gpu": None,
        "threads": int(_pins(name)["OMP_NUM_THREADS"]),
        "platform": platform.platform(),
    }


def _evaluate(
    name: str, checkpoint: Path, dataset: str, out: Path, env=None, options: list[str] | None = None
) -> dict[str, Any]:
    if out.exists():
        shutil.rmtree(out)  # our own evaluation folder under the run (core eval refuses others)
    threads = _pins(name)["OMP_NUM_THREADS"]
    options = MODELS[name].get("eval_options", []) if options is None else options
    _run(["-m", "core", "eval", "--checkpoint", str(checkpoint), "--dataset", dataset,
          "--split", "test", "--out", str(out), "--threads", threads, *options],
         env, name)  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text())
    return {
        "dataset": dataset,
        "split": "test",
        "command": f"{PY} -m core eval --model {name} --dataset {dataset} --split test --out OUT"
        + "".join(f" {o}" for o in options),
        "n_instances": len(metrics["instances"]),
        "n_empty": metrics["n_empty"],
        "mean": metrics["mean"],
        "mean_penalised": metrics["mean_penalised"],
        "per_class": metrics["per_class"],
        "instances": {k: v for k, v in metrics["instances"].items()},
    }


def card(name: str) -> dict[str, Any]:
    """Evaluate the finished run of model ``name`` and write models/<name>/ (model, card)."""
    import torch

    from core.model_zoo import training_data_sha256, training_files
    from core.registry import get_method
    from datagen.dataset import Dataset

    m = MODELS[name]
    run = ROOT / m["run"]
    best = run / "model_best.pt"
    doc = torch.load(best, weights_only=True, map_location="cpu")
    sets = m.get("eval_sets", ("heldout", "demo"))
    if "demo" in sets and not (ROOT / "out/demo/dataset/manifest.json").exists():
        _run(DEMO_RENDER)
    dataset = Dataset(ROOT / m["data"])
    spec = get_method(doc["method"])
    metric = spec.val_metric
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    val = [(r["iteration"], r[f"val_{metric}"]) for r in log if f"val_{metric}" in r]
    evaluation = {
        key: _evaluate(name, best, data, run / f"eval-{key}", m.get("environment"))
        for key, data in (("heldout", m["data"]), ("demo", "out/demo/dataset"))
        if key in sets
    }
    # More evaluations of the held-out split with other options (SRN: 1-shot beside 2-shot).
    for key, options in m.get("extra_evals", {}).items():
        evaluation[key] = _evaluate(
            name, best, m["data"], run / f"eval-{key}", m.get("environment"), options
        )
    # What training read: the occupancy methods their samples of the train and val instances;
    # an image method the cameras and images of its training instances (it never reads val).
    images = "views" in spec.train_inputs
    data_splits = ("train",) if images else ("train", "val")
    files = training_files(spec.train_inputs)
    last = torch.load(run / "checkpoint.pt", weights_only=True, map_location="cpu")
    doc_card = {
        "kind": CARD_KIND,
        "name": name,
        "method": doc["method"],
        "summary": m["summary"],
        "note": m.get("note"),
        "commands": {
            "render": [PY, *m["render"]],
            "train": [PY, *m["train"]],
            "ship": [PY, "scripts/ship_model.py", "run", name],
            "environment": {**_pins(name), **m.get("environment", {})},
        },
        "training_data": {
            "dataset": m["data"],
            "seed": dataset.seed,
            "classes": dataset.manifest["classes"],
            "splits": {s: len(dataset.split(s)) for s in ("train", "val", "test")},
            "sha256": training_data_sha256(dataset, data_splits, files),
            "sha256_covers": f"{' and '.join(files)} of the {' and '.join(data_splits)} "
            "instances (core.model_zoo.training_data_sha256)",
        },
        "iterations": int(last["iteration"]),
        "best_iteration": int(doc["iteration"]),
        "val_metric": metric,
        "best_val": doc["best"]["value"],
        "val_curve": val,
        "wall_time_s": round(float(last["elapsed"]), 1),
        "machine": machine(name),
        "method_config": doc["method_config"],
        "train_config": doc["train_config"],
        "versions": doc["versions"],
        "evaluation": evaluation,
        "size_bytes": best.stat().st_size,
    }
    out = MODELS_DIR / name
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(best, out / MODEL_FILE)
    if (run / "training_curve.png").exists():
        shutil.copyfile(run / "training_curve.png", out / "training_curve.png")
    (out / CARD_FILE).write_text(json.dumps(doc_card, indent=1, sort_keys=True) + "\n")
    (out / "README.md").write_text(card_markdown(doc_card))
    print(f"shipped {out}: {doc_card['size_bytes'] / 1e6:.1f} MB")
    return doc_card


MESH_COLUMNS = [("iou", "IoU"), ("chamfer_l1", "Chamfer-L1"), ("normal_consistency", "NC"),
                ("fscore@0.01", "F@1%")]  # fmt: skip
#: An image method's table: its PSNR/SSIM, the paper's two baselines on the same views, and the
#: metrics of the mesh made from its rendered depth.
IMAGE_COLUMNS = [("psnr", "PSNR dB"), ("ssim", "SSIM"), ("psnr_mean_colour", "mean-colour PSNR"),
                 ("psnr_nearest_view", "nearest-view PSNR"), ("ssim_nearest_view",
                 "nearest-view SSIM"), ("iou", "mesh IoU"), ("chamfer_l1", "mesh Chamfer-L1")]  # fmt: skip
METRIC_NAMES = {"iou": "IoU", "psnr": "PSNR (dB)"}


def _images(c: dict[str, Any]) -> bool:
    return c.get("val_metric") == "psnr"


def _table(ev: dict[str, Any], cols: list[tuple[str, str]] = MESH_COLUMNS) -> list[str]:
    lines = ["| | " + " | ".join(c[1] for c in cols) + " |", "|---|" + "---:|" * len(cols)]
    for cls, row in sorted(ev["per_class"].items()):
        lines.append(f"| {cls} | " + " | ".join(f"{row[c[0]]:.4f}" for c in cols) + " |")
    lines.append(
        f"| **mean** ({ev['n_instances']}, {ev['n_empty']} empty) | "
        + " | ".join(f"{ev['mean'][c[0]]:.4f}" for c in cols)
        + " |"
    )
    return lines


def _extraction(c: dict[str, Any]) -> str:
    """How the card's meshes were extracted, from the method config."""
    mc = c["method_config"]
    if "extraction" in mc:  # the occupancy methods
        return f"threshold {mc['extraction']['threshold']}, MISE 32^3 with 2 refinements"
    model = mc.get("model", {})
    return (
        f"the zero level of DPSR at {model.get('psr_resolution', '?')}^3 "
        f"(sigma {model.get('psr_sigma', '?')}) by marching cubes"
    )


def _inputs(c: dict[str, Any]) -> str:
    """The number of input points the card's evaluation gave the model, as text."""
    return f"{c['method_config'].get('data', {}).get('n_inputs', 3000):,}"


def card_markdown(c: dict[str, Any]) -> str:
    d = c["training_data"]
    mc = c["machine"]
    env = " ".join(f"{k}={v}" for k, v in c["commands"]["environment"].items())
    lines = [
        f"# Model card: {c['name']}",
        "",
        f"{c['summary']} (method `{c['method']}`). Use it with "
        f"`python -m core reconstruct --model {c['name']} --dataset DS --split test --out OUT`.",
        "",
        "## How it was made",
        "",
        "From the project root, with these environment pins: `" + env + "`",
        "",
        "```bash",
        " ".join(c["commands"]["render"]),
        " ".join(c["commands"]["train"]),
        "```",
        "",
        f"(`{' '.join(c['commands']['ship'])}` runs both, resuming, then evaluates and writes "
        "this folder.)",
        "",
        f"- Training data: `{d['dataset']}`, dataset seed {d['seed']}, classes "
        f"{', '.join(d['classes'])}; {d['splits']['train']} train / {d['splits']['val']} val / "
        f"{d['splits']['test']} test instances; sha256 `{d['sha256']}` ({d['sha256_covers']}).",
        f"- {c['iterations']} iterations (batch {c['train_config']['batch_size']}, "
        f"{c['train_config']['optimizer']} lr {c['train_config']['lr']}); the shipped weights "
        f"are iteration {c['best_iteration']}'s, the best validation "
        f"{METRIC_NAMES[c.get('val_metric', 'iou')]} "
        f"({c.get('best_val', c.get('best_val_iou')):.4f}).",
        f"- Training wall time {c['wall_time_s'] / 60:.1f} min on {mc['cpu']} "
        f"({mc['threads']} thread{'s' if mc['threads'] != 1 else ''} of {mc['cores']} cores, no GPU), "
        f"{mc['platform']}.",
        f"- Versions: {', '.join(f'{k} {v}' for k, v in sorted(c['versions'].items()))}.",
        f"- File: `{MODEL_FILE}`, {c['size_bytes'] / 1e6:.1f} MB (weights only).",
        "",
        *([f"**Note.** {c['note']}", ""] if c.get("note") else []),
        "## Evaluation on held-out instances",
        "",
        *(
            _image_evaluation(c)
            if _images(c)
            else [
                "Canonical frame (longest side 1), " + _extraction(c) + f", {_inputs(c)} noisy "
                "input points (sigma 0.005); Chamfer-L1 = (accuracy + completeness) / 2, not x10.",
                "",
                f"Training dataset's test split (seed {d['seed']}, instances training never saw):",
                "",
                *_table(c["evaluation"]["heldout"]),
                "",
            ]
        ),
        *(
            [
                "The README demo's test split (`out/demo/dataset`, seed 0):",
                "",
                *_table(c["evaluation"]["demo"]),
                "",
            ]
            if "demo" in c["evaluation"]
            else []
        ),
        f"Command: `{c['evaluation']['heldout']['command']}`.",
        "",
        f"Validation {METRIC_NAMES[c.get('val_metric', 'iou')]} during training (iteration, "
        f"{METRIC_NAMES[c.get('val_metric', 'iou')].split(' ')[0]}): "
        + ", ".join(f"{i} {v:.3f}" for i, v in c["val_curve"])
        + ".",
        "",
    ]
    return "\n".join(lines)


def _image_evaluation(c: dict[str, Any]) -> list[str]:
    """The card's evaluation text for an image method (SRN): unseen instances fitted few-shot."""
    d = c["training_data"]
    out = [
        "Unseen instances (the training dataset's test split, seed "
        f"{d['seed']}): the networks frozen, a fresh latent fitted to the first N views of each "
        "(N-shot), its other views rendered at the dataset's resolution and scored against the "
        "Cycles renders composited on white. Baselines on the same views, as in the SRN paper: "
        "the mean colour of the N known views as a flat image, and the known view whose camera "
        "is nearest in direction. The mesh: the rendered views' depth back-projected to oriented "
        "points, DPSR at 128^3, marching cubes (canonical frame).",
        "",
    ]
    for ev in c["evaluation"].values():
        out += [f"`{ev['command']}`:", "", *_table(ev, IMAGE_COLUMNS), ""]
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=("run", "card"))
    p.add_argument("name", choices=sorted(MODELS))
    args = p.parse_args()
    m = MODELS[args.name]
    if args.action == "run":
        _run(m["render"], name=args.name)
        resume = ["--resume"] if (ROOT / m["run"] / "checkpoint.pt").exists() else []
        _run([*m["train"], *resume], m.get("environment"), args.name)
    card(args.name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
