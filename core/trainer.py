"""One trainer for every registered method: its optimiser, validation with model selection, exact resume.

The optimiser settings (optimizer, lr, lr schedule, weight decay, batch size) live in
:class:`TrainConfig` only: a field left None takes the method's ``train_defaults`` (the paper's
values), and the resolved values are what checkpoints and config.json record.

Out directory::

    checkpoint.pt       the last state (resumable), every ``checkpoint_every`` iterations and at the end
    model_best.pt       weights at the best validation metric so far (IoU max, PSNR max, ...)
    log.jsonl           one JSON object per logged step: iteration, loss (mean since the last
                        line), lr, time (training seconds, all sessions), the method's stats,
                        and val_<metric> on validation steps
    training_curve.png  loss and validation metric against iteration
    config.json         the train and method configs, method, dataset, versions (for people)

A run that was killed while it wrote a checkpoint leaves a ``.tmp-*.pt`` file (as large as a
checkpoint) beside it; starting or resuming a run in the folder deletes those, and nothing else.

Exact resume: batches come from :class:`core.data.StreamBatchSampler` (a function of seed and
iteration), items from ``default_rng([seed, epoch, index])``, and the checkpoint holds model,
optimizer and global RNG states. Validation runs under saved-and-restored RNG states, so whether
and when it ran does not change training. A run killed after its checkpoint at iteration k and
resumed therefore reaches bit-identical parameters to an uninterrupted run (same device, threads
and library versions).

Several processes (``torchrun --nproc-per-node N -m core train ...``, :mod:`core.distributed`):
``batch_size`` is per process, each rank trains on its slice of the global batch of N x
batch_size that one process would draw, in a DistributedDataParallel model whose batch norms use
the global batch's statistics, so N processes follow one process with batch N x batch_size to
float tolerance. Rank 0 alone validates (the others wait at a barrier), writes the out directory
and shows progress; a checkpoint records the world size and every rank's RNG state, and resumes
only under the same number of processes, as exactly as a single-process run. A collective that
loses a rank (killed, or silent for ``NS_DIST_TIMEOUT`` seconds) ends every rank with a
:class:`TrainingError` naming the checkpoint to resume.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from core import distributed
from core.checkpoint import (
    BEST,
    LAST,
    CheckpointError,
    load_checkpoint,
    remove_stale_temporaries,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from core.data import StreamBatchSampler, to_device
from core.device import resolve_device
from core.registry import (
    MethodSpec,
    RegistryError,
    bounded,
    check_config,
    config_from_dict,
    config_to_dict,
    get_method,
)
from datagen.dataset import Dataset, atomic_write_bytes, atomic_write_json
from datagen.provenance import versions

LOG = "log.jsonl"
CURVE = "training_curve.png"
CONFIG = "config.json"

#: Testing hook: after writing the checkpoint of this iteration, the process SIGKILLs itself
#: (no cleanup, no flushing), the way a killed job dies.
KILL_ENV = "NS_TEST_KILL_AFTER_CHECKPOINT"
#: Under torchrun: the rank that :data:`KILL_ENV` kills (default 0).
KILL_RANK_ENV = "NS_TEST_KILL_RANK"

ProgressFn = Callable[[int, int, str], None]


class TrainingError(RuntimeError):
    """Training cannot go on (a non-finite loss, an empty training split, an occupied out dir)."""


@dataclass
class TrainConfig:
    """Settings of the shared trainer (the method's own settings live in its config).

    iterations: optimizer steps in total (a resumed run continues to this count).
    optimizer: "adam" | "adamw" | "sgd" (momentum 0.9). lr: the initial learning rate.
    lr_schedule: "constant" | "step" (times ``lr_gamma`` every ``lr_step`` iterations) |
        "cosine" (to 0 at ``iterations``). weight_decay: L2 / decoupled decay. batch_size: shapes
        (or rays, per method) per step. None in any of these takes the method's
        ``train_defaults``, then :data:`OPTIMISER_FALLBACKS`.
    validate_every, checkpoint_every, log_every: in iterations; 0 disables validation/logging.
        The last iteration always validates, logs and checkpoints.
    seed: seeds model initialisation, the batch order and every per-item random draw.
    device: "auto" | "cpu" | "cuda" | "cuda:N".
    out: output directory.
    val_points: query points per validation shape (None: all of points.npz).
    val_instances: validate on the first K instances of the val split (None: all).
    num_workers: DataLoader worker processes (items are deterministic either way).
    grad_clip: clip the global gradient norm to this (None: no clipping).
    threads: torch CPU threads (None: torch's default).
    progress_bar: show a tqdm bar on stderr.
    max_seconds: stop early, as if ``iterations`` were reached (validate, log, checkpoint), once
        the run's training time (all sessions, validation included) reaches this (None: no limit).
    """

    iterations: int = bounded(10_000, ge=1)
    batch_size: int | None = bounded(None, ge=1)
    optimizer: str | None = None
    lr: float | None = bounded(None, gt=0)
    lr_schedule: str | None = None
    lr_step: int | None = bounded(None, ge=1)
    lr_gamma: float | None = bounded(None, gt=0, le=1)
    weight_decay: float | None = bounded(None, ge=0)
    validate_every: int = bounded(1_000, ge=0)
    checkpoint_every: int = bounded(1_000, ge=0)
    log_every: int = bounded(10, ge=0)
    seed: int = bounded(0, ge=0)
    device: str = "auto"
    out: str = "out/train"
    val_points: int | None = bounded(100_000, ge=1)
    val_instances: int | None = bounded(None, ge=1)
    num_workers: int = bounded(0, ge=0)
    grad_clip: float | None = bounded(None, gt=0)
    threads: int | None = bounded(None, ge=1)
    progress_bar: bool = True
    max_seconds: float | None = bounded(None, gt=0)

    def __post_init__(self) -> None:
        check_config(self)
        if self.optimizer is not None and self.optimizer not in OPTIMIZERS:
            raise RegistryError(
                f"TrainConfig.optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}"
            )
        if self.lr_schedule is not None and self.lr_schedule not in LR_SCHEDULES:
            raise RegistryError(
                f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )


OPTIMIZERS = ("adam", "adamw", "sgd")
LR_SCHEDULES = ("constant", "step", "cosine")
#: What an optimiser setting is when neither the user nor the method gives it.
OPTIMISER_FALLBACKS: dict[str, Any] = {
    "optimizer": "adam",
    "lr": 1e-4,
    "lr_schedule": "constant",
    "lr_step": 100_000,
    "lr_gamma": 0.1,
    "weight_decay": 0.0,
    "batch_size": 32,
}


def resolve_optimiser(train: TrainConfig, spec: MethodSpec) -> TrainConfig:
    """``train`` with every optimiser setting filled: the user's value, else the method's
    ``train_defaults``, else :data:`OPTIMISER_FALLBACKS`."""
    filled = {
        k: getattr(train, k)
        if getattr(train, k) is not None
        else spec.train_defaults.get(k, OPTIMISER_FALLBACKS[k])
        for k in OPTIMISER_FALLBACKS
    }
    return replace(train, **filled)


def build_optimizer(params: Any, train: TrainConfig) -> torch.optim.Optimizer:
    """The optimiser of a resolved :class:`TrainConfig`."""
    if train.optimizer == "adam":
        return torch.optim.Adam(params, lr=train.lr, weight_decay=train.weight_decay)
    if train.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=train.lr, weight_decay=train.weight_decay)
    return torch.optim.SGD(params, lr=train.lr, momentum=0.9, weight_decay=train.weight_decay)


def lr_at(train: TrainConfig, iteration: int) -> float:
    """The learning rate of step ``iteration`` (0-based) under the config's schedule. A pure
    function of the iteration, so a resumed run follows the same curve."""
    if train.lr_schedule == "step":
        return float(train.lr) * float(train.lr_gamma) ** (iteration // int(train.lr_step))
    if train.lr_schedule == "cosine":
        return (
            float(train.lr)
            * 0.5
            * (1.0 + math.cos(math.pi * min(iteration, train.iterations) / train.iterations))
        )
    return float(train.lr)


#: TrainConfig fields that describe the run's environment, not the optimisation: a resumed run
#: may change them without changing the result.
RUNTIME_FIELDS = (
    "iterations",
    "device",
    "out",
    "num_workers",
    "threads",
    "progress_bar",
    "max_seconds",
)


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy's and Python's global RNGs."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


@contextlib.contextmanager
def preserved_rng() -> Iterator[None]:
    """Run a block without letting it move any global RNG (validation, plotting)."""
    state = rng_state()
    try:
        yield
    finally:
        set_rng_state(state)


def _better(value: float, best: float | None, mode: str) -> bool:
    if not math.isfinite(value):
        return False
    if best is None:
        return True
    return value > best if mode == "max" else value < best


class Trainer:
    """Train one method on one dataset; see the module docstring for the out directory.

    Args:
        method: registered name or spec.
        dataset: the training dataset (validated by its reader).
        train: the trainer's settings. config: the method's config (its dataclass).
        checkpoint: a loaded "last" checkpoint to continue from (see :meth:`resume`).
        on_progress: called as (done, total, message) at every log step.
    """

    def __init__(
        self,
        method: str | MethodSpec,
        dataset: Dataset,
        train: TrainConfig,
        config: Any,
        *,
        checkpoint: dict[str, Any] | None = None,
        on_progress: ProgressFn | None = None,
    ) -> None:
        self.spec = get_method(method) if isinstance(method, str) else method
        self.dataset = dataset
        self.config = config
        self.on_progress = on_progress
        train = resolve_optimiser(train, self.spec)
        self.train_config = train
        self.out = Path(train.out)
        if train.threads:
            torch.set_num_threads(train.threads)
        # Under torchrun (WORLD_SIZE > 1): one rank of a data-parallel job; else rank 0 of 1.
        self.dist = distributed.context()
        self.device = self.dist.device(resolve_device(train.device))
        if checkpoint is not None:
            saved = int(checkpoint.get("distributed", {}).get("world_size", 1))
            if saved != self.dist.world_size:
                raise TrainingError(
                    f"{self.out / LAST}: was trained by {saved} process(es) with batch "
                    f"{train.batch_size} each; resume it with as many (torchrun "
                    f"--nproc-per-node {saved}), not {self.dist.world_size}"
                )
        if self.dist.enabled:
            self.dist.init(self.device)
        if self.device.type == "cuda":
            # cuDNN's autotuner may pick different (and non-deterministic) kernels per run, which
            # would break exact resume; plain PyTorch ops are deterministic on CUDA otherwise,
            # up to atomics in scatter-style kernels that some methods use.
            torch.backends.cudnn.benchmark = False
            torch.backends.cudnn.deterministic = True

        if checkpoint is None:
            seed_everything(train.seed)
        # Inputs first: every file the method declares it reads, for the train and val splits,
        # so a bad dataset fails (naming the file) before the out directory exists.
        from core.evaluate import check_inputs

        ids = dataset.split("train") + (dataset.split("val") if dataset.has_split("val") else [])
        check_inputs(
            [dataset.instance(i) for i in ids], self.spec.train_inputs, f"{self.spec.name} training"
        )
        self.datasets = self.spec.build_datasets(dataset, config, train)
        if len(self.datasets["train"]) == 0:
            raise TrainingError(f"{dataset.root}: the train split holds no instances")
        self.val_set = self.datasets.get("val")
        if self.val_set is not None and len(self.val_set) == 0:
            self.val_set = None
        self.model = self.spec.build_model(config).to(self.device)
        if self.dist.enabled:
            self.model = distributed.convert_batchnorm(self.model)
        self.optimizer = build_optimizer(self.model.parameters(), train)
        self.iteration = 0
        self.elapsed = 0.0
        self.best: dict[str, Any] = {
            "metric": self.spec.val_metric,
            "mode": self.spec.val_mode,
            "value": None,
            "iteration": None,
        }
        self._acc: dict[str, Any] = {"n": 0, "sums": {}}
        if checkpoint is not None:
            self._restore(checkpoint)

    # ------------------------------------------------------------------------------------------
    # Construction from a checkpoint

    @classmethod
    def resume(
        cls,
        path: str | os.PathLike[str],
        dataset: Dataset,
        overrides: dict[str, Any] | None = None,
        method: str | None = None,
        on_progress: ProgressFn | None = None,
        checkpoint: dict[str, Any] | None = None,
    ) -> Trainer:
        """A trainer continuing the "last" checkpoint at ``path``.

        overrides: new values of :data:`RUNTIME_FIELDS` (e.g. more iterations, another device);
        other keys are an error, because changing them mid-run would make the result depend on
        where the run was interrupted. checkpoint: the already loaded document of ``path``.
        """
        doc = (
            checkpoint
            if checkpoint is not None
            else load_checkpoint(path, method=method, require_kind="last")
        )
        spec = get_method(doc["method"])
        train_dict = dict(doc["train_config"])
        for key, value in (overrides or {}).items():
            if key not in RUNTIME_FIELDS:
                raise CheckpointError(
                    path, f"{key!r} cannot change when resuming (only {RUNTIME_FIELDS})"
                )
            train_dict[key] = value
        train = config_from_dict(TrainConfig, train_dict, f"{path} train_config")
        config = config_from_dict(spec.config_cls, doc["method_config"], f"{path} method_config")
        if train.iterations < doc["iteration"]:
            raise CheckpointError(
                path, f"is at iteration {doc['iteration']}, beyond the {train.iterations} asked for"
            )
        return cls(spec, dataset, train, config, checkpoint=doc, on_progress=on_progress)

    def _restore(self, doc: dict[str, Any]) -> None:
        self.model.load_state_dict(doc["model"])
        self.optimizer.load_state_dict(doc["optimizer"])
        self.iteration = int(doc["iteration"])
        self.elapsed = float(doc.get("elapsed", 0.0))
        self.best = dict(doc["best"])
        self._acc = {
            "n": int(doc["log_accumulator"]["n"]),
            "sums": dict(doc["log_accumulator"]["sums"]),
        }
        ranks = doc.get("rng_ranks")
        set_rng_state(ranks[self.dist.rank] if self.dist.enabled and ranks else doc["rng"])

    # ------------------------------------------------------------------------------------------
    # Checkpoints and logs

    def state(self, kind: str = "last") -> dict[str, Any]:
        """The checkpoint dict of the current state (see :mod:`core.checkpoint`)."""
        doc: dict[str, Any] = {
            "kind": kind,
            "method": self.spec.name,
            "iteration": self.iteration,
            "elapsed": self.elapsed,
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "sampler": {
                "kind": "stream",
                "iteration": self.iteration,
                "batch_size": self.train_config.batch_size,
                "seed": self.train_config.seed,
            },
            "best": dict(self.best),
            "train_config": asdict(self.train_config),
            "method_config": config_to_dict(self.config),
            "dataset": {"root": str(self.dataset.root.resolve()), "seed": self.dataset.seed},
            "versions": versions(),
            "log_accumulator": {"n": self._acc["n"], "sums": dict(self._acc["sums"])},
        }
        if kind == "last":
            doc["optimizer"] = self.optimizer.state_dict()
            doc["rng"] = rng_state()
        if self.dist.enabled:
            doc["distributed"] = {
                "world_size": self.dist.world_size,
                "global_batch_size": self.dist.world_size * int(self.train_config.batch_size or 1),
            }
        return doc

    def _save_last(self) -> None:
        """The "last" checkpoint, by rank 0; under DDP with every rank's RNG state in it, and
        every rank waits until it is on disk."""
        doc_rng = self.dist.all_gather_object(rng_state()) if self.dist.enabled else None
        if self.dist.is_main:
            doc = self.state("last")
            if doc_rng is not None:
                doc["rng_ranks"] = doc_rng
            save_checkpoint(self.out / LAST, doc)
            self._plot()
        self.dist.barrier()

    def _prepare_out(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        log = self.out / LOG
        if self.iteration == 0 and (self.out / LAST).exists():
            raise TrainingError(
                f"{self.out / LAST}: a run already lives here; pass --resume to continue it "
                "or choose another --out"
            )
        # Temporaries of checkpoint saves that a kill cut short: on resume, and on a fresh start
        # too (an earlier run may have died during its first checkpoint).
        remove_stale_temporaries(self.out)
        if self.iteration == 0:
            atomic_write_bytes(log, b"")
        elif log.exists():
            # A run killed after its last checkpoint logged steps it will now redo: drop them.
            kept = [
                line
                for line in log.read_text().splitlines()
                if line.strip() and json.loads(line).get("iteration", 0) <= self.iteration
            ]
            atomic_write_bytes(log, "".join(f"{line}\n" for line in kept).encode())
        atomic_write_json(
            self.out / CONFIG,
            {
                "method": self.spec.name,
                "train_config": asdict(self.train_config),
                "method_config": config_to_dict(self.config),
                "dataset": str(self.dataset.root.resolve()),
                "versions": versions(),
            },
        )

    def _log(self, record: dict[str, Any]) -> None:
        with open(self.out / LOG, "a", encoding="utf-8") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")

    def _plot(self) -> None:
        from core.plots import training_curve

        with preserved_rng():
            training_curve(self.out / LOG, self.out / CURVE, self.spec.val_metric)

    # ------------------------------------------------------------------------------------------
    # Validation

    def validate(self) -> dict[str, float]:
        """The method's validation metrics on the val split (empty dict without one)."""
        if self.val_set is None:
            return {}
        was_training = self.model.training
        self.model.eval()
        try:
            with preserved_rng():
                metrics = self.spec.validate(self.model, self.val_set, self.config, self.device)
                self.spec.snapshot(
                    self.model, self.val_set, self.config, self.device, self.out, self.iteration
                )
        finally:
            self.model.train(was_training)
        return {k: float(v) for k, v in metrics.items()}

    # ------------------------------------------------------------------------------------------
    # The loop

    def fit(self) -> dict[str, Any]:
        """Train up to ``train.iterations``; returns a summary (iterations, best, paths, speed)."""
        if not self.dist.enabled:
            return self._fit()
        try:
            summary = self._fit()
        except Exception as e:
            if not distributed.is_lost_peer(e):
                raise
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise TrainingError(
                f"rank {self.dist.rank} of {self.dist.world_size}: lost the other training processes "
                f"at iteration {self.iteration + 1} ({first[:300]}); {self._resume_hint()}"
            ) from None
        self.dist.shutdown()
        return summary

    def _resume_hint(self) -> str:
        if (self.out / LAST).exists():
            return f"the checkpoint {self.out / LAST} resumes with --resume under the same torchrun command"
        return "no checkpoint was written yet; start the run again"

    def _prepare_out_all(self) -> None:
        """Rank 0 prepares the out directory; every rank raises its error, if any."""
        error = None
        if self.dist.is_main:
            try:
                self._prepare_out()
            except TrainingError as e:
                error = str(e)
                if not self.dist.enabled:
                    raise
        error = self.dist.broadcast_object(error)
        if error is not None:
            raise TrainingError(error)

    def _fit(self) -> dict[str, Any]:
        tc = self.train_config
        dist = self.dist
        self._prepare_out_all()
        start = self.iteration
        total = tc.iterations
        kill_at = os.environ.get(KILL_ENV)
        kill_at_it = int(kill_at) if kill_at else None
        stop = total
        if tc.max_seconds is not None and self.elapsed >= tc.max_seconds:
            stop = start  # the budget was spent before this session
        # Under DDP every rank draws the global batch (world x batch_size) one process would and
        # keeps its slice of it.
        sampler: Any = StreamBatchSampler(
            len(self.datasets["train"]),
            int(tc.batch_size or 1) * dist.world_size,
            tc.seed,
            start,
            stop,
        )
        if dist.enabled:
            sampler = distributed.ShardedBatchSampler(sampler, dist.rank, dist.world_size)
            step_model: Any = torch.nn.parallel.DistributedDataParallel(
                distributed.StepModule(self.model, self.spec.training_step),
                device_ids=[self.device] if self.device.type == "cuda" else None,
            )
        # A DataLoader without its own generator draws its worker base seed from the global
        # torch RNG, which would make a resumed run's RNG stream differ from an uninterrupted one.
        loader = DataLoader(
            self.datasets["train"],
            batch_sampler=sampler,
            num_workers=tc.num_workers,
            generator=torch.Generator().manual_seed(tc.seed),
        )
        from tqdm import tqdm

        bar = tqdm(
            total=total,
            initial=start,
            disable=not (tc.progress_bar and dist.is_main),
            file=sys.stderr,
            desc=f"train {self.spec.name}",
            dynamic_ncols=True,
        )
        session_start = time.perf_counter()
        elapsed0 = self.elapsed
        self.model.train()
        try:
            for batch in loader:
                batch = to_device(batch, self.device)
                if dist.enabled:
                    loss, stats = step_model(batch)
                    global_loss, stats = self._global_stats(loss, stats)
                else:
                    loss, stats = self.spec.training_step(self.model, batch)
                    global_loss = loss
                if not torch.isfinite(global_loss):
                    raise TrainingError(
                        f"the loss became {float(global_loss.detach())} at iteration {self.iteration + 1}; "
                        "lower --lr or check the dataset"
                    )
                for group in self.optimizer.param_groups:
                    group["lr"] = lr_at(tc, self.iteration)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if tc.grad_clip:
                    torch.nn.utils.clip_grad_norm_(self.model.parameters(), tc.grad_clip)
                self.optimizer.step()
                self.iteration += 1
                it = self.iteration
                self.elapsed = elapsed0 + time.perf_counter() - session_start
                self._accumulate({"loss": float(global_loss.detach()), **stats})
                bar.update(1)
                out_of_time = tc.max_seconds is not None and self.elapsed >= tc.max_seconds
                if dist.enabled and tc.max_seconds is not None:  # every rank stops together
                    flag = torch.tensor([float(out_of_time)], device=self.device)
                    out_of_time = bool(dist.all_reduce(flag, "max").item() > 0)
                last = it == total or out_of_time
                record: dict[str, Any] | None = None
                if (tc.log_every and it % tc.log_every == 0) or last:
                    record = self._flush_accumulator()
                if self.val_set is not None and (
                    (tc.validate_every and it % tc.validate_every == 0) or last
                ):
                    record = record if record is not None else self._flush_accumulator()
                    if dist.is_main:  # the other ranks wait at the barrier below
                        metrics = self.validate()
                        record.update({f"val_{k}": v for k, v in metrics.items()})
                        value = metrics.get(self.spec.val_metric)
                        if value is not None and _better(
                            value, self.best["value"], self.spec.val_mode
                        ):
                            self.best.update(value=value, iteration=it)
                            save_checkpoint(self.out / BEST, self.state("best"))
                    dist.barrier()
                if record is not None and dist.is_main:
                    self._log(record)
                    bar.set_postfix(loss=f"{record['loss']:.4g}")
                    if self.on_progress is not None:
                        self.on_progress(it, total, self._message(record))
                if (tc.checkpoint_every and it % tc.checkpoint_every == 0) or last:
                    self._save_last()
                    if kill_at_it == it and dist.rank == int(os.environ.get(KILL_RANK_ENV, "0")):
                        os.kill(os.getpid(), signal.SIGKILL)
                if out_of_time:
                    break
        finally:
            bar.close()
        self.best = dist.broadcast_object(self.best)  # rank 0 validated: every rank reports it
        if (
            start == stop and dist.is_main
        ):  # nothing to do (resumed a finished run): still leave a curve
            self._plot()
        session = time.perf_counter() - session_start
        return {
            "method": self.spec.name,
            "iterations": self.iteration,
            "best": dict(self.best),
            "checkpoint": str(self.out / LAST),
            "best_checkpoint": str(self.out / BEST) if (self.out / BEST).exists() else None,
            "seconds": session,
            "iterations_per_second": (self.iteration - start) / session if session > 0 else 0.0,
        }

    def _global_stats(
        self, loss: torch.Tensor, stats: dict[str, float]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss and stats averaged over the ranks (one all-reduce): the global batch's loss,
        as one process would log it (ratio stats such as IoU: the mean of the ranks')."""
        keys = sorted(stats)
        packed = torch.tensor(
            [float(loss.detach()), *(float(stats[k]) for k in keys)],
            dtype=torch.float64,
            device=self.device,
        )
        self.dist.all_reduce(packed)
        packed /= self.dist.world_size
        values = packed.tolist()
        return torch.tensor(values[0]), dict(zip(keys, values[1:], strict=True))

    def _accumulate(self, stats: dict[str, float]) -> None:
        self._acc["n"] += 1
        for k, v in stats.items():
            self._acc["sums"][k] = self._acc["sums"].get(k, 0.0) + float(v)

    def _flush_accumulator(self) -> dict[str, Any]:
        n = max(1, self._acc["n"])
        record = {k: v / n for k, v in self._acc["sums"].items()}
        record.update(
            iteration=self.iteration,
            lr=float(self.optimizer.param_groups[0]["lr"]),
            time=round(self.elapsed, 3),
        )
        self._acc = {"n": 0, "sums": {}}
        return record

    def _message(self, record: dict[str, Any]) -> str:
        msg = f"loss {record['loss']:.4g}"
        key = f"val_{self.spec.val_metric}"
        if key in record:
            msg += f" {key} {record[key]:.4g}"
        return msg


# ----------------------------------------------------------------------------------------------
# Loading a trained model


@dataclass
class TrainedModel:
    """A model restored from a checkpoint, in eval mode on ``device``."""

    spec: MethodSpec
    model: torch.nn.Module | None  # None for a method that needs no training
    config: Any
    checkpoint: dict[str, Any]
    path: Path | None  # None for a method that needs no training
    device: torch.device


def untrained(method: str, device: str = "auto") -> TrainedModel:
    """A method that needs no training (``MethodSpec.needs_training`` False) ready to
    reconstruct: no model, its default config, an empty checkpoint record."""
    from core.registry import RegistryError

    spec = get_method(method)
    if spec.needs_training:
        raise RegistryError(
            f"method {method!r} needs a trained model: give --checkpoint or --model"
        )
    doc: dict[str, Any] = {"iteration": 0, "train_config": {}, "method": spec.name}
    return TrainedModel(spec, None, spec.config_cls(), doc, None, resolve_device(device))  # type: ignore[arg-type]


def load_trained(
    path: str | os.PathLike[str], device: str = "auto", method: str | None = None
) -> TrainedModel:
    """Load a "last" or "best" checkpoint for inference; errors name the file."""
    path = Path(path)
    doc = load_checkpoint(path, method=method)
    from core.registry import RegistryError

    try:
        spec = get_method(doc["method"])
    except RegistryError as e:
        raise CheckpointError(path, str(e)) from None
    config = config_from_dict(spec.config_cls, doc["method_config"], f"{path} method_config")
    dev = resolve_device(device)
    model = spec.build_model(config)
    try:
        model.load_state_dict(doc["model"])
    except RuntimeError as e:
        raise CheckpointError(path, f"weights do not fit the {spec.name} model ({e})") from None
    model.to(dev).eval()
    return TrainedModel(spec, model, config, doc, path, dev)
