"""Bench: SRN on the CPU (issue 12's figures).

1. Training steps per second at 64^2 and 128^2 pixels per view (rays per item = the full view),
   for the published network sizes and the CPU-sized ones, batch 4, same run.
2. Rendering one 128^2 view (16,384 rays), published and CPU sizes.
3. Single-scene mode on one instance of a dataset: held-out PSNR at 64^2 after each CPU budget
   (the floor: 25 dB within 20 minutes on 2 cores, judged on the last validation within the
   budget), from one run of ``python -m core train srn`` as long as the largest budget,
   validated every 100 iterations, with ``SINGLE_SCENE_FLAGS`` (marcher start 1.0, lr 1e-3
   halved every 800 iterations) and the CPU-sized network.

    .venv/bin/python bench/bench_srn.py [DATASET] [--instance ID] [--budgets 300 1200] [--lr 1e-3]
        [--threads 2] [--train-args "MORE core train FLAGS"] [--keep DIR]
    # the floor's object: one plain-material mug, 24 views (every 8th held out: 3)
    .venv/bin/python -m datagen render out/srn-mug --classes mug --instances 1 --views 24 \
        --texture none --seed 3
    .venv/bin/python -u bench/bench_srn.py out/srn-mug --skip-rates --budgets 300 600 1200
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.methods.srn import SRN, SRNConfig, SRNModelConfig  # noqa: E402
from datagen.provenance import versions  # noqa: E402

SIZES = {
    "published": SRNModelConfig(n_latents=4),
    "CPU-sized": SRNModelConfig(
        latent_dim=64, phi_hidden=64, hyper_hidden=64, generator_hidden=64, n_latents=4
    ),
}
CPU_FLAGS = [
    "--model.latent-dim", "64", "--model.phi-hidden", "64", "--model.hyper-hidden", "64",
    "--model.generator-hidden", "64",
]  # fmt: skip
#: The single-scene schedule that meets the floor: lr 1e-3 (a constant 1e-4 gave 15.8 dB after
#: 1,000 iterations, 1e-3 20.4-20.7 dB after 500) halved every 800 iterations (a constant 1e-3
#: swings by 2 dB between validations late in the run), and the marcher starting 1.0 canonical
#: units off the camera, nearer datagen's surfaces (about the same as the published 0.05 over
#: 500 iterations: 20.7 against 20.4 dB).
SINGLE_SCENE_FLAGS = ["--model.init-depth", "1.0", "--lr-schedule", "step", "--lr-step", "800",
                      "--lr-gamma", "0.5"]  # fmt: skip


def step_rate(m: SRNModelConfig, pixels: int, batch: int = 4, steps: int = 3) -> float:
    torch.manual_seed(0)
    model = SRN(SRNConfig(model=m))
    opt = torch.optim.Adam(model.parameters(), 5e-5)
    o = torch.zeros(batch, pixels, 3)
    o[..., 2] = -1.5
    d = torch.nn.functional.normalize(
        torch.randn(batch, pixels, 3) * 0.2 + torch.tensor([0, 0, 1.0]), dim=-1
    )
    batch_ = {
        "idx": torch.arange(batch),
        "origins": o,
        "directions": d,
        "rgb": torch.zeros(batch, pixels, 3),
    }
    best = float("inf")
    for _ in range(steps):
        t0 = time.perf_counter()
        loss, _ = model.loss(batch_)
        opt.zero_grad()
        loss.backward()
        opt.step()
        best = min(best, time.perf_counter() - t0)
    return 1.0 / best


@torch.no_grad()
def render_seconds(m: SRNModelConfig, pixels: int = 128 * 128) -> float:
    model = SRN(SRNConfig(model=m)).eval()
    o = torch.zeros(1, pixels, 3)
    o[..., 2] = -1.5
    d = torch.nn.functional.normalize(
        torch.randn(1, pixels, 3) * 0.2 + torch.tensor([0, 0, 1.0]), dim=-1
    )
    t0 = time.perf_counter()
    model.render(model.latent(torch.tensor([0])), o, d)
    return time.perf_counter() - t0


def single_scene(
    dataset: str,
    instance: str | None,
    budgets: list[float],
    lr: float,
    threads: int = 2,
    train_args: list[str] | None = None,
    keep: Path | None = None,
) -> None:
    """One training run of max(budgets) CPU seconds; for each budget, the best held-out PSNR
    among the validations whose training time (the log's ``time``) fits in it. ``train_args``
    go to ``core train srn`` after the bench's own (later flags win); ``keep``: the run's folder
    is copied there (its renders/ strips, log and checkpoint)."""
    from core.cli import main as core_main
    from datagen.dataset import Dataset

    src = Dataset(dataset)
    iid = instance or src.split("train")[0]
    with tempfile.TemporaryDirectory(prefix="ns-bench-srn-") as tmp:
        one = Path(tmp) / "one"
        _one_instance_dataset(src, iid, one)
        out = Path(tmp) / "run"
        argv = [
            "train", "srn", "--dataset", str(one), "--out", str(out), "--model.single-scene",
            "--iterations", "1000000", "--max-seconds", str(max(budgets)), "--validate-every",
            "100", "--lr", str(lr), "--no-progress-bar", "--threads", str(threads), *CPU_FLAGS,
            *SINGLE_SCENE_FLAGS, *(train_args or []),
        ]  # fmt: skip
        print("core " + " ".join(argv), flush=True)
        core_main(argv)
        if keep is not None:
            import shutil

            shutil.copytree(out, keep, dirs_exist_ok=True)
        log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
        vals = [(r["time"], r["iteration"], r["val_psnr"]) for r in log if "val_psnr" in r]
        print(
            f"\n## Single scene ({iid} of {dataset}, held-out views at 64^2, CPU-sized network, "
            f"lr {lr}, {threads} thread(s), extra flags {' '.join(train_args or []) or 'none'})\n"
        )
        # The floor is judged on the last validation within the budget: the best one is selected
        # on the very views it scores.
        print("| CPU budget (s) | iterations | last validation PSNR (dB) | best (dB) | floor |")
        print("|---:|---:|---:|---:|---|")
        for budget in sorted(budgets):
            fit = [v for v in vals if v[0] <= budget]
            its = max((v[1] for v in fit), default=0)
            last = fit[-1][2] if fit else float("nan")
            best = max((v[2] for v in fit), default=float("nan"))
            floor = ("holds" if last >= 25.0 else "MISSED") if budget >= 1200 else ""
            print(f"| {budget:.0f} | {its} | {last:.2f} | {best:.2f} | {floor} |")
        print("\nvalidations (training seconds, iteration, PSNR):")
        print(", ".join(f"{t:.0f} s / {i}: {v:.2f}" for t, i, v in vals))


def _one_instance_dataset(src, iid: str, root: Path) -> None:
    """A dataset of one instance of ``src`` (its files copied), split train."""
    import shutil

    from datagen import dataset as ds

    shutil.copytree(src.root / iid, root / iid)
    manifest = dict(src.manifest)
    manifest["instances"] = {iid: src.manifest["instances"][iid]}
    manifest["classes"] = [iid.split("/")[0]]
    ds.atomic_write_json(root / ds.MANIFEST, manifest)
    ds.write_splits(root, {"train": [iid], "val": [], "test": []})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dataset", nargs="?", default=str(ROOT / "out" / "demo" / "dataset"))
    p.add_argument("--instance")
    p.add_argument("--budgets", type=float, nargs="*", default=[300.0, 1200.0])
    p.add_argument("--lr", type=float, default=1e-3, help="single-scene learning rate")
    p.add_argument("--skip-rates", action="store_true", help="only the single-scene run")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--train-args",
        default="",
        help="more `core train srn` flags for the single-scene run, one string "
        '(e.g. "--model.phi-frequencies 6 --lr-schedule cosine")',
    )
    p.add_argument("--keep", type=Path, help="copy the single-scene run's folder here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"# bench_srn: torch threads {torch.get_num_threads()}; versions {versions()}\n")
    if not args.skip_rates:
        print(
            "| network | train it/s, 64^2 rays x 4 | train it/s, 128^2 rays x 4 | "
            "render 128^2 view (s) |"
        )
        print("|---|---:|---:|---:|")
        for name, m in SIZES.items():
            r64, r128 = step_rate(m, 64 * 64), step_rate(m, 128 * 128, steps=2)
            print(f"| {name} | {r64:.3f} | {r128:.3f} | {render_seconds(m):.2f} |")
    if args.budgets and Path(args.dataset).is_dir():
        single_scene(
            args.dataset, args.instance, args.budgets, args.lr, args.threads,
            args.train_args.split(), args.keep,
        )  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
