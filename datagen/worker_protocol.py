"""What the render coordinator and its workers say to each other (stdlib only).

Both sides import this module: the coordinator (:mod:`datagen.workers`, :mod:`datagen.coordinator`)
and the worker (:mod:`datagen.blender.worker`, which runs in Blender's Python). One JSON object per
line; every line a worker writes on its protocol stream starts with :data:`PROTOCOL_PREFIX`, so
Blender's own chatter (its banner, ``Fra:1 Mem:...`` render logs) can share a pipe with the
protocol without confusing it.

- worker -> coordinator, first: ``{"type": "hello", "pid", "blender_version", "versions",
  "device"}`` (the Cycles device it renders on, after ``$NS_RENDER_DEVICE``);
- coordinator -> worker, on stdin: a job (:func:`job_message`) ``{"type": "job", "id", "class",
  "index", "seed", "out", "settings"}``; ``out`` is the instance directory to create;
- worker -> coordinator, after each view: ``{"type": "progress", "id", "done", "total"}``;
- worker -> coordinator, at the end of a job: ``{"type": "result", "id", "record", "wall_s",
  "maxrss_mb", "blender_version"}`` (``record["sha256"]`` covers every file of the instance,
  :func:`datagen.manifest.directory_sha256`) or ``{"type": "error", "id", "error", "traceback",
  ...}``;
- end of stdin: the worker exits with 0.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from .planning import PlannedInstance
    from .settings import RenderSettings

PROTOCOL_PREFIX = "@@datagen "
#: The environment variable that tells a worker which device to render on (``--device``).
DEVICE_ENV = "NS_RENDER_DEVICE"
#: Values of ``--device``: the CPU (the default), a GPU (an error when there is none), or a GPU
#: when there is one.
DEVICE_REQUESTS = ("cpu", "gpu", "auto")


def job_message(inst: PlannedInstance, out: Path, settings: RenderSettings) -> dict[str, Any]:
    """The job that renders ``inst`` of the dataset ``out`` with ``settings``."""
    return {
        "type": "job",
        "id": inst.id,
        "class": inst.class_name,
        "index": inst.index,
        "seed": inst.seed,
        "out": str(out / inst.class_name / inst.id.split("/")[1]),
        "settings": settings.to_dict(),
    }


def _json_default(obj: Any) -> Any:
    # numpy scalars and arrays in a record (the renderer's timings, counts) serialise as numbers.
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def encode(msg: dict[str, Any]) -> str:
    """One protocol line (prefix, JSON, newline) for a worker's reply."""
    return PROTOCOL_PREFIX + json.dumps(msg, default=_json_default) + "\n"


def decode(line: str) -> dict[str, Any] | None:
    """The message of a protocol line; None for any other output (or a garbled protocol line)."""
    if not line.startswith(PROTOCOL_PREFIX):
        return None
    try:
        msg = json.loads(line[len(PROTOCOL_PREFIX) :])
    except json.JSONDecodeError:
        return None
    return msg if isinstance(msg, dict) else None
