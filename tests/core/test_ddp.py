"""Data-parallel training (core.distributed, core.trainer under torchrun): 2 CPU processes on
gloo over loopback.

- 2 processes with batch B follow 1 process with batch 2B to float tolerance (the global batch
  is sharded, gradients averaged, batch norm over the global batch);
- a SIGKILL of rank 1 right after the checkpoint at iteration 2 ends rank 0 with one clear
  error line (ranks started by hand, as on two machines: under one torchrun the launcher itself
  stops the survivors), and ``--resume`` under torchrun reaches bit-identical parameters to the
  uninterrupted 2-process run;
- rank 0 alone writes the out directory (one log line per step); a 2-process checkpoint does not
  resume in one process.

SGD, not the method's Adam: the biases in front of a batch norm have a gradient that is exactly
zero in exact arithmetic, so its float value is rounding noise of either sign, and Adam's first
steps (about lr * sign(g)) turn that noise into differences of 2 * lr between any two
summation orders, one process against another included. SGD keeps rounding noise at its size.

Three 2-process launches in all (about 20-30 s each on this machine's two shared cores).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from core import checkpoint as ck
from core import distributed
from core.data import StreamBatchSampler
from core.trainer import KILL_ENV, KILL_RANK_ENV, TrainConfig, Trainer, TrainingError
from datagen import dataset as ds

ROOT = Path(__file__).resolve().parents[2]
ITERATIONS = 4
COMMON = [
    "--iterations",
    str(ITERATIONS),
    "--checkpoint-every",
    "2",
    "--validate-every",
    "2",
    "--log-every",
    "1",
    "--val-points",
    "500",
    "--threads",
    "1",
    "--no-progress-bar",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(
    dataset: Path,
    out: Path,
    flags: list[str],
    extra: list[str] = (),
    env_extra=None,
    nproc: int = 2,
) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(ROOT),
        distributed.TIMEOUT_ENV: "30",
        "GLOO_SOCKET_IFNAME": "lo",  # the ranks talk over loopback only
        **(env_extra or {}),
    }
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        str(nproc),
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(_free_port()),
        "-m",
        "core",
        "train",
        "onet",
        "--dataset",
        str(dataset),
        "--out",
        str(out),
        *COMMON,
        *flags,
        *extra,
    ]
    return subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=150)


def _per_process_flags(flags: list[str], batch: int) -> list[str]:
    out = list(flags)
    out[out.index("--batch-size") + 1] = str(batch)
    return out


@pytest.fixture(scope="module")
def straight_two(synthetic_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted 2-process run, batch 2 per process."""
    out = tmp_path_factory.mktemp("ddp") / "two"
    flags = _flags()
    r = _torchrun(synthetic_dataset, out, _per_process_flags(flags, 2))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out


def _flags() -> list[str]:
    # The tiny ONet of conftest.py (TINY_ONET) as flags; conftest cannot be imported by name.
    tiny = {
        "model.c_dim": 16,
        "model.encoder_hidden": 16,
        "model.decoder_hidden": 16,
        "data.n_points": 256,
        "data.n_inputs": 128,
        "optimizer": "sgd",
        "lr": 1e-3,
        "batch_size": 2,
    }
    out: list[str] = []
    for k, v in tiny.items():
        out += [f"--{k.replace('_', '-')}", str(v)]
    return out


def test_sharded_batches_are_disjoint_slices_of_the_global_batch() -> None:
    full = StreamBatchSampler(5, 6, seed=3, start=0, stop=7)
    parts = [
        list(distributed.ShardedBatchSampler(StreamBatchSampler(5, 6, 3, 0, 7), r, 3))
        for r in range(3)
    ]
    for it, batch in enumerate(full):
        assert [key for p in parts for key in p[it]] == batch
    with pytest.raises(ValueError, match="divisible"):
        distributed.ShardedBatchSampler(full, 0, 4)
    assert not distributed.context({}).enabled
    assert distributed.context({"WORLD_SIZE": "1", "RANK": "0"}).world_size == 1
    c = distributed.context({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1"})
    assert (c.rank, c.world_size, c.local_rank, c.enabled, c.is_main) == (3, 4, 1, True, False)


def test_two_processes_equal_one_with_the_global_batch(
    straight_two: Path, synthetic_dataset: Path, tmp_path: Path, tiny_onet_config
) -> None:
    one = Trainer(
        "onet",
        ds.Dataset(synthetic_dataset),
        TrainConfig(
            iterations=ITERATIONS,
            out=str(tmp_path / "one"),
            validate_every=2,
            checkpoint_every=2,
            log_every=1,
            val_points=500,
            progress_bar=False,
            optimizer="sgd",
            lr=1e-3,
            batch_size=4,
        ),
        tiny_onet_config,
    )
    one.fit()
    doc = ck.load_checkpoint(straight_two / ck.LAST)
    assert doc["iteration"] == ITERATIONS
    assert doc["distributed"] == {"world_size": 2, "global_batch_size": 4}
    assert len(doc["rng_ranks"]) == 2
    ref = one.model.state_dict()
    assert doc["model"].keys() == ref.keys()
    worst = max(float((doc["model"][k].float() - ref[k].float()).abs().max()) for k in ref)
    assert worst < 1e-5, f"2 x batch 2 differs from 1 x batch 4 by {worst}"
    # Rank 0 alone logged: one line per iteration, losses those of the global batch.
    two_log = [json.loads(x) for x in (straight_two / "log.jsonl").read_text().splitlines()]
    one_log = [json.loads(x) for x in (tmp_path / "one" / "log.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in two_log] == list(range(1, ITERATIONS + 1))
    for a, b in zip(two_log, one_log, strict=True):
        assert abs(a["loss"] - b["loss"]) < 1e-3 * max(1.0, abs(b["loss"]))
        assert ("val_iou" in a) == ("val_iou" in b)
    # A 2-process checkpoint does not resume in one process.
    with pytest.raises(TrainingError, match="2 process"):
        Trainer.resume(
            straight_two / ck.LAST,
            ds.Dataset(synthetic_dataset),
            {"iterations": ITERATIONS + 2, "out": str(straight_two)},
        )


def test_killed_rank_stops_the_job_and_the_checkpoint_resumes(
    straight_two: Path, synthetic_dataset: Path, tmp_path: Path
) -> None:
    """The two ranks start by hand with the variables torchrun sets, as on two machines, where
    no launcher sees the other's death: rank 0 must stop by itself, with a clear error."""
    out = tmp_path / "killed"
    flags = _per_process_flags(_flags(), 2)
    port = _free_port()
    procs = []
    for rank in range(2):
        env = {
            **os.environ,
            "OMP_NUM_THREADS": "1",
            "PYTHONPATH": str(ROOT),
            distributed.TIMEOUT_ENV: "30",
            KILL_ENV: "2",
            KILL_RANK_ENV: "1",
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": "2",
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "GLOO_SOCKET_IFNAME": "lo",
        }
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "core",
                    "train",
                    "onet",
                    "--dataset",
                    str(synthetic_dataset),
                    "--out",
                    str(out),
                    *COMMON,
                    *flags,
                ],
                env=env,
                cwd=ROOT,
                text=True,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
            )
        )
    results = [p.communicate(timeout=120) for p in procs]
    assert procs[1].returncode == -9, results[1][1][-2000:]
    assert procs[0].returncode == 1, results[0][1][-3000:]
    errors = [line for line in results[0][1].splitlines() if line.startswith("error: ")]
    assert (
        len(errors) == 1
        and "rank 0 of 2: lost the other training processes at iteration 3" in errors[0]
    )
    assert f"{out / ck.LAST} resumes with --resume" in errors[0], errors
    assert ck.load_checkpoint(out / ck.LAST)["iteration"] == 2
    resumed = _torchrun(synthetic_dataset, out, flags, extra=["--resume"])
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    a = ck.load_checkpoint(out / ck.LAST)
    b = ck.load_checkpoint(straight_two / ck.LAST)
    assert a["iteration"] == b["iteration"] == ITERATIONS
    different = [k for k in b["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert not different, (
        f"resumed 2-process run differs from the uninterrupted one: {different[:5]}"
    )

    def strip(p: Path) -> list[dict]:
        return [
            {k: v for k, v in json.loads(x).items() if k != "time"}
            for x in (p / "log.jsonl").read_text().splitlines()
        ]

    assert strip(out) == strip(straight_two)
