"""The render coordinator: one run of a job into a dataset folder (bpy-free).

``render_dataset(out, job, options)`` renders the instances of ``job`` (a
:class:`~datagen.settings.JobSpec`) into the dataset folder ``out``:

1. **Plan.** Every instance gets an id ``"<class>/<index:06d>"`` and a seed
   (:mod:`datagen.planning`); ``--shard i/N`` keeps every N-th of the sorted plan.
2. **Resume.** Leftover ``.tmp-*`` directories of killed runs are deleted; an instance whose
   directory exists is complete (it only appears through an atomic rename) and is skipped. If the
   coordinator died between that rename and the manifest write, the instance's manifest record is
   rebuilt from its directory (:mod:`datagen.manifest`). An existing dataset whose seed or
   render settings differ from the requested ones is refused (:class:`PipelineError`) before
   anything is written, so nothing the user had is lost.
3. **Render.** Instances go to W worker *subprocesses* (:mod:`datagen.workers`), each replaced
   after ``restart_every`` instances. Inside Blender's own Python (``datagen/blender/entry.py``)
   the current process renders in-process instead, since there may be no other interpreter with
   bpy. The coordinator itself never imports bpy.
4. **Record.** After each instance the manifest (``manifest.json``) is rewritten atomically, under
   a file lock so shards rendering into one folder at the same time merge their records; the
   splits are written at the end (and after an interruption, for what is complete).

Ctrl-C / SIGTERM stop the workers, keep every complete instance, leave no half-written one and
leave the manifest consistent with the directories; :attr:`RunSummary.interrupted` is then set and
the CLI exits with 130 (143 for SIGTERM). Temporary folders outside the dataset are named after
their owner's pid (:mod:`datagen.scratch`); a run's start removes those whose owner is gone.

Progress goes to ``options.stream``: a tqdm bar on a terminal, one line per instance otherwise,
the add-on's protocol lines (:mod:`datagen.progress`) when it asks for them, or nothing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from . import __version__
from .dataset import MANIFEST, assign_splits, new_manifest, write_splits
from .errors import PipelineError
from .manifest import (
    RUN_LOCK,
    FileLock,
    ManifestStore,
    check_compatible,
    cleanup_temporaries,
    count_views,
    open_existing,
    reconcile,
    remove_empty_dataset,
    shard_lock_name,
)
from .planning import PlannedInstance, plan, shard
from .progress import progress_line, protocol_requested
from .scratch import sweep_stale_scratch
from .settings import JobSpec
from .worker_protocol import job_message
from .workers import WorkerPool

# ----------------------------------------------------------------------------------------------
# Options and summary


@dataclass
class RunOptions:
    """How to run a job (nothing here changes what is rendered)."""

    workers: int = 1
    shard: tuple[int, int] | None = None  # (i, N), 1-based
    restart_every: int = 50  # instances per worker process; 0 = never restart
    progress: str = (
        "auto"  # "auto" (bar on a terminal, lines otherwise), "bar", "lines", "protocol", "none"
    )
    in_process: bool = False  # render in this process (inside Blender's own Python)
    worker_python: str | None = None  # interpreter with bpy for the workers (default: this one)
    stream: IO[str] | None = None  # where progress and warnings go (default sys.stderr)
    ray: Any = None  # a datagen.ray_runner.RayOptions: render the shards as Ray tasks
    device: str = "cpu"  # Cycles device: "cpu", "gpu" (an error without one) or "auto"


@dataclass
class RunSummary:
    out: Path
    planned: int = 0  # instances in this shard of the job
    skipped: int = 0  # already complete before this run
    recovered: int = 0  # complete directories whose manifest record was rebuilt
    rendered: int = 0
    views: int = 0  # views rendered by this run
    failed: dict[str, str] = field(default_factory=dict)  # id -> one-line error
    wall_s: float = 0.0
    peak_worker_rss_mb: float | None = None
    worker_starts: int = 0  # worker processes started (periodic restarts and crashes included)
    ray: dict[str, Any] | None = None  # a Ray run: tasks, crashes retried, worker starts, nodes
    devices: set[str] = field(default_factory=set)  # Cycles devices the workers rendered on
    blender_version: str | None = None
    interrupted: int | None = None  # the signal number when stopped by SIGINT / SIGTERM
    warnings: list[str] = field(default_factory=list)

    @property
    def views_per_s(self) -> float:
        return self.views / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def complete(self) -> int:
        return self.skipped + self.rendered

    def line(self) -> str:
        mem = (
            f", peak worker memory {self.peak_worker_rss_mb:.0f} MB"
            if self.peak_worker_rss_mb
            else ""
        )
        failed = f", {len(self.failed)} failed" if self.failed else ""
        return (
            f"{self.out}: {self.complete}/{self.planned} instances complete "
            f"({self.rendered} rendered now, {self.skipped} already there{failed}); "
            f"{self.views} views in {self.wall_s:.1f} s = {self.views_per_s:.2f} views/s{mem}"
        )


# ----------------------------------------------------------------------------------------------
# Progress display


class _ProgressDisplay:
    """A tqdm bar over instances on a terminal; one line per instance otherwise (the add-on's
    protocol lines when it asks for them); or nothing."""

    def __init__(self, mode: str, total: int, initial: int, stream: IO[str]) -> None:
        self.mode = mode
        self.total = total
        self.count = initial
        self.stream = stream
        self.views = 0
        self._live: dict[str, int] = {}
        self.t0 = time.monotonic()
        self.bar = None
        if mode == "protocol":
            print(progress_line(initial, total, "render"), file=stream, flush=True)
        if mode == "bar":
            try:
                from tqdm import tqdm
            except ImportError:  # Blender's bundled Python has no tqdm
                self.mode = "lines"
                return
            self.bar = tqdm(
                total=total,
                initial=initial,
                unit="inst",
                file=stream,
                dynamic_ncols=True,
                desc="render",
            )

    def views_per_s(self) -> float:
        dt = time.monotonic() - self.t0
        return self.views / dt if dt > 0 else 0.0

    def view_done(self, inst_id: str) -> None:
        """One more view of an instance in flight (so views/s moves between instances)."""
        self._live[inst_id] = self._live.get(inst_id, 0) + 1
        self.views += 1
        if self.bar is not None:
            self.bar.set_postfix_str(f"{self.views_per_s():.1f} views/s")

    def advance(self, inst_id: str, status: str, views: int) -> None:
        self.count += 1
        self.views += max(0, views - self._live.pop(inst_id, 0))
        if self.bar is not None:
            self.bar.set_postfix_str(f"{self.views_per_s():.1f} views/s", refresh=False)
            self.bar.update(1)
        elif self.mode == "protocol":
            print(
                progress_line(
                    self.count, self.total, f"{inst_id} {status}, {self.views_per_s():.1f} views/s"
                ),
                file=self.stream,
                flush=True,
            )
        elif self.mode == "lines":
            print(
                f"[{self.count}/{self.total}] {inst_id} {status} ({self.views_per_s():.1f} views/s)",
                file=self.stream,
                flush=True,
            )

    def note(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ----------------------------------------------------------------------------------------------
# The run


class _Interrupted(BaseException):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def render_dataset(
    out: str | os.PathLike[str],
    job: JobSpec,
    options: RunOptions | None = None,
    *,
    run_job: Callable[..., dict[str, Any]] | None = None,
) -> RunSummary:
    """Render (or resume) ``job`` into the dataset folder ``out``; see the module docstring.

    ``run_job(job_message, progress=callback)`` replaces the in-process renderer
    (``datagen.blender.worker.run_job``) when ``options.in_process`` is set. Raises
    :class:`PipelineError` / :class:`DatasetError` for expected problems (with nothing written),
    and returns a :class:`RunSummary` otherwise, also when interrupted (``summary.interrupted``).
    """
    options = options or RunOptions()
    stream = options.stream or sys.stderr
    out = Path(out)
    t0 = time.monotonic()
    if options.workers < 1:
        raise PipelineError("--workers must be at least 1")
    # Leftovers of killed runs outside any dataset (render scratch, Blender's session folders).
    sweep_stale_scratch()
    everything = plan(job)
    mine = shard(everything, *options.shard) if options.shard else everything
    existing, warnings = open_existing(out, job)

    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    run_lock = FileLock(out / RUN_LOCK)
    shard_lock: FileLock | None = None
    # Unsharded runs own the whole folder; shards share it but each shard runs once at a time.
    if not run_lock.acquire(shared=options.shard is not None, blocking=False):
        raise PipelineError(
            f"{out}: another datagen render is writing this dataset; wait for it to finish "
            "(shards of one job may run at the same time, but not beside an unsharded run)"
        )
    try:
        if options.shard is not None:
            i, n = options.shard
            shard_lock = FileLock(out / shard_lock_name(i, n))
            if not shard_lock.acquire(blocking=False):
                raise PipelineError(
                    f"{out}: shard {i}/{n} is already being rendered by another process"
                )
        return _run(
            out, job, options, stream, mine, existing, warnings, options.shard is None, t0, run_job
        )
    finally:
        if shard_lock is not None:
            shard_lock.release()
        run_lock.release()
        # Only an unsharded run held the folder alone; a shard leaves the (hidden) lock files,
        # which a concurrent shard may be holding.
        if options.shard is None and not (out / MANIFEST).exists():
            remove_empty_dataset(out, created)


def _run(
    out: Path,
    job: JobSpec,
    options: RunOptions,
    stream: IO[str],
    mine: list[PlannedInstance],
    existing: dict[str, Any] | None,
    warnings: list[str],
    owns_folder: bool,
    t0: float,
    run_job: Callable[..., dict[str, Any]] | None,
) -> RunSummary:
    summary = RunSummary(out=out, planned=len(mine), warnings=list(warnings))
    for w in warnings:
        print(f"warning: {w}", file=stream)
    # The job's classes, not just this shard's, so every shard records the same list.
    classes = sorted(
        {p.class_name for p in plan(job)} | set(existing["classes"] if existing else [])
    )
    base = existing or new_manifest(
        seed=job.seed,
        settings=job.settings.to_dict(),
        classes=classes,
        generator_version=__version__,
        blender_version=None,
        extra={"runs": []},
    )
    store = ManifestStore(out, base, check=lambda doc: check_compatible(doc, out / MANIFEST, job))
    with store.lock.held():
        cleanup_temporaries(out, mine, owns_folder)

    # Resume: what is already there, and records lost between a rename and a manifest write.
    todo, recovered = reconcile(out, mine, store)
    summary.skipped = len(mine) - len(todo)
    summary.recovered = len(recovered)
    store.classes = set(classes)
    if existing is not None:
        with store.locked() as doc:
            doc["instances"].update(recovered)
            summary.blender_version = doc.get("blender_version")
    # A new dataset's manifest is first written once a worker is up (its hello names the
    # Blender version), so a run that cannot start leaves no dataset behind.

    mode = options.progress
    if mode == "auto":
        if protocol_requested():
            mode = "protocol"
        else:
            mode = "bar" if getattr(stream, "isatty", lambda: False)() else "lines"
    progress = _ProgressDisplay(mode, len(mine), summary.skipped, stream)
    peaks: list[float] = []
    interrupted: int | None = None
    old_handlers = _install_signal_handlers()
    try:
        if todo:
            if options.in_process:
                _render_in_process(out, job, todo, store, summary, progress, peaks, run_job)
            elif options.ray is not None:
                _render_with_ray(out, job, options, todo, store, summary, progress, peaks)
            else:
                _render_with_workers(out, job, options, todo, store, summary, progress, peaks)
    except (KeyboardInterrupt, _Interrupted) as e:
        interrupted = e.signum if isinstance(e, _Interrupted) else signal.SIGINT
    finally:
        # Cleanup must not be cut short by a second Ctrl-C: it is quick and bounded.
        _ignore_signals()
        try:
            progress.close()
            with store.lock.held():
                cleanup_temporaries(out, mine, False)  # what SIGKILLed workers left
            _, late = reconcile(out, mine, store)
            summary.recovered += len(late)
            summary.rendered += len(late)
            summary.wall_s = time.monotonic() - t0
            with contextlib.suppress(ValueError, OSError):
                import resource

                # Children that have been waited for (retired and finished workers).
                peaks.append(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0)
            summary.peak_worker_rss_mb = max(peaks) if peaks and max(peaks) > 0 else None
            summary.interrupted = interrupted
            # A new dataset where nothing was rendered or started stays unwritten.
            if existing is not None or late or store.path.exists():
                with store.locked() as doc:
                    doc["instances"].update(late)
                    if summary.blender_version and not doc.get("blender_version"):
                        doc["blender_version"] = summary.blender_version
                    doc.setdefault("runs", []).append(_run_entry(options, summary))
                    complete = sorted(
                        i for i, r in doc["instances"].items() if r.get("status") == "complete"
                    )
                    write_splits(out, assign_splits(complete, job.seed))
        finally:
            _restore_signal_handlers(old_handlers)
    return summary


def _run_entry(options: RunOptions, summary: RunSummary) -> dict[str, Any]:
    return {
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "shard": list(options.shard) if options.shard else None,
        "workers": 1 if options.in_process else options.workers,
        "worker_starts": summary.worker_starts,
        "in_process": options.in_process,
        "rendered": summary.rendered,
        "failed": sorted(summary.failed),
        "views": summary.views,
        "wall_s": round(summary.wall_s, 3),
        "views_per_s": round(summary.views_per_s, 3),
        "peak_worker_rss_mb": summary.peak_worker_rss_mb,
        "blender_version": summary.blender_version,
        "interrupted": bool(summary.interrupted),
        "device": options.device,
        "render_devices": sorted(summary.devices),
        **({"ray": summary.ray} if summary.ray is not None else {}),
    }


def _handle_result(
    inst: PlannedInstance,
    msg: dict[str, Any],
    store: ManifestStore,
    summary: RunSummary,
    progress: _ProgressDisplay,
    peaks: list[float],
) -> None:
    if msg.get("maxrss_mb"):
        peaks.append(float(msg["maxrss_mb"]))
    if msg.get("blender_version") and not summary.blender_version:
        summary.blender_version = msg["blender_version"]
    if msg.get("type") == "result":
        record = dict(msg["record"])
        record["seed"] = inst.seed
        record["status"] = "complete"
        store.set_records({inst.id: record})
        summary.rendered += 1
        views = count_views(record)
        summary.views += views
        progress.advance(inst.id, "complete", views)
    else:
        error = str(msg.get("error", "unknown error")).strip().splitlines() or ["unknown error"]
        store.set_records(
            {
                inst.id: {
                    "seed": inst.seed,
                    "status": "failed",
                    "error": error[-1],
                    "traceback": msg.get("traceback"),
                }
            }
        )
        summary.failed[inst.id] = error[-1]
        progress.advance(inst.id, "FAILED", 0)
        progress.note(f"warning: {inst.id} (seed {inst.seed}) failed: {error[-1]}")


def _render_in_process(
    out: Path,
    job: JobSpec,
    todo: list[PlannedInstance],
    store: ManifestStore,
    summary: RunSummary,
    progress: _ProgressDisplay,
    peaks: list[float],
    run_job: Callable[..., dict[str, Any]] | None,
) -> None:
    quiet: Callable[[], contextlib.AbstractContextManager[None]] = contextlib.nullcontext
    if run_job is None:
        from .blender.worker import blender_stdout_silenced, run_job

        quiet = blender_stdout_silenced
    for inst in todo:
        with quiet():
            msg = run_job(
                job_message(inst, out, job.settings),
                progress=lambda done, total, i=inst.id: progress.view_done(i),
            )
        _handle_result(inst, msg, store, summary, progress, peaks)


def _hello_handler(summary: RunSummary, store: ManifestStore) -> Callable[[dict[str, Any]], None]:
    """What a worker's hello tells the run: the Blender version (into the manifest, once) and the
    Cycles device it renders on."""

    def on_hello(msg: dict[str, Any]) -> None:
        if msg.get("device"):
            summary.devices.add(str(msg["device"]))
        if msg.get("blender_version") and not summary.blender_version:
            summary.blender_version = msg["blender_version"]
            with store.locked() as doc:
                doc["blender_version"] = doc.get("blender_version") or summary.blender_version

    return on_hello


def _render_with_workers(
    out: Path,
    job: JobSpec,
    options: RunOptions,
    todo: list[PlannedInstance],
    store: ManifestStore,
    summary: RunSummary,
    progress: _ProgressDisplay,
    peaks: list[float],
) -> None:
    on_hello = _hello_handler(summary, store)
    pool = WorkerPool(
        options.workers,
        restart_every=options.restart_every,
        python=options.worker_python,
        on_hello=on_hello,
        on_view=progress.view_done,
        on_reply=lambda inst, msg: _handle_result(inst, msg, store, summary, progress, peaks),
        device=options.device,
    )
    try:
        pool.run(todo, lambda inst: job_message(inst, out, job.settings))
    finally:
        _ignore_signals()  # a second Ctrl-C must not cut the (bounded) shutdown short
        try:
            pool.stop()
        finally:
            summary.worker_starts = pool.starts


def _render_with_ray(
    out: Path,
    job: JobSpec,
    options: RunOptions,
    todo: list[PlannedInstance],
    store: ManifestStore,
    summary: RunSummary,
    progress: _ProgressDisplay,
    peaks: list[float],
) -> None:
    from .ray_runner import render_with_ray

    on_hello = _hello_handler(summary, store)
    root = out.resolve()  # tasks may run in another working directory, or on another node
    settings = job.settings
    stats = render_with_ray(
        root,
        todo,
        lambda inst: job_message(inst, root, settings),
        options.ray,
        workers=options.workers,
        restart_every=options.restart_every,
        worker_python=options.worker_python,
        device=options.device,
        on_hello=on_hello,
        on_view=progress.view_done,
        on_reply=lambda inst, msg: _handle_result(inst, msg, store, summary, progress, peaks),
        on_note=progress.note,
    )
    summary.worker_starts = stats["worker_starts"]
    summary.ray = stats


# ----------------------------------------------------------------------------------------------
# Signals: SIGINT / SIGTERM end the rendering; the shutdown after it ignores them


def _raise_interrupted(signum: int, frame: Any) -> None:
    raise _Interrupted(signum)


def _install_signal_handlers() -> dict[int, Any] | None:
    if threading.current_thread() is not threading.main_thread():
        return None
    old = {signal.SIGINT: signal.getsignal(signal.SIGINT)}
    signal.signal(signal.SIGINT, _raise_interrupted)
    if hasattr(signal, "SIGTERM"):
        old[signal.SIGTERM] = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, _raise_interrupted)
    return old


def _ignore_signals() -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _restore_signal_handlers(old: dict[int, Any] | None) -> None:
    if old is None:
        return
    for sig, handler in old.items():
        signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
