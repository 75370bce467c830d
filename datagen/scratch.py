"""Scratch folders outside the dataset, named after the pid of the process that owns them (stdlib only).

A folder is ``<base>/<prefix><pid>-<random>`` (:func:`make_owned_dir`), so a later run can tell a
dead process's leftovers from a live one's and remove only those (:func:`sweep_dead_owned_dirs`):

- the renderer's per-view files, ``/dev/shm/ns-render-<worker pid>-*`` (:func:`scratch_base`; the
  temporary directory where there is no ``/dev/shm``), made by ``datagen.blender.render``;
- each worker's temporary root, ``$TMPDIR/ns-worker-<coordinator pid>-*``, the worker's TMPDIR,
  where Blender puts its session folder ``blender_*`` (made by :mod:`datagen.workers`).

The coordinator removes a worker's once it has exited, however it ended; the start of every
render run removes those whose owner is gone (:func:`sweep_stale_scratch`), which is what a killed
coordinator's workers leave.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

RENDER_SCRATCH_PREFIX = "ns-render-"
WORKER_TMP_PREFIX = "ns-worker-"


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (another user's process counts as alive). On Windows,
    where ``os.kill`` would terminate the process, every pid counts as alive (nothing is swept)."""
    if os.name == "nt":
        return True
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: someone else's process; anything else: assume alive
        return True
    return True


def scratch_base() -> Path:
    """Where the renderer keeps its per-view files: ``/dev/shm`` (memory) when it is there and
    writable, else the temporary directory."""
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK | os.X_OK):
        return shm
    return Path(tempfile.gettempdir())


def make_owned_dir(base: str | os.PathLike[str], prefix: str) -> Path:
    """A new private folder ``base/<prefix><this pid>-<random>``."""
    return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-", dir=base))


def owner_pid(name: str, prefix: str) -> int | None:
    """The pid in a folder name made by :func:`make_owned_dir` (None for any other name)."""
    m = re.fullmatch(re.escape(prefix) + r"([0-9]+)-.+", name)
    return int(m.group(1)) if m else None


def sweep_dead_owned_dirs(
    base: str | os.PathLike[str], prefix: str, pids: set[int] | None = None
) -> list[Path]:
    """Remove the folders ``base/<prefix><pid>-*`` of this user whose process is gone.

    Only names :func:`make_owned_dir` makes, only real folders (no links) owned by this user,
    only when ``pid`` is not alive; with ``pids``, only those pids' folders. Returns them.
    """
    removed: list[Path] = []
    try:
        entries = list(os.scandir(base))
    except OSError:
        return removed
    uid = os.getuid() if hasattr(os, "getuid") else None
    for entry in entries:
        pid = owner_pid(entry.name, prefix)
        if pid is None or (pids is not None and pid not in pids):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except OSError:
            continue
        if not entry.is_dir(follow_symlinks=False) or (uid is not None and st.st_uid != uid):
            continue
        if pid == os.getpid() or pid_alive(pid):
            continue
        shutil.rmtree(entry.path, ignore_errors=True)
        removed.append(Path(entry.path))
    return removed


def sweep_stale_scratch() -> list[Path]:
    """Remove what killed renders left outside their datasets: render scratch folders of dead
    workers and worker temporary roots (with Blender's ``blender_*`` inside) of dead
    coordinators. Run at the start of every render run."""
    return [
        *sweep_dead_owned_dirs(scratch_base(), RENDER_SCRATCH_PREFIX),
        *sweep_dead_owned_dirs(tempfile.gettempdir(), WORKER_TMP_PREFIX),
    ]
