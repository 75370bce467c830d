"""A rendering worker: ``python -m datagen.blender.worker`` (one Blender per process).

The coordinator (:mod:`datagen.workers`) starts W of these and replaces each after a number of
instances, because bpy is one Blender per process and leaks memory across many scenes.

Protocol (:mod:`datagen.worker_protocol`: one JSON object per line, every reply line prefixed with
:data:`~datagen.worker_protocol.PROTOCOL_PREFIX`):

- the worker first sends ``{"type": "hello", "pid", "blender_version", "versions"}``;
- each line on stdin is a job ``{"type": "job", "id", "class", "index", "seed", "out", "settings"}``;
  the worker renders it into a temporary sibling of ``out``, renames it into place
  (:func:`datagen.dataset.atomic_instance_dir`), sending ``{"type": "progress", "id", "done",
  "total"}`` after each view, and replies ``{"type": "result", "id", "record", "maxrss_mb", ...}``
  (``record["sha256"]`` covers every file of the instance) or ``{"type": "error", "id", "error",
  "traceback", ...}``;
- end of stdin: the worker exits with 0. SIGTERM: the instance being rendered is abandoned (its
  temporary directory removed) and the worker exits with 143.

Temporary files: the coordinator gives each worker a TMPDIR of its own
(``ns-worker-<coordinator pid>-*``), where Blender's session folder ``blender_*`` lands, and removes
it once the worker has exited, even by kill -9. The renderer's scratch folder
(``/dev/shm/ns-render-<worker pid>-*``) goes at exit (atexit: end of stdin, SIGTERM), or, after a
kill, when the coordinator sees the worker gone or the next render starts.

Replies go to a private duplicate of the original stdout, and file descriptor 1 is pointed at
stderr, so everything Blender itself prints (render logs, warnings) lands on stderr instead of
interleaving with the protocol.

``run_job`` is also what the in-process path (inside Blender, see ``entry.py``) calls directly.
Nothing here imports bpy at module import time; the renderer does, when it is first needed. Nor
does it import the coordinator: what both sides share is in :mod:`datagen.worker_protocol` and
:mod:`datagen.manifest`.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from ..dataset import atomic_instance_dir, is_instance_dir
from ..manifest import directory_sha256
from ..settings import RenderSettings
from ..worker_protocol import DEVICE_ENV, encode

RenderFn = Callable[..., dict[str, Any]]


def load_render_fn() -> RenderFn:
    """The function that renders one instance into a directory.

    ``DATAGEN_RENDER_FN="package.module:function"`` substitutes another function with the same
    signature (for debugging the pipeline without Blender); otherwise
    :func:`datagen.blender.render.render_instance`.
    """
    override = os.environ.get("DATAGEN_RENDER_FN")
    if override:
        import importlib

        module, _, name = override.partition(":")
        return getattr(importlib.import_module(module), name)
    from .render import render_instance

    return render_instance


def blender_version() -> str | None:
    bpy = sys.modules.get("bpy")
    return bpy.app.version_string if bpy is not None else None


def maxrss_mb() -> float | None:
    """Peak resident memory of this process so far, in MB (None where unavailable)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - Windows
        return None
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0  # bytes vs KB


def run_job(
    job: dict[str, Any],
    *,
    render: RenderFn | None = None,
    progress: Callable[..., None] | None = None,
) -> dict[str, Any]:
    """Render one job atomically into ``job["out"]``; return the reply message.

    Errors of the render (a shape that fails to build, a Blender error) become an ``error`` reply
    so one bad instance does not end a long run; KeyboardInterrupt and SystemExit propagate, after
    :func:`atomic_instance_dir` has removed the temporary directory.
    """
    t0 = time.perf_counter()
    reply: dict[str, Any]
    try:
        fn = render or load_render_fn()
        settings = RenderSettings.from_dict(job["settings"])
        with atomic_instance_dir(Path(job["out"]), is_instance_dir, "dataset instance") as tmp:
            kwargs: dict[str, Any] = {}
            if progress is not None:
                kwargs["progress"] = progress
            record = dict(fn(job["class"], int(job["seed"]), settings, tmp, **kwargs))
            # The manifest hashes every file (images too), keyed like the renderer's own block:
            # a full integrity check, and exactly what the coordinator recomputes when it
            # rebuilds a record from a directory (datagen.manifest.record_from_directory).
            record["sha256"] = {**record.get("sha256", {}), **directory_sha256(tmp)}
        reply = {"type": "result", "id": job["id"], "record": record}
    except Exception as e:
        reply = {
            "type": "error",
            "id": job["id"],
            "error": f"{type(e).__name__}: {e}",
            "traceback": traceback.format_exc(),
        }
    reply["wall_s"] = time.perf_counter() - t0
    reply["maxrss_mb"] = maxrss_mb()
    reply["blender_version"] = blender_version()
    return reply


@contextlib.contextmanager
def blender_stdout_silenced() -> Iterator[None]:
    """Point file descriptor 1 at the null device for the duration.

    For in-process rendering: Blender prints dozens of ``Fra:1 Mem:...`` lines per render to the
    C-level stdout, which would bury the progress lines and the summary. Its warnings and errors
    go to stderr and still show.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def _claim_protocol_stream() -> IO[str]:
    """A private copy of stdout for replies; fd 1 (Blender's prints) then goes to stderr."""
    sys.stdout.flush()
    fd = os.dup(1)
    os.dup2(2, 1)
    return os.fdopen(fd, "w", buffering=1, encoding="utf-8")


def _die_with_parent() -> None:
    """Exit when the coordinator dies, even by SIGKILL, so no orphan keeps rendering.

    Linux: PR_SET_PDEATHSIG. Elsewhere the closed stdin ends the worker after its current job.
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL))  # 1 = PR_SET_PDEATHSIG
    parent = os.environ.get("DATAGEN_COORDINATOR_PID")
    if parent and parent.isdigit() and os.getppid() != int(parent):
        os._exit(1)  # the coordinator died before the death signal was armed


def _on_sigterm(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def send(stream: IO[str], msg: dict[str, Any]) -> None:
    stream.write(encode(msg))
    stream.flush()


def main(argv: list[str] | None = None) -> int:
    """Serve jobs from stdin until it closes."""
    proto = _claim_protocol_stream()
    _die_with_parent()
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        render = load_render_fn()
        import bpy  # noqa: F401  (the renderer imports it; the hello reports its version)

        from .scene import select_device

        # The device first: `--device gpu` without a GPU stops the run before any instance.
        device = select_device(os.environ.get(DEVICE_ENV) or "cpu")
    except Exception as e:
        print(
            f"datagen worker: cannot load the renderer in {sys.executable}: {type(e).__name__}: {e}",
            file=sys.stderr,
            flush=True,
        )
        return 1
    from ..provenance import versions

    send(
        proto,
        {
            "type": "hello",
            "pid": os.getpid(),
            "blender_version": blender_version(),
            "versions": versions(),
            "device": device,
        },
    )
    for line in sys.stdin:
        if not line.strip():
            continue
        job = json.loads(line)

        def progress(done: int, total: int, _id: str = job["id"]) -> None:
            send(proto, {"type": "progress", "id": _id, "done": int(done), "total": int(total)})

        send(proto, run_job(job, render=render, progress=progress))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
