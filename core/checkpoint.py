"""Checkpoints: everything needed to resume a run exactly, in plain containers and tensors.

A checkpoint is a dict saved with ``torch.save`` and loaded with ``torch.load(weights_only=True)``,
so it may hold only tensors, numbers, strings, None and lists/tuples/dicts of them (configs are
stored as plain dicts, never as pickled dataclasses)::

    format          "neural-scenes-checkpoint"
    format_version  CHECKPOINT_VERSION
    kind            "last" (resumable: has the optimizer and RNG states) | "best" (weights only)
    method          registered method name, e.g. "onet"
    iteration       optimizer steps taken
    elapsed         training seconds so far (all sessions)
    model           model state_dict (parameters and buffers, e.g. batch-norm statistics)
    optimizer       optimizer state_dict ("last" only)
    rng             {"torch", "cuda", "numpy", "python"} global RNG states ("last" only)
    sampler         {"kind": "stream", "iteration", "batch_size", "seed"}: the sampler position
    best            {"metric", "mode", "value", "iteration"} (value None before any validation)
    train_config    TrainConfig as a dict
    method_config   the method's config as a dict
    dataset         {"root", "seed"} of the training dataset
    versions        datagen.provenance.versions() when written

Writes are atomic (temporary file in the same directory, fsync, rename): a kill at any moment
leaves either the previous checkpoint or the new one, never a torn file. What a kill during a
write does leave is the temporary file, ``.tmp-*.pt`` beside the checkpoint (as large as one);
the trainer deletes those (:func:`remove_stale_temporaries`) when a run starts or resumes.
Checkpoints and their temporaries get the mode a plain ``open`` gives (0666 & ~umask).
"""

from __future__ import annotations

import contextlib
import os
import random
from pathlib import Path
from typing import Any

import numpy as np

from datagen.dataset import TMP_PREFIX, make_temp_file

# torch is imported inside the functions, so that `import core.cli` (and --help) stays cheap.

CHECKPOINT_FORMAT = "neural-scenes-checkpoint"
CHECKPOINT_VERSION = 1
SUPPORTED_CHECKPOINT_VERSIONS = (1,)
KINDS = ("last", "best")

LAST = "checkpoint.pt"
BEST = "model_best.pt"
#: The temporary files :func:`save_checkpoint` writes before its rename: ``.tmp-<random>.pt``.
TMP_SUFFIX = ".pt"

_REQUIRED = ("method", "iteration", "model", "train_config", "method_config")


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable, of another format version or method.

    ``str(err)`` is ``"<path>: <what is wrong>"``.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def rng_state() -> dict[str, Any]:
    """The global RNG states of torch (CPU and every CUDA device), numpy and Python, as tensors
    and plain containers (numpy's key array becomes an int64 tensor)."""
    import torch

    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    version, internal, gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            "name": str(name),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": int(version), "internal": list(internal), "gauss": gauss},
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    import torch

    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["name"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))


def save_checkpoint(path: str | os.PathLike[str], checkpoint: dict[str, Any]) -> None:
    """Write ``checkpoint`` to ``path`` atomically (temp file + fsync + rename)."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **checkpoint}
    fd, tmp = make_temp_file(path.parent, prefix=TMP_PREFIX, suffix=TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(doc, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def remove_stale_temporaries(directory: str | os.PathLike[str]) -> list[Path]:
    """Delete the ``.tmp-*.pt`` files that saves killed mid-write left in ``directory``.

    Only regular files with exactly that name pattern go (not folders, links or anything else):
    call it only when no other process is saving checkpoints into ``directory``. Returns them.
    """
    directory = Path(directory)
    removed: list[Path] = []
    if not directory.is_dir():
        return removed
    for p in sorted(directory.glob(f"{TMP_PREFIX}*{TMP_SUFFIX}")):
        if p.is_file() and not p.is_symlink():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed.append(p)
    return removed


def load_checkpoint(
    path: str | os.PathLike[str], method: str | None = None, require_kind: str | None = None
) -> dict[str, Any]:
    """Load and validate a checkpoint (on the CPU; ``weights_only=True``).

    method: when given, a checkpoint of another method is an error. require_kind: "last" to
    insist on a resumable checkpoint. Raises :class:`CheckpointError` naming the file.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "checkpoint file is missing")
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError (foreign objects), EOFError/RuntimeError (torn file)
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(path, f"not a readable checkpoint ({first})") from None
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            path, f"not a neural-scenes checkpoint (no format {CHECKPOINT_FORMAT!r})"
        )
    version = doc.get("format_version")
    if version not in SUPPORTED_CHECKPOINT_VERSIONS:
        raise CheckpointError(
            path,
            f"checkpoint format_version {version!r} is not supported (this code reads "
            f"{SUPPORTED_CHECKPOINT_VERSIONS}); retrain, or use the version that wrote it "
            f"({doc.get('versions', {}).get('neural_scenes', 'unknown')})",
        )
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise CheckpointError(path, f"checkpoint lacks {missing}")
    if method is not None and doc["method"] != method:
        raise CheckpointError(path, f"is a checkpoint of method {doc['method']!r}, not {method!r}")
    kind = doc.get("kind", "last")
    if require_kind is not None and kind != require_kind:
        raise CheckpointError(
            path, f"is a {kind!r} checkpoint; resuming needs the {require_kind!r} one ({LAST})"
        )
    if kind == "last" and require_kind == "last":
        for key in ("optimizer", "rng"):
            if key not in doc:
                raise CheckpointError(path, f"resumable checkpoint lacks {key!r}")
    return doc
