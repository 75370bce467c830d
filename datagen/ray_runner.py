"""Rendering on a Ray cluster: each shard of the run is one Ray task driving one worker process.

``python -m datagen render OUT ... --ray [ADDRESS]`` plans the instances as every run does
(:mod:`datagen.planning`: ids, seeds, resume), splits what is left into shards with
:func:`datagen.planning.shard`, and submits one task per shard. A task runs the existing
:class:`datagen.workers.WorkerPool` with one worker (one Blender process, replaced after
``restart_every`` instances as locally) and declares ``cpus_per_task`` CPUs (and optionally
GPUs) to Ray, so Ray places as many Blenders on a node as its resources allow.

- The dataset folder must be one path that every node sees (a shared file system): the workers
  write each instance there with the same atomic rename as a local run.
- Tasks report to the driver through a Ray queue: worker hellos, one event per view (the
  driver's progress bar and ``NS_PROGRESS`` lines) and each instance's reply; the driver alone
  writes the manifest, from those replies, exactly as :mod:`datagen.coordinator` does for local
  workers. The files, and therefore the hashes, are the worker's, so a Ray run equals a local run
  with the same seed file for file.
- A task whose Blender process dies (kill -9, OOM killer, segfault) raises, and Ray runs it again
  (``max_retries``); so does Ray itself when the task's node goes away. A retry skips the instances
  whose directory exists (complete: an instance only appears by an atomic rename) and the killed
  instance's ``.tmp-*`` sibling is removed by the driver at the end of the run, so nothing is
  duplicated or half-written. A task that fails every try leaves its unreported instances
  "failed" in the manifest; the next run retries them, as after any failure.

No address: a Ray instance is started for the run on this machine (127.0.0.1 only, no
dashboard, ``workers * cpus_per_task`` CPUs) and shut down after it. ``ray`` is imported here
only when a run asks for it, so nothing else in datagen needs it.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import PipelineError
from .planning import PlannedInstance, shard

#: ``--ray`` without an address.
LOCAL = "local"
#: Ray tries of a task after its first (a killed Blender, a lost node).
MAX_RETRIES = 3
#: Driver poll interval for task events (seconds).
POLL_S = 0.2
#: Tasks send their per-view events at most this often (seconds), in one batch.
FLUSH_S = 0.5


class WorkerCrashed(RuntimeError):
    """The Blender process of a task died while rendering (Ray retries the task)."""


@dataclass
class RayOptions:
    """address: ``"local"`` (a Ray started for the run) or a cluster address (``auto``,
    ``HOST:PORT``, ``ray://HOST:10001``). instances_per_task: shard size (0: the run's
    ``restart_every``, at least enough tasks to fill the CPUs). cpus_per_task / gpus_per_task:
    what each task (one Blender) declares."""

    address: str = LOCAL
    instances_per_task: int = 0
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0


def plan_tasks(
    todo: list[PlannedInstance], slots: int, per_task: int
) -> list[list[PlannedInstance]]:
    """The shards of ``todo``, one per task: ``planning.shard(todo, i, N)`` for i = 1..N, with
    N = max(ceil(len / per_task), min(len, slots)) (every slot busy, no task over per_task)."""
    if not todo:
        return []
    n = max(math.ceil(len(todo) / max(1, per_task)), min(len(todo), max(1, slots)))
    return [shard(todo, i, n) for i in range(1, n + 1)]


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise PipelineError(
            "--ray needs the ray package (pip install -r requirements/main.txt)"
        ) from None
    return ray


def render_shard(
    out: str,
    job_for: Callable[[PlannedInstance], dict[str, Any]],
    instances: list[PlannedInstance],
    events: Any,
    restart_every: int,
    worker_python: str | None,
    device: str = "cpu",
) -> dict[str, Any]:
    """The body of one task: render ``instances`` with one worker process, putting
    ``("hello", msg)``, ``("view", id)`` and ``("reply", instance, msg)`` on ``events``.
    Raises :class:`WorkerCrashed` when the worker dies mid-instance (the task is retried)."""
    from .workers import WorkerPool

    t0, start = time.monotonic(), time.time()  # wall clock: the driver compares tasks' spans
    root = Path(out)
    todo = [p for p in instances if not (root / p.class_name / p.id.split("/")[1]).is_dir()]
    buffer: list[tuple[Any, ...]] = []
    last = [time.monotonic()]

    def flush() -> None:
        if buffer:
            events.put_nowait_batch(list(buffer))
            buffer.clear()
        last[0] = time.monotonic()

    def put(event: tuple[Any, ...]) -> None:
        # Views are sent in batches (one queue call per FLUSH_S); everything else at once.
        buffer.append(event)
        if event[0] != "view" or time.monotonic() - last[0] >= FLUSH_S:
            flush()

    crashed: list[str] = []

    def on_reply(inst: PlannedInstance, msg: dict[str, Any]) -> None:
        if msg.get("crashed"):
            crashed.append(f"{inst.id}: {msg.get('error')}")
            put(("crash", crashed[-1]))
            raise WorkerCrashed(crashed[-1])
        put(("reply", inst, msg))

    pool = WorkerPool(
        1,
        restart_every=restart_every,
        python=worker_python,
        on_hello=lambda msg: put(("hello", msg)),
        on_view=lambda inst_id: put(("view", inst_id)),
        on_reply=on_reply,
        device=device,
    )
    try:
        pool.run(todo, job_for)
    finally:
        try:
            pool.stop()
        finally:
            flush()
    return {
        "starts": pool.starts,
        "rendered": len(todo),
        "pid": os.getpid(),
        "body_s": time.monotonic() - t0,
        "span": (start, time.time()),
    }


def render_with_ray(
    out: Path,
    todo: list[PlannedInstance],
    job_for: Callable[[PlannedInstance], dict[str, Any]],
    options: RayOptions,
    *,
    workers: int,
    restart_every: int,
    worker_python: str | None,
    device: str = "cpu",
    on_hello: Callable[[dict[str, Any]], None],
    on_view: Callable[[str], None],
    on_reply: Callable[[PlannedInstance, dict[str, Any]], None],
    on_note: Callable[[str], None] = lambda text: None,
) -> dict[str, Any]:
    """Render ``todo`` on Ray; the callbacks are the coordinator's, called on the driver.
    Returns ``{"address", "tasks", "crashes", "worker_starts", "nodes", "node_addresses",
    "gpus_per_task", "init_s", "task_body_s"}`` (crashes: tries of tasks that lost their
    Blender process, each retried by Ray; init_s: seconds to start or join Ray; task_body_s:
    seconds the successful tasks spent in their own body, Blender's start included, summed;
    task_busy_s: the seconds in which at least one task body ran: the run's wall time less
    init_s and task_busy_s is what Ray itself cost the run)."""
    ray = _import_ray()
    started = False
    t0 = time.monotonic()
    if not ray.is_initialized():
        if options.address == LOCAL:
            ray.init(
                num_cpus=max(1, math.ceil(workers * options.cpus_per_task)),
                # GPUs only when the run may render on them (None: Ray counts them).
                num_gpus=0 if device == "cpu" and not options.gpus_per_task else None,
                include_dashboard=False,
                _node_ip_address="127.0.0.1",
                log_to_driver=False,
                configure_logging=False,
                runtime_env={"env_vars": {"PYTHONPATH": _pythonpath()}},
            )
        else:
            extra = {}
            host = options.address.split("://")[-1].rsplit(":", 1)[0]
            if host in ("127.0.0.1", "localhost"):  # a cluster on this machine's loopback
                extra["_node_ip_address"] = "127.0.0.1"
            ray.init(
                address=options.address,
                log_to_driver=False,
                configure_logging=False,
                runtime_env={"env_vars": {"PYTHONPATH": _pythonpath()}},
                **extra,
            )
        started = True
    from ray.util.queue import Queue

    refs: dict[Any, list[PlannedInstance]] = {}
    stats = {
        "address": options.address,
        "tasks": 0,
        "crashes": 0,
        "worker_starts": 0,
        "nodes": sum(1 for n in ray.nodes() if n.get("Alive")),
        "node_addresses": sorted({n["NodeManagerAddress"] for n in ray.nodes() if n.get("Alive")}),
        "init_s": round(time.monotonic() - t0, 3),
        "task_body_s": 0.0,
    }
    spans: list[tuple[float, float]] = []
    try:
        cpus = float(ray.cluster_resources().get("CPU", 1))
        slots = max(1, int(cpus // max(options.cpus_per_task, 1e-9)))
        per_task = options.instances_per_task or restart_every or len(todo)
        tasks = plan_tasks(todo, slots, per_task)
        stats["tasks"] = len(tasks)
        events = Queue(actor_options={"num_cpus": 0})
        if device == "gpu" and ray.cluster_resources().get("GPU", 0) < 1:
            raise PipelineError(
                f"--device gpu: the Ray cluster at {options.address} has no GPU resources"
            )
        gpus = options.gpus_per_task
        if device == "gpu" or (device == "auto" and ray.cluster_resources().get("GPU", 0) >= 1):
            # One Blender per GPU: Ray gives each such task its own CUDA_VISIBLE_DEVICES.
            gpus = max(gpus, 1.0)
        stats["gpus_per_task"] = gpus
        remote = ray.remote(render_shard).options(
            num_cpus=options.cpus_per_task,
            num_gpus=gpus,
            max_retries=MAX_RETRIES,
            retry_exceptions=[WorkerCrashed],
        )
        reported: set[str] = set()
        for part in tasks:
            ref = remote.remote(
                str(out), job_for, part, events, restart_every, worker_python, device
            )
            refs[ref] = part

        def drain() -> None:
            while True:
                batch = events.get_nowait_batch(events.qsize()) if events.qsize() else []
                if not batch:
                    return
                for kind, *rest in batch:
                    if kind == "hello":
                        on_hello(rest[0])
                        stats["worker_starts"] += 1
                    elif kind == "view":
                        on_view(rest[0])
                    elif kind == "crash":
                        stats["crashes"] += 1
                        on_note(f"warning: a Blender worker died ({rest[0]}); Ray retries its task")
                    elif kind == "reply" and rest[0].id not in reported:
                        reported.add(rest[0].id)
                        on_reply(rest[0], rest[1])

        while refs:
            drain()
            ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=POLL_S)
            if not ready:
                continue
            drain()  # a task's events are queued before it returns
            for ref in ready:
                part = refs.pop(ref)
                try:
                    result = ray.get(ref)
                    stats["task_body_s"] += result["body_s"]
                    spans.append(tuple(result["span"]))
                except Exception as e:  # every try failed (crashes, a lost node)
                    text = str(e).strip().splitlines()
                    error = f"ray task failed after {MAX_RETRIES + 1} tries: {text[-1] if text else type(e).__name__}"
                    for inst in part:
                        if inst.id not in reported and not _complete(out, inst):
                            reported.add(inst.id)
                            on_reply(
                                inst,
                                {
                                    "type": "error",
                                    "error": error,
                                    "traceback": "\n".join(text[-40:]),
                                },
                            )
        drain()
    finally:
        if refs:  # interrupted: stop every task (their Blenders die with them)
            for ref in refs:
                with contextlib.suppress(Exception):  # best effort on the way out
                    ray.cancel(ref, force=True)
            time.sleep(0.5)
        if started:
            ray.shutdown()
    stats["task_body_s"] = round(stats["task_body_s"], 3)
    stats["task_busy_s"] = round(_union_length(spans), 3)
    return stats


def _union_length(spans: list[tuple[float, float]]) -> float:
    """Seconds covered by at least one of the (start, end) spans."""
    total, reach = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > reach:
            total += b - max(a, reach)
            reach = b
    return total


def _complete(out: Path, inst: PlannedInstance) -> bool:
    return (out / inst.class_name / inst.id.split("/")[1]).is_dir()


def _pythonpath() -> str:
    from .workers import package_root

    parts = [str(package_root())]
    if os.environ.get("PYTHONPATH"):
        parts.append(os.environ["PYTHONPATH"])
    return os.pathsep.join(parts)
