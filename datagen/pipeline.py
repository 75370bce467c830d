"""The render pipeline's names in one place, for callers written against the old single module.

The pipeline lives in modules named after their jobs; import from them in new code:

- :mod:`datagen.planning`: instance ids, seeds, the sorted plan and its shards;
- :mod:`datagen.manifest`: ``manifest.json`` under its lock, records, resume, refusals, the lock
  files and leftovers in the dataset folder (bpy- and numpy-free at import);
- :mod:`datagen.workers`: the worker processes, their restarts and shutdown;
- :mod:`datagen.worker_protocol`: the messages between the coordinator and its workers;
- :mod:`datagen.scratch`: scratch folders outside the dataset, named after their owner's pid;
- :mod:`datagen.progress`: the add-on's progress protocol (``NS_PROGRESS`` / ``NS_ERROR`` lines);
- :mod:`datagen.coordinator`: one run (``render_dataset``), its options, summary and progress;
- :mod:`datagen.errors`: :class:`PipelineError`.

This module only re-exports them (the same objects).
"""

from __future__ import annotations

from .coordinator import RunOptions, RunSummary, render_dataset
from .dataset import DatasetError
from .errors import PipelineError
from .manifest import (
    MANIFEST_LOCK,
    RUN_LOCK,
    ManifestStore,
    count_views,
    directory_sha256,
    record_from_directory,
    settings_differences,
)
from .planning import (
    ROOM_CLASS,
    SEED_MASK,
    PlannedInstance,
    instance_id,
    instance_seed,
    parse_shard,
    plan,
    shard,
)
from .progress import PROGRESS_TAG
from .progress import PROTOCOL_ENV as PROGRESS_PROTOCOL_ENV
from .scratch import (
    RENDER_SCRATCH_PREFIX,
    WORKER_TMP_PREFIX,
    make_owned_dir,
    owner_pid,
    pid_alive,
    scratch_base,
    sweep_dead_owned_dirs,
    sweep_stale_scratch,
)
from .worker_protocol import PROTOCOL_PREFIX
from .workers import STOP_GRACE_S, inside_blender, package_root, worker_command, worker_env

__all__ = [
    "MANIFEST_LOCK",
    "PROGRESS_PROTOCOL_ENV",
    "PROGRESS_TAG",
    "PROTOCOL_PREFIX",
    "RENDER_SCRATCH_PREFIX",
    "ROOM_CLASS",
    "RUN_LOCK",
    "SEED_MASK",
    "STOP_GRACE_S",
    "WORKER_TMP_PREFIX",
    "DatasetError",
    "ManifestStore",
    "PipelineError",
    "PlannedInstance",
    "RunOptions",
    "RunSummary",
    "count_views",
    "directory_sha256",
    "inside_blender",
    "instance_id",
    "instance_seed",
    "make_owned_dir",
    "owner_pid",
    "package_root",
    "parse_shard",
    "pid_alive",
    "plan",
    "record_from_directory",
    "render_dataset",
    "scratch_base",
    "settings_differences",
    "shard",
    "sweep_dead_owned_dirs",
    "sweep_stale_scratch",
    "worker_command",
    "worker_env",
]
