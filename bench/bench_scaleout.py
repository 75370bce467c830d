"""Scale-out on one machine: rendering on the local path against Ray, and DDP training.

Render: the same job rendered by ``python -m datagen render`` with 1 and 2 workers, then with
``--ray --workers 1`` and ``--ray --workers 2`` (a local Ray started for each run), each into a
fresh folder, in this one process's run so the machine's load is shared alike. Printed: wall
time, views/s, Ray's start-up (``init_s`` from the manifest's run entry), and the Ray overhead
per run besides start-up: Ray wall - init_s - local wall. Then Ray's cost per task, from a run
with one instance per task on one slot: its wall time less Ray's start-up and less the seconds
in which a task body ran (``task_busy_s``, the union of their spans; each body starts its own
Blender, as the local path with ``--restart-every 1``, timed beside it, does per instance),
divided by the tasks. Per-run costs are in it, so it is an upper bound, measured within that
one run, and set against a shard at the default size (50 instances) at the local per-instance
time.

DDP: ``python -m core train onet`` for K iterations on a synthetic dataset (the tests' analytic
shapes), 1 process with batch B against ``torchrun --nproc-per-node 2`` with batch B each
(global batch 2B): iterations/s as the trainer reports it (this session, validation at the
end included) and samples/s = it/s * global batch.

    .venv/bin/python bench/bench_scaleout.py                # both
    .venv/bin/python bench/bench_scaleout.py --only render --instances 3 --views 8
    .venv/bin/python bench/bench_scaleout.py --only ddp --iterations 40 --batch-size 4

As root (and so here), every command runs in a loopback-only network namespace
(tests/loopback_netns.py): Ray and torchrun then talk over 127.0.0.1 and nothing else; elsewhere
they run as a user would run them (``--host-network`` forces that here too).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import loopback_netns  # noqa: E402  (tests/loopback_netns.py)

#: The command prefix every measured command runs under (a namespace's, or none).
PREFIX: list[str] = []
ENV = {
    **os.environ,
    "PYTHONPATH": str(ROOT),
    "RAY_USAGE_STATS_ENABLED": "0",
    "OMP_NUM_THREADS": "1",
}


def render(out: Path, job: list[str], extra: list[str]) -> dict:
    t0 = time.perf_counter()
    r = subprocess.run(
        [
            *PREFIX,
            sys.executable,
            "-m",
            "datagen",
            "render",
            str(out),
            *job,
            "--no-progress",
            *extra,
        ],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"render failed: {r.stderr[-2000:]}")
    run = json.loads((out / "manifest.json").read_text())["runs"][-1]
    return {
        "wall": wall,
        "run_wall": run["wall_s"],
        "views": run["views"],
        "views_per_s": run["views_per_s"],
        "ray": run.get("ray"),
        "rendered": run["rendered"],
    }


def bench_render(args: argparse.Namespace, tmp: Path) -> None:
    job = [
        "--classes",
        args.classes,
        "--instances",
        str(args.instances),
        "--views",
        str(args.views),
        "--resolution",
        str(args.resolution),
        "--samples",
        str(args.samples),
        "--seed",
        "0",
    ]
    print(f"render job: {' '.join(job)}")
    rows = []
    for ray in (False, True):
        for w in (1, 2):
            extra = ["--workers", str(w)] + (["--ray"] if ray else [])
            res = render(tmp / f"{'ray' if ray else 'local'}-{w}", job, extra)
            rows.append((ray, w, res))
            init = res["ray"]["init_s"] if ray else 0.0
            tasks = res["ray"]["tasks"] if ray else 0
            print(
                f"  {'ray  ' if ray else 'local'} workers {w}: {res['run_wall']:.1f} s, {res['views']} views, "
                f"{res['views_per_s']:.2f} views/s"
                + (f", ray start {init:.1f} s, {tasks} tasks" if ray else ""),
                flush=True,
            )
    local = {w: r for ray, w, r in rows if not ray}
    per_instance = local[1]["run_wall"] / max(1, local[1]["rendered"])
    shard_s = 50 * per_instance
    for ray, w, r in rows:
        if not ray:
            continue
        overhead = r["run_wall"] - r["ray"]["init_s"] - local[w]["run_wall"]
        print(
            f"  ray workers {w}: {overhead:+.2f} s besides Ray's start-up, once per run (queue actor, "
            f"first Ray workers, shutdown; {r['ray']['tasks']} task(s)) = {100 * overhead / shard_s:+.2f} % "
            f"of a 50-instance shard ({shard_s:.0f} s here); views/s "
            f"{r['views_per_s'] / local[w]['views_per_s']:.2f}x local with start-up, "
            f"{r['views'] / (r['run_wall'] - r['ray']['init_s']) / local[w]['views_per_s']:.2f}x without"
        )
    bench_per_task(args, tmp, job, local[1])


PER_TASK = """
import sys, json
from pathlib import Path
from datagen.coordinator import RunOptions, render_dataset
from datagen.ray_runner import RayOptions
from datagen.settings import JobSpec, RenderSettings
a = json.loads(sys.argv[1])
job = JobSpec(classes=a["classes"].split(","), instances=a["instances"], rooms=0, seed=0,
              settings=RenderSettings(views=a["views"], resolution=a["resolution"], samples=a["samples"]))
s = render_dataset(Path(a["out"]), job, RunOptions(workers=1, restart_every=1, progress="none",
                   ray=RayOptions(instances_per_task=1)))
print(json.dumps({"wall": s.wall_s, "ray": s.ray}))
"""


def bench_per_task(args: argparse.Namespace, tmp: Path, job: list[str], local_all: dict) -> None:
    """Ray's cost per task: one instance per task (and one Blender per task) on one slot; the
    run's wall time less Ray's start-up and the task bodies, over the tasks (an upper bound:
    per-run costs are in it). The local path with one Blender per instance (--restart-every 1)
    is timed beside it."""
    local1 = render(tmp / "local-r1", job, ["--workers", "1", "--restart-every", "1"])
    spec = {
        "classes": args.classes,
        "instances": args.instances,
        "views": args.views,
        "resolution": args.resolution,
        "samples": args.samples,
        "out": str(tmp / "ray-t1"),
    }
    r = subprocess.run(
        [*PREFIX, sys.executable, "-c", PER_TASK, json.dumps(spec)],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        raise SystemExit(f"per-task run failed: {r.stderr[-2000:]}")
    ray1 = json.loads(r.stdout.strip().splitlines()[-1])
    n = ray1["ray"]["tasks"]
    per_instance = local_all["run_wall"] / max(1, local_all["rendered"])
    shard_s = 50 * per_instance
    # One slot, so the tasks ran one after another: what the run spent outside Ray's start-up
    # and outside the task bodies (each body starts its own Blender, as the local run with
    # --restart-every 1 does per instance) is Ray's own cost, per-run costs included.
    ray_cost = ray1["wall"] - ray1["ray"]["init_s"] - ray1["ray"]["task_busy_s"]
    per_task = ray_cost / max(1, n)
    print(
        f"  one instance per task, 1 slot: ray {ray1['wall']:.1f} s ({n} tasks; Ray start-up "
        f"{ray1['ray']['init_s']:.1f} s, task bodies busy {ray1['ray']['task_busy_s']:.1f} s) against "
        f"local with --restart-every 1 {local1['run_wall']:.1f} s; Ray's own cost "
        f"{ray_cost:.1f} s = {per_task:.2f} s per task (per-run costs included) = "
        f"{100 * per_task / shard_s:.2f} % of a 50-instance shard ({shard_s:.0f} s here)",
        flush=True,
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_ddp(args: argparse.Namespace, tmp: Path) -> None:
    sys.path.insert(0, str(ROOT / "tests" / "core"))
    sys.path.insert(0, str(ROOT))
    from conftest import make_synthetic_dataset  # the tests' analytic shapes

    ds = tmp / "synthetic"
    make_synthetic_dataset(ds)
    flags = [
        "--iterations",
        str(args.iterations),
        "--batch-size",
        str(args.batch_size),
        "--threads",
        "1",
        "--validate-every",
        "0",
        "--checkpoint-every",
        "0",
        "--log-every",
        "10",
        "--no-progress-bar",
        "--val-points",
        "500",
        "--model.c-dim",
        "128",
        "--model.encoder-hidden",
        "128",
        "--model.decoder-hidden",
        "128",
        "--data.n-inputs",
        "300",
        "--data.n-points",
        "2048",
    ]
    print(
        f"ddp: onet c_dim 128, hidden 128, 2048 query points, 300 inputs, {args.iterations} iterations, "
        f"batch {args.batch_size} per process, 1 thread per process"
    )
    for n in (1, 2):
        launcher = (
            [sys.executable, "-m", "core"]
            if n == 1
            else [
                sys.executable,
                "-m",
                "torch.distributed.run",
                "--nproc-per-node",
                str(n),
                "--master-addr",
                "127.0.0.1",
                "--master-port",
                str(_free_port()),
                "-m",
                "core",
            ]
        )
        r = subprocess.run(
            [
                *PREFIX,
                *launcher,
                "train",
                "onet",
                "--dataset",
                str(ds),
                "--out",
                str(tmp / f"ddp-{n}"),
                *flags,
            ],
            cwd=ROOT,
            env=ENV,
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            raise SystemExit(f"training failed: {r.stderr[-2000:]}")
        its = float(re.search(r"\(([\d.]+) it/s this session\)", r.stdout).group(1))
        print(
            f"  {n} process(es): {its:.3f} it/s, {its * n * args.batch_size:.2f} samples/s "
            f"(global batch {n * args.batch_size})",
            flush=True,
        )


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--only", choices=("render", "ddp"))
    p.add_argument("--classes", default="chair,table,mug,lamp")
    p.add_argument("--instances", type=int, default=2)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--host-network", action="store_true", help="no loopback-only namespace")
    args = p.parse_args()
    with contextlib.ExitStack() as stack:
        if not args.host_network and loopback_netns.available() is None:
            PREFIX[:] = stack.enter_context(loopback_netns.loopback_namespace())
            print("network: a loopback-only namespace (tests/loopback_netns.py)")
        else:
            print("network: the host's")
        run_benches(args)


def run_benches(args: argparse.Namespace) -> None:
    with tempfile.TemporaryDirectory(prefix="bench-scaleout-") as t:
        if args.only in (None, "render"):
            bench_render(args, Path(t))
        if args.only in (None, "ddp"):
            bench_ddp(args, Path(t))


if __name__ == "__main__":
    main()
