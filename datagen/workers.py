"""The render workers: W Blender processes fed one instance at a time (bpy-free, stdlib only).

A worker is ``python -m datagen.blender.worker`` (inside a Blender executable: a further
``blender --background ... entry.py -- --worker``, :func:`worker_command`), one Blender per process
because bpy is a process-wide singleton that leaks memory over many scenes. :class:`WorkerPool`
keeps W of them busy, sends each a job (:mod:`datagen.worker_protocol`) when it is free, replaces
each after ``restart_every`` instances (bounding Blender's memory) and after a crash, and stops
them (SIGTERM, then SIGKILL after :data:`STOP_GRACE_S`). What the replies mean for the dataset
(records, progress) is the caller's: the pool hands them to its callbacks.

Workers run in their own session, so a Ctrl-C at the terminal reaches only the coordinator, which
then stops them in order. Each gets a temporary root of its own, ``ns-worker-<coordinator pid>-*``
in the coordinator's temporary directory, as TMPDIR (Blender's session folder ``blender_*`` and
Python's temporaries land there); once the worker has exited, however it ended (kill -9
included), that root and the worker's render scratch folder are removed (:mod:`datagen.scratch`).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import PipelineError
from .scratch import (
    RENDER_SCRATCH_PREFIX,
    WORKER_TMP_PREFIX,
    make_owned_dir,
    scratch_base,
    sweep_dead_owned_dirs,
)
from .worker_protocol import DEVICE_ENV, decode

if TYPE_CHECKING:  # pragma: no cover
    from .planning import PlannedInstance

#: Grace period for workers to clean up after SIGTERM before they are killed.
STOP_GRACE_S = 5.0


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
    Blenders running the entry script in worker mode, with ``--python-use-system-env`` so that
    their Python reads the PYTHONPATH :func:`worker_env` gives them (this package's folder, and
    the Blender extension's wheels when the add-on started the run: ``--factory-startup`` loads
    no extensions, so Blender would not add those itself).
    """
    pkg = Path(__file__).resolve().parent.name
    if python is None and inside_blender():
        entry = Path(__file__).resolve().parent / "blender" / "entry.py"
        return [
            sys.modules["bpy"].app.binary_path,
            "--background",
            "--factory-startup",
            "--python-use-system-env",
            "--python-exit-code",
            "1",
            "--python",
            str(entry),
            "--",
            "--worker",
        ]
    return [python or sys.executable, "-m", f"{pkg}.blender.worker"]


def worker_env() -> dict[str, str]:
    env = dict(os.environ)
    root = str(package_root())
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["DATAGEN_COORDINATOR_PID"] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


class Worker:
    """One worker subprocess: jobs as JSON lines on its stdin, replies on its stdout.

    Replies go to ``events`` as ``(worker, message)``; ``(worker, None)`` once it has exited (and
    :meth:`cleanup` has removed its temporary root and render scratch folder).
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
        env = {
            **env,
            "TMPDIR": str(self.tmp_root),
            "TEMP": str(self.tmp_root),
            "TMP": str(self.tmp_root),
        }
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
            msg = decode(line)
            if msg is not None:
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


Reply = Callable[["PlannedInstance", dict[str, Any]], None]


class WorkerPool:
    """Up to ``size`` workers rendering a list of instances; see the module docstring.

    ``on_hello(message)``: a worker is up (its hello names the Blender version);
    ``on_view(instance id)``: one more view of an instance in flight;
    ``on_reply(instance, message)``: an instance ended, with the worker's ``result`` or ``error``
    reply, or an ``error`` made here when its worker died while rendering it (that one carries
    ``"crashed": True``; a Ray task raises on it so that Ray retries the task).
    :attr:`starts` counts the worker processes started (restarts and replacements included).
    """

    def __init__(
        self,
        size: int,
        *,
        restart_every: int,
        python: str | None,
        on_hello: Callable[[dict[str, Any]], None],
        on_view: Callable[[str], None],
        on_reply: Reply,
        device: str = "cpu",
    ) -> None:
        self.size = size
        self.restart_every = restart_every
        self.cmd = worker_command(python)
        self.env = worker_env()
        self.env[DEVICE_ENV] = device  # "cpu" | "gpu" | "auto": the workers' Cycles device
        self.on_hello = on_hello
        self.on_view = on_view
        self.on_reply = on_reply
        self.events: queue.Queue = queue.Queue()
        self.workers: list[Worker] = []
        self.retired: list[Worker] = []  # left after their Kth instance; may still be exiting
        self.starts = 0

    def _spawn(self) -> None:
        self.workers.append(Worker(self.starts, self.cmd, self.env, self.events))
        self.starts += 1

    def run(
        self, todo: list[PlannedInstance], job_for: Callable[[PlannedInstance], dict[str, Any]]
    ) -> None:
        """Render ``todo`` (``job_for(instance)`` makes its job message); return when every
        instance has ended. Raises :class:`PipelineError` when a worker cannot start. Call
        :meth:`stop` afterwards, also after an exception."""
        pending = deque(todo)
        workers = self.workers
        n_slots = min(self.size, len(todo))
        for _ in range(n_slots):
            self._spawn()
        while pending or any(w.job is not None for w in workers):
            for w in workers:
                if w.hello is not None and w.job is None and not w.retiring and pending:
                    inst = pending.popleft()
                    w.send(inst, job_for(inst))
            try:
                w, msg = self.events.get(timeout=0.25)
            except queue.Empty:
                continue
            if msg is None:  # the worker exited
                if w.retiring:
                    continue  # a periodic restart (already replaced) or the end of the run
                workers.remove(w)
                if w.hello is None:
                    raise PipelineError(
                        f"worker failed to start ({' '.join(self.cmd)}; exit code {w.proc.returncode}):\n"
                        + w.tail_text()
                    )
                if w.job is not None:
                    inst, w.job = w.job, None
                    self.on_reply(
                        inst,
                        {
                            "type": "error",
                            "error": (
                                f"worker exited with code {w.proc.returncode} while rendering it; "
                                f"last output: {w.tail_text(3)!r}"
                            ),
                            "traceback": w.tail_text(40),
                            "crashed": True,
                        },
                    )
                if pending and len(workers) < n_slots:
                    self._spawn()
                continue
            kind = msg.get("type")
            if kind == "hello":
                w.hello = msg
                self.on_hello(msg)
                continue
            if w.job is None or msg.get("id") != w.job.id:
                continue  # a stray message
            if kind == "progress":
                self.on_view(w.job.id)
                continue
            if kind not in ("result", "error"):
                continue
            inst, w.job = w.job, None
            w.done += 1
            self.on_reply(inst, msg)
            if self.restart_every and w.done >= self.restart_every:
                # Bound Blender's leaks: this worker leaves after its Kth instance, a fresh one
                # takes its place.
                w.retire()
                workers.remove(w)
                self.retired[:] = [
                    r for r in self.retired if r.out_thread.is_alive()
                ]  # gone and cleaned up
                self.retired.append(w)
                if pending:
                    self._spawn()
                threading.Thread(target=w.proc.wait, daemon=True).start()

    def stop(self) -> None:
        """Stop every worker (normal end, error or interrupt), keep the results they still sent,
        and remove the workers' temporary folders (retired workers' too, once they have exited).

        Bounded: SIGTERM to a worker that is rendering, SIGKILL to any still there after
        :data:`STOP_GRACE_S`. The caller ignores signals meanwhile, so a second Ctrl-C cannot cut
        it short.
        """
        for w in self.workers:
            w.retire()
            if w.job is not None:
                w.terminate()  # its render is abandoned; atomic_instance_dir cleans up
        deadline = time.monotonic() + STOP_GRACE_S
        everyone = [*self.workers, *self.retired]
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
                w, msg = self.events.get_nowait()
            except queue.Empty:
                break
            if (
                msg
                and msg.get("type") in ("result",)
                and w.job is not None
                and msg.get("id") == w.job.id
            ):
                inst, w.job = w.job, None
                self.on_reply(inst, msg)
