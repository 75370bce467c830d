"""The render coordinator: plan, seeds, shards, resume, workers, manifest (bpy-free).

``render_dataset(out, job, options)`` renders the instances of ``job`` (a
:class:`~datagen.settings.JobSpec`) into the dataset folder ``out``:

1. **Plan.** Every instance gets an id ``"<class>/<index:06d>"`` (rooms are class ``"room"``) and a
   seed derived from the root seed by :func:`instance_seed`. The plan is sorted by (class, index),
   and ``--shard i/N`` keeps every N-th entry of it (:func:`shard`).
2. **Resume.** Leftover ``.tmp-*`` directories of killed runs are deleted; an instance whose
   directory exists is complete (it only appears through an atomic rename) and is skipped. If the
   coordinator died between that rename and the manifest write, the instance's manifest record is
   rebuilt from its directory (:func:`record_from_directory`). An existing dataset whose seed or
   render settings differ from the requested ones is refused (:class:`PipelineError`) before
   anything is written, so nothing the user had is lost.
3. **Render.** Instances go to W worker *subprocesses* (``python -m datagen.blender.worker``, one
   Blender per process because bpy is a process-wide singleton that leaks memory), each replaced
   after ``restart_every`` instances. Inside Blender's own Python (``datagen/blender/entry.py``)
   the current process renders in-process instead, since there may be no other interpreter with
   bpy. The coordinator itself never imports bpy.
4. **Record.** After each instance the manifest (``manifest.json``) is rewritten atomically, under
   a file lock so shards rendering into one folder at the same time merge their records; the
   splits are written at the end (and after an interruption, for what is complete).

Ctrl-C / SIGTERM stop the workers, keep every complete instance, leave no half-written one and
leave the manifest consistent with the directories; :attr:`RunSummary.interrupted` is then set and
the CLI exits with 130 (143 for SIGTERM).

Temporary folders outside the dataset are named after the pid of their owner
(:func:`make_owned_dir`): each worker's TMPDIR ``ns-worker-<coordinator pid>-*`` (Blender puts its
session folder there) and the renderer's ``/dev/shm/ns-render-<worker pid>-*``. The coordinator
removes a worker's once it has exited, however it ended; a run's start removes those whose owner
is gone (:func:`sweep_stale_scratch`), which is what a killed coordinator's workers leave.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from . import __version__
from .dataset import (
    CAMERAS,
    MANIFEST,
    TMP_PREFIX,
    DatasetError,
    assign_splits,
    atomic_write_json,
    new_manifest,
    read_cameras,
    read_json,
    remove_stale_temporaries,
    sha256_file,
    validate_manifest,
    write_splits,
)
from .settings import JobSpec, RenderSettings

try:  # POSIX advisory locks; where unavailable (Windows) concurrent runs are simply not detected
    import fcntl
except ImportError:  # pragma: no cover - not on Linux
    fcntl = None  # type: ignore[assignment]

ROOM_CLASS = "room"
#: Lines a worker writes on its protocol stream start with this, so Blender's own chatter (its
#: banner, "Fra:1 Mem:..." render logs) can share a pipe with the protocol without confusing it.
PROTOCOL_PREFIX = "@@datagen "
#: Lock files live in the dataset folder; they are hidden and not part of the format.
MANIFEST_LOCK = ".datagen-manifest.lock"
RUN_LOCK = ".datagen-run.lock"
#: Seeds are kept below 2**31 so that every consumer (Blender's int properties, Cycles' seed,
#: numpy) takes them as they are.
SEED_MASK = 0x7FFF_FFFF
#: Grace period for workers to clean up after SIGTERM before they are killed.
STOP_GRACE_S = 5.0
#: Scratch folders outside the dataset are named ``<prefix><pid>-<random>`` after the process
#: that owns them, so that a later run can tell a dead process's leftovers from a live one's:
#: the renderer's per-view EXRs (``/dev/shm/ns-render-<worker pid>-*``) and each worker's
#: temporary root (``$TMPDIR/ns-worker-<coordinator pid>-*``, the worker's TMPDIR, which is
#: where Blender puts its session folder ``blender_*``).
RENDER_SCRATCH_PREFIX = "ns-render-"
WORKER_TMP_PREFIX = "ns-worker-"


class PipelineError(Exception):
    """An expected failure with a one-line message naming what is wrong (the CLI exits with 1)."""


# ----------------------------------------------------------------------------------------------
# Plan: ids, seeds, shards


@dataclass(frozen=True)
class PlannedInstance:
    """One instance to render: ``id`` is ``"<class>/<index:06d>"``."""

    class_name: str
    index: int
    seed: int

    @property
    def id(self) -> str:
        return instance_id(self.class_name, self.index)


def instance_id(class_name: str, index: int) -> str:
    return f"{class_name}/{index:06d}"


def _class_key(class_name: str) -> int:
    # A stable 32-bit number per class name (Python's hash() is salted per process).
    return int.from_bytes(hashlib.sha256(class_name.encode("utf-8")).digest()[:4], "little")


def instance_seed(root_seed: int, class_name: str, index: int) -> int:
    """The seed of instance ``index`` of ``class_name`` under ``root_seed``.

    ``numpy.random.SeedSequence(root_seed, spawn_key=(class key, index))`` is exactly the child
    that ``SeedSequence(root_seed).spawn`` would give at that position of a tree keyed by class
    and index, so an instance's seed depends only on (root seed, class, index): adding classes,
    instances or rooms to a job, reordering ``--classes`` or sharding never changes the seed (and
    so the content) of an instance that already exists. Distinct instances get statistically
    independent streams. The result is in [0, 2**31).
    """
    if root_seed < 0 or index < 0:
        raise ValueError("seeds and indices must be non-negative")
    ss = np.random.SeedSequence(entropy=int(root_seed), spawn_key=(_class_key(class_name), int(index)))
    return int(ss.generate_state(1, np.uint32)[0]) & SEED_MASK


def plan(job: JobSpec) -> list[PlannedInstance]:
    """Every instance of ``job``, sorted by (class, index); rooms are class ``"room"``."""
    counts = {c: job.instances for c in job.classes}
    if job.rooms:
        counts[ROOM_CLASS] = job.rooms
    return [
        PlannedInstance(c, i, instance_seed(job.seed, c, i))
        for c in sorted(counts)
        for i in range(counts[c])
    ]


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` (1-based: ``1/2`` and ``2/2`` are the two halves) -> ``(i, N)``."""
    try:
        i_text, n_text = text.split("/")
        i, n = int(i_text), int(n_text)
    except ValueError:
        raise ValueError(f"expected i/N such as 1/4, got {text!r}") from None
    if n < 1 or not 1 <= i <= n:
        raise ValueError(f"expected 1 <= i <= N, got {text!r}")
    return i, n


def shard(instances: list[PlannedInstance], i: int, n: int) -> list[PlannedInstance]:
    """Shard ``i`` of ``n`` (1-based): every n-th instance of the sorted plan, starting at i-1.

    The shards of one plan are disjoint and together hold every instance, with sizes differing by
    at most one. All shards must be given the same job (classes, instances, rooms, seed): the
    partition is of that job's sorted plan.
    """
    if n < 1 or not 1 <= i <= n:
        raise ValueError(f"shard {i}/{n}: expected 1 <= i <= N")
    ordered = sorted(instances, key=lambda p: (p.class_name, p.index))
    return ordered[i - 1 :: n]


# ----------------------------------------------------------------------------------------------
# Records, manifest, locks


def count_views(record: dict[str, Any]) -> int:
    views = record.get("views", 0)
    return len(views) if isinstance(views, list) else int(views or 0)


def directory_sha256(inst_dir: Path) -> dict[str, str]:
    """sha256 of every file under ``inst_dir``, keyed by its relative path with forward slashes
    (the keys the renderer uses: ``"params.json"``, ``"rgb/000000.png"``, ...)."""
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
    views = read_cameras(inst_dir / CAMERAS)
    return {"seed": int(seed), "status": "complete", "views": len(views),
            "sha256": directory_sha256(inst_dir), "recovered": True}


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


class _FileLock:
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


class ManifestStore:
    """``manifest.json`` of one dataset, updated read-modify-write under a lock.

    Shards rendering into one folder concurrently each hold their own store; because every update
    re-reads the file when another process has replaced it since our last write, their records
    merge instead of overwriting each other.
    """

    def __init__(
        self, root: Path, base: dict[str, Any], check: Callable[[dict[str, Any]], None] | None = None
    ) -> None:
        self.root = root
        self.path = root / MANIFEST
        self.doc = base
        self.check = check  # raises if a re-read manifest no longer matches this run's job
        self.classes: set[str] = set()  # merged into "classes" on every write
        self._lock = _FileLock(root / MANIFEST_LOCK)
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
        with self._lock.held():
            stat = self._current_stat()
            if stat is not None and stat != self._stat:
                # Another process (a concurrent shard) replaced it since our last write: its
                # version holds everyone's records, ours are already in it.
                fresh = validate_manifest(read_json(self.path), self.path)
                if self.check is not None:
                    self.check(fresh)
                self.doc = fresh
            self.doc["classes"] = sorted(set(self.doc["classes"]) | self.classes)
            yield self.doc
            atomic_write_json(self.path, self.doc)
            self._stat = self._current_stat()

    def set_records(self, records: dict[str, dict[str, Any]]) -> None:
        with self.locked() as doc:
            doc["instances"].update(records)


def _cleanup_temporaries(root: Path, instances: list[PlannedInstance], everything: bool) -> list[Path]:
    """Delete leftovers of killed runs.

    ``everything`` (an unsharded run, which holds the dataset exclusively) removes every ``.tmp-*``
    two levels deep; a shard removes only its own instances' temporaries, because another shard
    may be assembling its instances in the same folder right now.
    """
    if everything:
        return remove_stale_temporaries(root)
    # Manifest and split temporaries are only ever written under the manifest lock, which the
    # caller holds, so those are stale whoever left them.
    removed = [p for p in (*root.glob(f"{TMP_PREFIX}*"), *root.glob(f"splits/{TMP_PREFIX}*")) if p.is_file()]
    for p in removed:
        p.unlink(missing_ok=True)
    for inst in instances:
        parent = root / inst.class_name
        name = inst.id.split("/")[1]
        for pattern in (f"{TMP_PREFIX}{name}-*", f"{TMP_PREFIX}old-{name}"):
            for p in parent.glob(pattern):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                removed.append(p)
    return removed


# ----------------------------------------------------------------------------------------------
# Scratch folders outside the dataset (named after their owner's pid)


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


def sweep_dead_owned_dirs(base: str | os.PathLike[str], prefix: str,
                          pids: set[int] | None = None) -> list[Path]:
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
    return [*sweep_dead_owned_dirs(scratch_base(), RENDER_SCRATCH_PREFIX),
            *sweep_dead_owned_dirs(tempfile.gettempdir(), WORKER_TMP_PREFIX)]


# ----------------------------------------------------------------------------------------------
# Workers


def package_root() -> Path:
    """The folder that holds the ``datagen`` package (put on a worker's ``PYTHONPATH``)."""
    return Path(__file__).resolve().parents[1]


def inside_blender() -> bool:
    """True inside a Blender executable (not the ``bpy`` module, whose binary_path is empty)."""
    bpy = sys.modules.get("bpy")  # never imported here: only asked when the host already has it
    return bool(bpy is not None and getattr(getattr(bpy, "app", None), "binary_path", ""))


def worker_command(python: str | None = None) -> list[str]:
    """The command line of one worker process.

    With ``python`` (an interpreter that has the ``bpy`` module) or outside Blender:
    ``python -m datagen.blender.worker``. Inside a Blender executable (bpy already loaded and
    ``bpy.app.binary_path`` set) the bundled interpreter cannot import bpy, so workers are further
    Blenders running the entry script in worker mode.
    """
    pkg = Path(__file__).resolve().parent.name
    if python is None and inside_blender():
        entry = Path(__file__).resolve().parent / "blender" / "entry.py"
        return [sys.modules["bpy"].app.binary_path, "--background", "--factory-startup", "--python-exit-code", "1",
                "--python", str(entry), "--", "--worker"]
    return [python or sys.executable, "-m", f"{pkg}.blender.worker"]


def worker_env() -> dict[str, str]:
    env = dict(os.environ)
    root = str(package_root())
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["DATAGEN_COORDINATOR_PID"] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


class _Worker:
    """One worker subprocess: jobs as JSON lines on its stdin, replies on its stdout.

    Workers run in their own session, so a Ctrl-C at the terminal reaches only the coordinator,
    which then stops them in order (SIGTERM, then SIGKILL after a grace period).

    Each worker gets a temporary root of its own, ``ns-worker-<coordinator pid>-*`` in this
    process's temporary directory, as TMPDIR (Blender's session folder ``blender_*`` and Python's
    temporaries land there). Once the worker has exited, however it ended (kill -9 included),
    :meth:`cleanup` removes that root and the worker's render scratch folder.
    """

    def __init__(self, slot: int, cmd: list[str], env: dict[str, str], events: queue.Queue) -> None:
        self.slot = slot
        self.cmd = cmd
        self.events = events
        self.tail: deque[str] = deque(maxlen=40)  # recent non-protocol output, for error messages
        self.hello: dict[str, Any] | None = None
        self.job: PlannedInstance | None = None
        self.done = 0
        self.retiring = False
        self.tmp_root = make_owned_dir(tempfile.gettempdir(), WORKER_TMP_PREFIX)
        env = {**env, "TMPDIR": str(self.tmp_root), "TEMP": str(self.tmp_root), "TMP": str(self.tmp_root)}
        try:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                env=env,
                text=True,
                encoding="utf-8",
                errors="replace",
                bufsize=1,
                start_new_session=True,
            )
        except BaseException:
            shutil.rmtree(self.tmp_root, ignore_errors=True)
            raise
        self._err_thread = threading.Thread(target=self._read_stderr, daemon=True)
        self._err_thread.start()
        self.out_thread = threading.Thread(target=self._read_stdout, daemon=True)
        self.out_thread.start()

    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(PROTOCOL_PREFIX):
                try:
                    msg = json.loads(line[len(PROTOCOL_PREFIX) :])
                except json.JSONDecodeError:
                    self.tail.append(line.rstrip("\n"))
                    continue
                self.events.put((self, msg))
            else:
                self.tail.append(line.rstrip("\n"))
        self.proc.wait()
        self._err_thread.join(timeout=2.0)
        self.cleanup()
        self.events.put((self, None))  # None = the worker has exited

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.tail.append(line.rstrip("\n"))

    def send(self, inst: PlannedInstance, job: dict[str, Any]) -> None:
        assert self.proc.stdin is not None
        self.job = inst
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()

    def retire(self) -> None:
        """Close stdin: the worker exits once it has no job (used for periodic restarts)."""
        self.retiring = True
        with contextlib.suppress(OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()

    def terminate(self) -> None:
        """SIGTERM: the worker abandons its instance (its temporary directory is removed)."""
        with contextlib.suppress(ProcessLookupError, OSError):
            self.proc.terminate()

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError, OSError):
            self.proc.kill()

    def tail_text(self, n: int = 12) -> str:
        return "\n".join(list(self.tail)[-n:])

    def cleanup(self) -> None:
        """Remove the worker's temporary root and render scratch folder, once it has exited
        (a worker that exits normally removes its scratch itself; a killed one cannot)."""
        if self.proc.returncode is None and self.proc.poll() is None:
            return
        shutil.rmtree(self.tmp_root, ignore_errors=True)
        sweep_dead_owned_dirs(scratch_base(), RENDER_SCRATCH_PREFIX, {self.proc.pid})


# ----------------------------------------------------------------------------------------------
# Progress


#: The Blender add-on's job protocol (``blender_addon/jobs.py``): with this environment variable
#: set, progress is reported as ``NS_PROGRESS <done> <total> <message>`` lines.
PROGRESS_PROTOCOL_ENV = "NS_PROGRESS_PROTOCOL"
PROGRESS_TAG = "NS_PROGRESS"


class _Progress:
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
            print(f"{PROGRESS_TAG} {initial} {total} render", file=stream, flush=True)
        if mode == "bar":
            try:
                from tqdm import tqdm
            except ImportError:  # Blender's bundled Python has no tqdm
                self.mode = "lines"
                return
            self.bar = tqdm(total=total, initial=initial, unit="inst", file=stream, dynamic_ncols=True,
                            desc="render")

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
            print(f"{PROGRESS_TAG} {self.count} {self.total} {inst_id} {status}, "
                  f"{self.views_per_s():.1f} views/s", file=self.stream, flush=True)
        elif self.mode == "lines":
            print(f"[{self.count}/{self.total}] {inst_id} {status} ({self.views_per_s():.1f} views/s)",
                  file=self.stream, flush=True)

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


@dataclass
class RunOptions:
    """How to run a job (nothing here changes what is rendered)."""

    workers: int = 1
    shard: tuple[int, int] | None = None  # (i, N), 1-based
    restart_every: int = 50  # instances per worker process; 0 = never restart
    progress: str = "auto"  # "auto" (bar on a terminal, lines otherwise), "bar", "lines", "protocol", "none"
    in_process: bool = False  # render in this process (inside Blender's own Python)
    worker_python: str | None = None  # interpreter with bpy for the workers (default: this one)
    stream: IO[str] | None = None  # where progress and warnings go (default sys.stderr)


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
        mem = f", peak worker memory {self.peak_worker_rss_mb:.0f} MB" if self.peak_worker_rss_mb else ""
        failed = f", {len(self.failed)} failed" if self.failed else ""
        return (
            f"{self.out}: {self.complete}/{self.planned} instances complete "
            f"({self.rendered} rendered now, {self.skipped} already there{failed}); "
            f"{self.views} views in {self.wall_s:.1f} s = {self.views_per_s:.2f} views/s{mem}"
        )


class _Interrupted(BaseException):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _job_message(inst: PlannedInstance, out: Path, settings: RenderSettings) -> dict[str, Any]:
    return {
        "type": "job",
        "id": inst.id,
        "class": inst.class_name,
        "index": inst.index,
        "seed": inst.seed,
        "out": str(out / inst.class_name / inst.id.split("/")[1]),
        "settings": settings.to_dict(),
    }


def _is_dataset_leftover(p: Path) -> bool:
    return p.name.startswith(TMP_PREFIX) or p.name in (MANIFEST_LOCK, RUN_LOCK) or (
        p.name.startswith(".datagen-shard-") and p.name.endswith(".lock")
    )


def _open_existing(out: Path, job: JobSpec) -> tuple[dict[str, Any] | None, list[str]]:
    """Check ``out`` before anything is written; return its manifest (or None) and warnings."""
    if out.exists() and not out.is_dir():
        raise PipelineError(f"{out}: exists and is not a directory")
    manifest_path = out / MANIFEST
    if not manifest_path.exists():
        if out.is_dir():
            foreign = [p.name for p in out.iterdir() if not _is_dataset_leftover(p)]
            if foreign:
                raise PipelineError(
                    f"{out}: not empty and not a datagen dataset (no {MANIFEST}; found "
                    f"{', '.join(sorted(foreign)[:3])}{'...' if len(foreign) > 3 else ''}); "
                    "choose a new or empty folder"
                )
        return None, []
    doc = validate_manifest(read_json(manifest_path), manifest_path)
    _check_compatible(doc, manifest_path, job)
    warnings = []
    gen = doc.get("generator", {}).get("version")
    if gen != __version__:
        warnings.append(
            f"{manifest_path}: made by datagen {gen}, this is {__version__}; new instances may differ in style"
        )
    return doc, warnings


def _check_compatible(doc: dict[str, Any], manifest_path: Path, job: JobSpec) -> None:
    """Refuse to add to a dataset made with another seed or other settings."""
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
    existing, warnings = _open_existing(out, job)

    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    run_lock = _FileLock(out / RUN_LOCK)
    shard_lock: _FileLock | None = None
    # Unsharded runs own the whole folder; shards share it but each shard runs once at a time.
    if not run_lock.acquire(shared=options.shard is not None, blocking=False):
        raise PipelineError(
            f"{out}: another datagen render is writing this dataset; wait for it to finish "
            "(shards of one job may run at the same time, but not beside an unsharded run)"
        )
    try:
        if options.shard is not None:
            i, n = options.shard
            shard_lock = _FileLock(out / f".datagen-shard-{i}-of-{n}.lock")
            if not shard_lock.acquire(blocking=False):
                raise PipelineError(f"{out}: shard {i}/{n} is already being rendered by another process")
        return _run(out, job, options, stream, mine, existing, warnings, options.shard is None, t0, run_job)
    finally:
        if shard_lock is not None:
            shard_lock.release()
        run_lock.release()
        # Only an unsharded run held the folder alone; a shard leaves the (hidden) lock files,
        # which a concurrent shard may be holding.
        if options.shard is None and not (out / MANIFEST).exists():
            _remove_empty_dataset(out, created)


def _remove_empty_dataset(out: Path, created: bool) -> None:
    """Remove what a run that never got going left: lock files, and the folder if it made it."""
    for p in out.iterdir():
        if _is_dataset_leftover(p) and p.is_file():
            p.unlink(missing_ok=True)
    if created:
        with contextlib.suppress(OSError):
            out.rmdir()  # only if empty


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
    classes = sorted({p.class_name for p in plan(job)} | set(existing["classes"] if existing else []))
    base = existing or new_manifest(
        seed=job.seed,
        settings=job.settings.to_dict(),
        classes=classes,
        generator_version=__version__,
        blender_version=None,
        extra={"runs": []},
    )
    store = ManifestStore(out, base, check=lambda doc: _check_compatible(doc, out / MANIFEST, job))
    with store._lock.held():
        _cleanup_temporaries(out, mine, owns_folder)

    # Resume: what is already there, and records lost between a rename and a manifest write.
    todo, recovered = _reconcile(out, mine, store)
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
        if os.environ.get(PROGRESS_PROTOCOL_ENV):
            mode = "protocol"
        else:
            mode = "bar" if getattr(stream, "isatty", lambda: False)() else "lines"
    progress = _Progress(mode, len(mine), summary.skipped, stream)
    peaks: list[float] = []
    interrupted: int | None = None
    old_handlers = _install_signal_handlers()
    try:
        if todo:
            if options.in_process:
                _render_in_process(out, job, todo, store, summary, progress, peaks, run_job)
            else:
                _render_with_workers(out, job, options, todo, store, summary, progress, peaks)
    except (KeyboardInterrupt, _Interrupted) as e:
        interrupted = e.signum if isinstance(e, _Interrupted) else signal.SIGINT
    finally:
        # Cleanup must not be cut short by a second Ctrl-C: it is quick and bounded.
        _ignore_signals()
        try:
            progress.close()
            with store._lock.held():
                _cleanup_temporaries(out, mine, False)  # what SIGKILLed workers left
            _, late = _reconcile(out, mine, store)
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
                    complete = sorted(i for i, r in doc["instances"].items() if r.get("status") == "complete")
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
    }


def _reconcile(
    out: Path, mine: list[PlannedInstance], store: ManifestStore
) -> tuple[list[PlannedInstance], dict[str, dict[str, Any]]]:
    """Split ``mine`` into (still to render, records rebuilt for complete but unrecorded ones)."""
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


def _handle_result(
    inst: PlannedInstance,
    msg: dict[str, Any],
    store: ManifestStore,
    summary: RunSummary,
    progress: _Progress,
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
        store.set_records({inst.id: {"seed": inst.seed, "status": "failed", "error": error[-1],
                                     "traceback": msg.get("traceback")}})
        summary.failed[inst.id] = error[-1]
        progress.advance(inst.id, "FAILED", 0)
        progress.note(f"warning: {inst.id} (seed {inst.seed}) failed: {error[-1]}")


def _render_in_process(
    out: Path,
    job: JobSpec,
    todo: list[PlannedInstance],
    store: ManifestStore,
    summary: RunSummary,
    progress: _Progress,
    peaks: list[float],
    run_job: Callable[..., dict[str, Any]] | None,
) -> None:
    quiet: Callable[[], contextlib.AbstractContextManager[None]] = contextlib.nullcontext
    if run_job is None:
        from .blender.worker import blender_stdout_silenced, run_job

        quiet = blender_stdout_silenced
    for inst in todo:
        with quiet():
            msg = run_job(_job_message(inst, out, job.settings),
                          progress=lambda done, total, i=inst.id: progress.view_done(i))
        _handle_result(inst, msg, store, summary, progress, peaks)


def _render_with_workers(
    out: Path,
    job: JobSpec,
    options: RunOptions,
    todo: list[PlannedInstance],
    store: ManifestStore,
    summary: RunSummary,
    progress: _Progress,
    peaks: list[float],
) -> None:
    cmd = worker_command(options.worker_python)
    env = worker_env()
    events: queue.Queue = queue.Queue()
    pending = deque(todo)
    workers: list[_Worker] = []
    retired: list[_Worker] = []  # left after their Kth instance; may still be exiting
    n_slots = min(options.workers, len(todo))
    next_slot = 0

    def spawn() -> None:
        nonlocal next_slot
        workers.append(_Worker(next_slot, cmd, env, events))
        next_slot += 1
        summary.worker_starts += 1

    try:
        for _ in range(n_slots):
            spawn()
        while pending or any(w.job is not None for w in workers):
            for w in workers:
                if w.hello is not None and w.job is None and not w.retiring and pending:
                    inst = pending.popleft()
                    w.send(inst, _job_message(inst, out, job.settings))
            try:
                w, msg = events.get(timeout=0.25)
            except queue.Empty:
                continue
            if msg is None:  # the worker exited
                if w.retiring:
                    continue  # a periodic restart (already replaced) or the end of the run
                workers.remove(w)
                if w.hello is None:
                    raise PipelineError(
                        f"worker failed to start ({' '.join(cmd)}; exit code {w.proc.returncode}):\n"
                        + w.tail_text()
                    )
                if w.job is not None:
                    inst, w.job = w.job, None
                    _handle_result(inst, {"type": "error", "error": (
                        f"worker exited with code {w.proc.returncode} while rendering it; "
                        f"last output: {w.tail_text(3)!r}"), "traceback": w.tail_text(40)},
                        store, summary, progress, peaks)
                if pending and len(workers) < n_slots:
                    spawn()
                continue
            kind = msg.get("type")
            if kind == "hello":
                w.hello = msg
                if msg.get("blender_version") and not summary.blender_version:
                    summary.blender_version = msg["blender_version"]
                    with store.locked() as doc:
                        doc["blender_version"] = doc.get("blender_version") or summary.blender_version
                continue
            if w.job is None or msg.get("id") != w.job.id:
                continue  # a stray message
            if kind == "progress":
                progress.view_done(w.job.id)
                continue
            if kind not in ("result", "error"):
                continue
            inst, w.job = w.job, None
            w.done += 1
            _handle_result(inst, msg, store, summary, progress, peaks)
            if options.restart_every and w.done >= options.restart_every:
                # Bound Blender's leaks: this worker leaves after its Kth instance, a fresh one
                # takes its place.
                w.retire()
                workers.remove(w)
                retired[:] = [r for r in retired if r.out_thread.is_alive()]  # gone and cleaned up
                retired.append(w)
                if pending:
                    spawn()
                threading.Thread(target=w.proc.wait, daemon=True).start()
    finally:
        _stop_workers(workers, events, store, summary, progress, peaks, retired)


def _stop_workers(
    workers: list[_Worker],
    events: queue.Queue,
    store: ManifestStore,
    summary: RunSummary,
    progress: _Progress,
    peaks: list[float],
    retired: list[_Worker] | None = None,
) -> None:
    """Stop every worker (normal end, error or interrupt), keep the results they still sent,
    and remove the workers' temporary folders (retired workers' too, once they have exited)."""
    _ignore_signals()  # a second Ctrl-C must not cut the (bounded) shutdown short
    for w in workers:
        w.retire()
        if w.job is not None:
            w.terminate()  # its render is abandoned; atomic_instance_dir cleans up
    deadline = time.monotonic() + STOP_GRACE_S
    everyone = [*workers, *(retired or [])]
    for w in everyone:
        try:
            w.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            w.kill()
            w.proc.wait()
    for w in everyone:
        w.out_thread.join(timeout=2.0)  # it may still be passing on the worker's last reply
        w.cleanup()
    # Results that arrived while we were stopping: those instances are complete, record them.
    while True:
        try:
            w, msg = events.get_nowait()
        except queue.Empty:
            break
        if msg and msg.get("type") in ("result",) and w.job is not None and msg.get("id") == w.job.id:
            inst, w.job = w.job, None
            _handle_result(inst, msg, store, summary, progress, peaks)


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


__all__ = [
    "ROOM_CLASS",
    "DatasetError",
    "ManifestStore",
    "PipelineError",
    "PlannedInstance",
    "RunOptions",
    "RunSummary",
    "instance_id",
    "instance_seed",
    "parse_shard",
    "plan",
    "record_from_directory",
    "render_dataset",
    "settings_differences",
    "shard",
    "worker_command",
]
