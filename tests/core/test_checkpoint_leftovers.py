"""Leftovers of checkpoint saves that a kill cut short: ``.tmp-*.pt`` files in the out folder.

A kill during ``save_checkpoint`` leaves its temporary file (as large as a checkpoint) beside the
previous checkpoint. Starting or resuming a run removes those and nothing else; the temporaries
(and so the checkpoints renamed from them) get the umask's mode, not mkstemp's 0600.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import torch

from core import checkpoint as ck
from core.trainer import TrainConfig, Trainer
from datagen import dataset as ds

ROOT = Path(__file__).resolve().parents[2]

#: Files a user may keep in an out folder; none of them is ours to delete.
USER_FILES = {
    "notes.txt": b"my notes\n",
    ".tmp-notes.txt": b"looks like a temporary, is not a checkpoint one\n",
    "model.pt.bak": b"an old model\n",
    "x.tmp-abc.pt": b"does not start with .tmp-\n",
    ".tmp-dir.pt/inside.pt": b"a folder with the pattern's name is left alone\n",
}


def _plant_user_files(out: Path) -> None:
    for rel, data in USER_FILES.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)


def _assert_user_files_intact(out: Path) -> None:
    for rel, data in USER_FILES.items():
        assert (out / rel).read_bytes() == data, rel


def _train_config(out: Path, iterations: int) -> TrainConfig:
    return TrainConfig(
        iterations=iterations,
        out=str(out),
        validate_every=1,
        checkpoint_every=1,
        log_every=1,
        val_points=500,
        progress_bar=False,
        threads=1,
        lr=1e-3,
        batch_size=2,
    )


def test_stale_checkpoint_temporaries_go_at_start_and_resume(
    synthetic_dataset: Path, tmp_path: Path, tiny_onet_config
) -> None:
    d = ds.Dataset(synthetic_dataset)
    out = tmp_path / "run"
    out.mkdir()
    _plant_user_files(out)
    (out / ".tmp-abc.pt").write_bytes(b"\0" * 4096)  # a save killed before this run started
    Trainer("onet", d, _train_config(out, 1), tiny_onet_config).fit()
    assert not (out / ".tmp-abc.pt").exists()
    _assert_user_files_intact(out)
    assert ck.load_checkpoint(out / ck.LAST)["iteration"] == 1

    (out / ".tmp-k3_x9zq1.pt").write_bytes(b"\0" * 4096)  # mkstemp's shape of name
    Trainer.resume(out / ck.LAST, d, {"iterations": 2}).fit()
    assert sorted(p.name for p in out.glob(".tmp-*.pt")) == [
        ".tmp-dir.pt"
    ]  # only the user's folder
    _assert_user_files_intact(out)
    assert ck.load_checkpoint(out / ck.LAST)["iteration"] == 2


#: Runs ``python -m core train ...`` with torch.save replaced by one that, when it writes the
#: "last" checkpoint of iteration KILL_AT, writes half of it, syncs, and SIGKILLs the process.
_DYING_SAVE = """
import io, os, signal, sys
import torch
KILL_AT = int(os.environ["KILL_AT"])
real_save = torch.save
def dying_save(obj, f, *args, **kwargs):
    if isinstance(obj, dict) and obj.get("kind") == "last" and obj.get("iteration") == KILL_AT:
        buf = io.BytesIO()
        real_save(obj, buf, *args, **kwargs)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        os.fsync(f.fileno())
        os.kill(os.getpid(), signal.SIGKILL)
    return real_save(obj, f, *args, **kwargs)
torch.save = dying_save
from core.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_kill_9_during_a_checkpoint_save_then_resume(
    synthetic_dataset: Path, tmp_path: Path, tiny_onet_flags: list[str], tiny_onet_config
) -> None:
    """A real training process is SIGKILLed halfway through writing its iteration-2 checkpoint:
    the iteration-1 checkpoint survives, the half-written temporary (mode 0666 & ~umask) stays
    until --resume, which deletes it and nothing of the user's."""
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "KILL_AT": "2"}
    killed = subprocess.run(
        [
            sys.executable,
            "-c",
            _DYING_SAVE,
            "train",
            "onet",
            "--dataset",
            str(synthetic_dataset),
            "--out",
            str(out),
            "--iterations",
            "2",
            "--checkpoint-every",
            "1",
            "--validate-every",
            "1",
            "--val-points",
            "500",
            "--threads",
            "1",
            "--no-progress-bar",
            *tiny_onet_flags,
        ],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        umask=0o027,
    )
    assert killed.returncode == -9, killed.stderr
    assert ck.load_checkpoint(out / ck.LAST)["iteration"] == 1  # the previous one, whole
    temps = [p for p in out.glob(".tmp-*.pt") if p.is_file()]
    assert len(temps) == 1, temps
    assert temps[0].stat().st_size > 1000  # the torn half of a real checkpoint
    assert stat.S_IMODE(temps[0].stat().st_mode) == 0o640  # the umask's, not mkstemp's 0600
    assert stat.S_IMODE((out / ck.LAST).stat().st_mode) == 0o640

    _plant_user_files(out)  # (a new run refuses a folder with them; a resume does not mind)
    resumed = Trainer.resume(out / ck.LAST, ds.Dataset(synthetic_dataset), {"iterations": 2})
    assert resumed.iteration == 1
    resumed.fit()
    assert not temps[0].exists()
    assert sorted(p.name for p in out.glob(".tmp-*")) == [".tmp-dir.pt", ".tmp-notes.txt"]
    _assert_user_files_intact(out)
    doc = ck.load_checkpoint(out / ck.LAST)
    assert doc["iteration"] == 2
    assert all(torch.isfinite(v).all() for v in doc["model"].values() if v.is_floating_point())
