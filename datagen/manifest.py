"""A dataset's ``manifest.json`` as a render run keeps it: records, locks, resume and refusals.

What is here (bpy-free, and numpy-free at import, so Blender's Python and the add-on can take the
same locks; the format functions of :mod:`datagen.dataset`, which needs numpy, are imported when
first called):

- the lock files in the dataset folder (hidden, not part of the format): :data:`RUN_LOCK` (an
  unsharded run holds it exclusively, shards shared), one per shard (:func:`shard_lock_name`), and
  :data:`MANIFEST_LOCK`, held for every read-modify-write of the manifest (:class:`FileLock`,
  an advisory ``flock``);
- :class:`ManifestStore`: ``manifest.json`` updated read-modify-write under that lock, so shards
  rendering into one folder at the same time merge their records;
- records: what a complete instance's record holds (:func:`directory_sha256`,
  :func:`count_views`), rebuilt from its directory when a coordinator died between the worker's
  rename and the manifest write (:func:`record_from_directory`, :func:`reconcile`);
- refusals before anything is written: a folder that is not a dataset, a dataset made with another
  seed or other settings (:func:`open_existing`, :func:`check_compatible`);
- leftovers of killed runs inside the dataset folder (:func:`cleanup_temporaries`,
  :func:`remove_empty_dataset`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from . import __version__
from .errors import PipelineError
from .settings import JobSpec, RenderSettings

if TYPE_CHECKING:  # pragma: no cover
    from .planning import PlannedInstance

try:  # POSIX advisory locks; where unavailable (Windows) concurrent runs are simply not detected
    import fcntl
except ImportError:  # pragma: no cover - not on Linux
    fcntl = None  # type: ignore[assignment]

#: Lock files live in the dataset folder; they are hidden and not part of the format.
MANIFEST_LOCK = ".datagen-manifest.lock"
RUN_LOCK = ".datagen-run.lock"
SHARD_LOCK_PREFIX = ".datagen-shard-"


def _dataset() -> ModuleType:
    """:mod:`datagen.dataset` (the format: file names, JSON I/O, manifest validation), imported on
    first use because it needs numpy and this module must import without it."""
    from . import dataset

    return dataset


def shard_lock_name(i: int, n: int) -> str:
    """The lock file a run of shard ``i`` of ``n`` holds (one run per shard at a time)."""
    return f"{SHARD_LOCK_PREFIX}{i}-of-{n}.lock"


class FileLock:
    """An advisory ``flock`` on a file in the dataset folder (no-op where fcntl is missing)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    def acquire(self, *, shared: bool = False, blocking: bool = True) -> bool:
        if fcntl is None:
            return True
        try:  # 0666 & ~umask, like every other file of the dataset (group shards can share it)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        except PermissionError:  # another user's lock file: flock works on a read-only fd too
            self._fd = os.open(self.path, os.O_RDONLY)
        flags = (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | (0 if blocking else fcntl.LOCK_NB)
        try:
            fcntl.flock(self._fd, flags)
        except BlockingIOError:
            os.close(self._fd)
            self._fd = None
            return False
        return True

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        self.acquire()
        try:
            yield
        finally:
            self.release()


# ----------------------------------------------------------------------------------------------
# Records


def count_views(record: dict[str, Any]) -> int:
    views = record.get("views", 0)
    return len(views) if isinstance(views, list) else int(views or 0)


def directory_sha256(inst_dir: Path) -> dict[str, str]:
    """sha256 of every file under ``inst_dir``, keyed by its relative path with forward slashes
    (the keys the renderer uses: ``"params.json"``, ``"rgb/000000.png"``, ...)."""
    sha256_file = _dataset().sha256_file
    return {
        p.relative_to(inst_dir).as_posix(): sha256_file(p)
        for p in sorted(inst_dir.rglob("*"))
        if p.is_file()
    }


def record_from_directory(inst_dir: Path, seed: int) -> dict[str, Any]:
    """A manifest record rebuilt from a complete instance directory.

    Used when the coordinator died after the worker's atomic rename but before the manifest write:
    the directory is complete by construction, so hashing its files gives the same ``sha256``
    block the worker reported (:func:`directory_sha256`). Timings are lost; ``recovered`` says so.
    """
    ds = _dataset()
    views = ds.read_cameras(inst_dir / ds.CAMERAS)
    return {
        "seed": int(seed),
        "status": "complete",
        "views": len(views),
        "sha256": directory_sha256(inst_dir),
        "recovered": True,
    }


# ----------------------------------------------------------------------------------------------
# The manifest, read-modify-write under a lock


class ManifestStore:
    """``manifest.json`` of one dataset, updated read-modify-write under a lock.

    Shards rendering into one folder concurrently each hold their own store; because every update
    re-reads the file when another process has replaced it since our last write, their records
    merge instead of overwriting each other. :attr:`lock` is the manifest lock itself, for other
    work that must not overlap a manifest update (removing stale temporaries).
    """

    def __init__(
        self,
        root: Path,
        base: dict[str, Any],
        check: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.root = root
        self.path = root / _dataset().MANIFEST
        self.doc = base
        self.check = check  # raises if a re-read manifest no longer matches this run's job
        self.classes: set[str] = set()  # merged into "classes" on every write
        self.lock = FileLock(root / MANIFEST_LOCK)
        self._stat: tuple[int, int, int] | None = None

    def _current_stat(self) -> tuple[int, int, int] | None:
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return None
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    @contextlib.contextmanager
    def locked(self) -> Iterator[dict[str, Any]]:
        """Hold the manifest lock; yield the freshest document; write it back on success."""
        ds = _dataset()
        with self.lock.held():
            stat = self._current_stat()
            if stat is not None and stat != self._stat:
                # Another process (a concurrent shard) replaced it since our last write: its
                # version holds everyone's records, ours are already in it.
                fresh = ds.validate_manifest(ds.read_json(self.path), self.path)
                if self.check is not None:
                    self.check(fresh)
                self.doc = fresh
            self.doc["classes"] = sorted(set(self.doc["classes"]) | self.classes)
            yield self.doc
            ds.atomic_write_json(self.path, self.doc)
            self._stat = self._current_stat()

    def set_records(self, records: dict[str, dict[str, Any]]) -> None:
        with self.locked() as doc:
            doc["instances"].update(records)


def reconcile(
    out: Path, mine: list[PlannedInstance], store: ManifestStore
) -> tuple[list[PlannedInstance], dict[str, dict[str, Any]]]:
    """Split ``mine`` into (still to render, records rebuilt for complete but unrecorded ones).

    An instance whose directory exists is complete (it only appears through an atomic rename);
    its record is rebuilt when the manifest lacks it, says otherwise or has another seed.
    """
    records = store.doc["instances"]
    todo, recovered = [], {}
    for inst in mine:
        inst_dir = out / inst.id
        rec = records.get(inst.id)
        if inst_dir.is_dir():
            if not rec or rec.get("status") != "complete" or rec.get("seed") != inst.seed:
                recovered[inst.id] = record_from_directory(inst_dir, inst.seed)
        else:
            todo.append(inst)
    return todo, recovered


# ----------------------------------------------------------------------------------------------
# Refusals: checked before anything is written


def _json_normal(obj: Any) -> Any:
    # Settings round-trip through JSON (tuples become lists); compare them in that form.
    return json.loads(json.dumps(obj))


def settings_differences(existing: dict[str, Any], requested: RenderSettings) -> list[str]:
    """Human-readable differences between a dataset's recorded settings and the requested ones."""
    try:
        # Through the dataclass so that settings added after the dataset was made compare as
        # their defaults.
        old = _json_normal(RenderSettings.from_dict(dict(existing)).to_dict())
    except (TypeError, ValueError) as e:
        return [f"the recorded settings are not understood by this version ({e})"]
    new = _json_normal(requested.to_dict())
    return [
        f"{k}: {old.get(k)!r} in the dataset, {new.get(k)!r} requested"
        for k in sorted(set(old) | set(new))
        if old.get(k) != new.get(k)
    ]


def check_compatible(doc: dict[str, Any], manifest_path: Path, job: JobSpec) -> None:
    """Refuse (:class:`PipelineError`) to add to a dataset made with another seed or other settings."""
    if doc["seed"] != job.seed:
        raise PipelineError(
            f"{manifest_path}: the dataset was rendered with --seed {doc['seed']}, not {job.seed}; "
            "render into a new folder, or rerun with --seed "
            f"{doc['seed']} to resume or extend it"
        )
    diffs = settings_differences(doc["settings"], job.settings)
    if diffs:
        raise PipelineError(
            f"{manifest_path}: the dataset was rendered with different settings ({'; '.join(diffs)}); "
            "render into a new folder, or rerun with the dataset's settings to resume or extend it"
        )


def is_dataset_leftover(p: Path) -> bool:
    """A temporary or lock file a run leaves in the dataset folder (not the user's)."""
    return (
        p.name.startswith(_dataset().TMP_PREFIX)
        or p.name in (MANIFEST_LOCK, RUN_LOCK)
        or (p.name.startswith(SHARD_LOCK_PREFIX) and p.name.endswith(".lock"))
    )


def open_existing(out: Path, job: JobSpec) -> tuple[dict[str, Any] | None, list[str]]:
    """Check ``out`` before anything is written; return its manifest (or None) and warnings."""
    ds = _dataset()
    if out.exists() and not out.is_dir():
        raise PipelineError(f"{out}: exists and is not a directory")
    manifest_path = out / ds.MANIFEST
    if not manifest_path.exists():
        if out.is_dir():
            foreign = [p.name for p in out.iterdir() if not is_dataset_leftover(p)]
            if foreign:
                raise PipelineError(
                    f"{out}: not empty and not a datagen dataset (no {ds.MANIFEST}; found "
                    f"{', '.join(sorted(foreign)[:3])}{'...' if len(foreign) > 3 else ''}); "
                    "choose a new or empty folder"
                )
        return None, []
    doc = ds.validate_manifest(ds.read_json(manifest_path), manifest_path)
    check_compatible(doc, manifest_path, job)
    warnings = []
    gen = doc.get("generator", {}).get("version")
    if gen != __version__:
        warnings.append(
            f"{manifest_path}: made by datagen {gen}, this is {__version__}; new instances may differ in style"
        )
    return doc, warnings


# ----------------------------------------------------------------------------------------------
# Leftovers of killed runs in the dataset folder


def cleanup_temporaries(
    root: Path, instances: list[PlannedInstance], everything: bool
) -> list[Path]:
    """Delete leftovers of killed runs.

    ``everything`` (an unsharded run, which holds the dataset exclusively) removes every ``.tmp-*``
    two levels deep; a shard removes only its own instances' temporaries, because another shard
    may be assembling its instances in the same folder right now.
    """
    ds = _dataset()
    if everything:
        return ds.remove_stale_temporaries(root)
    # Manifest and split temporaries are only ever written under the manifest lock, which the
    # caller holds, so those are stale whoever left them.
    tmp = ds.TMP_PREFIX
    removed = [p for p in (*root.glob(f"{tmp}*"), *root.glob(f"splits/{tmp}*")) if p.is_file()]
    for p in removed:
        p.unlink(missing_ok=True)
    for inst in instances:
        parent = root / inst.class_name
        name = inst.id.split("/")[1]
        for pattern in (f"{tmp}{name}-*", f"{tmp}old-{name}"):
            for p in parent.glob(pattern):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                removed.append(p)
    return removed


def remove_empty_dataset(out: Path, created: bool) -> None:
    """Remove what a run that never got going left: lock files, and the folder if it made it."""
    for p in out.iterdir():
        if is_dataset_leftover(p) and p.is_file():
            p.unlink(missing_ok=True)
    if created:
        with contextlib.suppress(OSError):
            out.rmdir()  # only if empty
