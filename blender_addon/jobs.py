"""Background jobs: child processes (and in-process step jobs) with progress, cancel and a log.

This module imports the standard library and ``datagen.progress`` (itself stdlib-only) and no
bpy, so it is testable anywhere and the same code drives jobs from the UI timer, a modal loop or a
headless script.

Progress protocol (:mod:`datagen.progress`, the one implementation that datagen, core and this
module share; documented in ``docs/ADDON.md``): a child reports progress by printing lines

    NS_PROGRESS <done> <total> <message...>
    NS_ERROR <message...>

on stdout or stderr (flushed). ``total`` may be ``0`` or ``?`` when unknown. Everything else goes
to the log unchanged. tqdm bars (``desc:  45%|####      | 9/20 [00:01<00:02, 8.1it/s]``) and the
CLIs' one-line ``error: ...`` lines are understood too; an ``NS_ERROR`` line wins over those.

Why a log file instead of a pipe: a pipe must be drained or the child blocks once it is full, which
needs a reader thread per job; a file never blocks the child, survives Blender, and reading it
incrementally by offset is all the poller has to do.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

# The protocol; ERROR_TAG, PROGRESS_TAG and progress_line are here for callers of this module.
from ..datagen.progress import (
    ERROR_TAG,  # noqa: F401
    PROGRESS_TAG,  # noqa: F401
    PROTOCOL_ENV,
    PROTOCOL_VERSION,
    Progress,
    error_line,
    parse_error,
    parse_error_tag,
    parse_progress,
    progress_line,  # noqa: F401
)

RUNNING, FINISHED, FAILED, CANCELLED = "RUNNING", "FINISHED", "FAILED", "CANCELLED"
DONE_STATES = (FINISHED, FAILED, CANCELLED)


@dataclass(frozen=True)
class Waiting(Progress):
    """Yielded by a step generator that did no work this step (it is waiting on a child process),
    so :meth:`StepJob.wait` sleeps instead of spinning."""


class LogFollower:
    """Reads a growing log file by offset and yields complete lines.

    ``\\r`` ends a line too: tqdm redraws its bar with carriage returns.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.offset = 0
        self._partial = ""

    def read_lines(self, final: bool = False) -> list[str]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self.offset += len(data)
        text = self._partial + data.decode("utf-8", errors="replace")
        parts = re.split(r"\r\n|\r|\n", text)
        self._partial = "" if final else parts.pop()
        return [p for p in parts if p]


class Job:
    """Base class: something long that reports progress, can be polled and cancelled."""

    kind = "job"

    def __init__(self, label: str, log_path: Path | None = None) -> None:
        self.label = label
        self.log_path = None if log_path is None else Path(log_path)
        self.state = RUNNING
        self.progress: Progress | None = None
        self.error: str | None = None
        self.started = time.monotonic()
        self.ended: float | None = None
        self.tail: deque[str] = deque(maxlen=20)  # last output lines, for error messages

    # subclasses implement _poll and _cancel
    def _poll(self) -> None:
        raise NotImplementedError

    def _cancel(self) -> None:
        raise NotImplementedError

    @property
    def done(self) -> bool:
        return self.state in DONE_STATES

    @property
    def fraction(self) -> float | None:
        if self.state == FINISHED:
            return 1.0
        return None if self.progress is None else self.progress.fraction

    @property
    def message(self) -> str:
        """One line for the UI: the state, the progress message or the error."""
        if self.state == FAILED:
            return f"failed: {self.error or 'see the log'}"
        if self.state == CANCELLED:
            return "cancelled"
        if self.state == FINISHED:
            return "finished"
        if self.progress is None:
            return "starting"
        p = self.progress
        count = f"{p.done:g}/{p.total:g}" if p.total else f"{p.done:g}"
        return f"{p.message} {count}".strip()

    def poll(self) -> str:
        """Advance / check the job once; returns its state. Never raises for the job's own
        failures: those become state FAILED with :attr:`error` set."""
        if not self.done:
            try:
                self._poll()
            except Exception as e:  # a job that blows up must not take the UI timer with it
                self._finish(FAILED, f"{type(e).__name__}: {e}")
        return self.state

    def cancel(self) -> None:
        if not self.done:
            try:
                self._cancel()
            finally:
                self._finish(CANCELLED)

    def wait(
        self,
        timeout: float | None = None,
        interval: float = 0.1,
        on_poll: Callable[[Job], None] | None = None,
    ) -> str:
        """Poll until done (headless use). On timeout the job is cancelled and TimeoutError raised."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() not in DONE_STATES:
            if on_poll is not None:
                on_poll(self)
            if deadline is not None and time.monotonic() > deadline:
                self.cancel()
                raise TimeoutError(f"{self.label}: still running after {timeout:g} s (cancelled)")
            self._idle(interval)
        if on_poll is not None:
            on_poll(self)
        return self.state

    def _idle(self, interval: float) -> None:
        time.sleep(interval)

    def _finish(self, state: str, error: str | None = None) -> None:
        if self.done:
            return
        self.state = state
        if error is not None:
            self.error = error
        self.ended = time.monotonic()


class ProcessJob(Job):
    """A child process in its own process group, output to ``log_path``."""

    kind = "process"

    def __init__(
        self,
        cmd: Sequence[str],
        log_path: Path,
        *,
        label: str = "",
        env: dict[str, str] | None = None,
        cwd: str | os.PathLike[str] | None = None,
        grace: float = 3.0,
    ) -> None:
        super().__init__(label or Path(cmd[0]).name, log_path)
        assert self.log_path is not None
        self.cmd = [str(c) for c in cmd]
        self.grace = grace
        self.returncode: int | None = None
        self._tagged_error = False  # an NS_ERROR line was seen
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "w", encoding="utf-8") as log:
            # The command first, so a failed job's log says exactly what ran.
            log.write(f"# {shlex.join(self.cmd)}\n")
            if cwd:
                log.write(f"# cwd: {cwd}\n")
        self._follower = LogFollower(self.log_path)
        self._follower.read_lines()  # skip our own header
        kwargs: dict = {}
        if os.name == "posix":
            kwargs["start_new_session"] = True  # own process group: cancel reaches grandchildren
        else:
            kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP  # type: ignore[attr-defined]
        log = open(self.log_path, "ab")
        try:
            self.proc = subprocess.Popen(
                self.cmd,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                cwd=cwd,
                **kwargs,
            )
        finally:
            log.close()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self, final: bool = False) -> None:
        for line in self._follower.read_lines(final=final):
            p = parse_progress(line)
            if p is not None:
                self.progress = p
                continue
            tagged = parse_error_tag(line)
            if tagged is not None:  # the child's own word on its error: kept over heuristics
                self.error, self._tagged_error = tagged, True
            elif not self._tagged_error:
                err = parse_error(line)
                if err is not None:
                    self.error = err
            self.tail.append(line)

    def _poll(self) -> None:
        self._read()
        rc = self.proc.poll()
        if rc is None:
            return
        self.returncode = rc
        self._read(final=True)
        if rc == 0:
            self._finish(FINISHED)
        else:
            last = self.error or (self.tail[-1] if self.tail else "")
            self._finish(FAILED, f"exit code {rc}" + (f": {last}" if last else ""))

    def _cancel(self) -> None:
        terminate_process_group(self.proc, self.grace)
        self.returncode = self.proc.returncode
        self._read(final=True)


def terminate_process_group(proc: subprocess.Popen, grace: float = 3.0) -> None:
    """SIGTERM the child's whole process group, SIGKILL it after ``grace`` seconds, reap it."""
    if os.name == "posix":
        try:
            pgid = os.getpgid(proc.pid)
        except ProcessLookupError:
            pgid = None
        if pgid is not None and pgid != os.getpgid(0):  # never signal our own group
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pgid, signal.SIGTERM)
            try:
                proc.wait(grace)
            except subprocess.TimeoutExpired:
                pass
            # Grandchildren may ignore SIGTERM or outlive the leader: kill what is left of the group.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pgid, signal.SIGKILL)
        else:
            proc.kill()
    else:
        proc.terminate()
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(grace)


class StepJob(Job):
    """An in-process job: a generator that does one unit of work per ``next()`` and yields a
    :class:`Progress`. One poll = one step, so a UI timer stays responsive between steps.

    Cancelling closes the generator, so its ``finally`` blocks clean up (restore the scene,
    delete half-written output).
    """

    kind = "steps"

    def __init__(self, steps: Iterator[Progress], label: str, log_path: Path | None = None) -> None:
        super().__init__(label, log_path)
        self._steps = steps
        self._waiting = False
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self.log_path.write_text(f"# {label}\n", encoding="utf-8")

    def _poll(self) -> None:
        try:
            p = next(self._steps)
        except StopIteration:
            self._finish(FINISHED)
            return
        self._waiting = isinstance(p, Waiting)
        if isinstance(p, Progress):
            changed = p != self.progress
            self.progress = p
            if changed:
                self._log(self.message)

    def _cancel(self) -> None:
        close = getattr(self._steps, "close", None)
        if close is not None:
            close()

    def _idle(self, interval: float) -> None:
        if self._waiting:  # otherwise the next poll does the next step at once
            time.sleep(interval)

    def _log(self, line: str) -> None:
        self.tail.append(line)
        if self.log_path is not None:
            with contextlib.suppress(OSError), open(self.log_path, "a", encoding="utf-8") as f:
                f.write(line + "\n")

    def _finish(self, state: str, error: str | None = None) -> None:
        super()._finish(state, error)
        if error:
            self._log(error_line(error))


def follow(job: ProcessJob, message: str = "") -> Iterator[Progress]:
    """Step-generator adapter: poll a child until it ends, yielding its progress as
    :class:`Waiting`; raise RuntimeError if it fails. Closing the generator cancels the child."""
    try:
        while job.poll() == RUNNING:
            p = job.progress
            yield Waiting(
                p.done if p else 0, p.total if p else None, (p.message if p else "") or message
            )
        if job.state != FINISHED:
            raise RuntimeError(f"{job.label} {job.message} (log: {job.log_path})")
    finally:
        job.cancel()  # no-op when it already ended


# ----------------------------------------------------------------------------------------------
# Command lines: each one function, so adapting to a changed CLI is a one-place edit.


def child_env(
    pythonpath: Sequence[str | os.PathLike[str]] = (), base: dict[str, str] | None = None
) -> dict[str, str]:
    """Environment for a child: ``pythonpath`` entries first on PYTHONPATH (so ``-m datagen``
    resolves to the extension's own copy), unbuffered output (progress arrives as it happens),
    no user site-packages (a ``~/.local`` numpy must not shadow Blender's), no working
    directory on ``sys.path`` (``PYTHONSAFEPATH``: a ``core/`` or ``datagen/`` folder where Blender
    was started must not shadow the extension's) and the protocol flag."""
    env = dict(os.environ if base is None else base)
    parts = [str(p) for p in pythonpath]
    if env.get("PYTHONPATH"):
        parts.append(env["PYTHONPATH"])
    if parts:
        env["PYTHONPATH"] = os.pathsep.join(parts)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONNOUSERSITE"] = "1"
    env["PYTHONSAFEPATH"] = "1"
    env[PROTOCOL_ENV] = PROTOCOL_VERSION
    return env


def blender_script_launcher(blender: str, script: str | os.PathLike[str]) -> list[str]:
    """Run a script inside a Blender binary, its arguments after ``--`` (append them to this).

    For datagen that script is ``datagen/blender/entry.py``, which takes exactly the arguments of
    ``python -m datagen`` (Blender's bundled Python has bpy built in but cannot ``import bpy`` as a
    plain interpreter, so ``<bundled python> -m datagen`` would not work).
    ``--python-use-system-env`` lets the child's Python read PYTHONPATH, which carries the
    extension's wheels (``--factory-startup`` loads no extensions, so Blender would not add them).
    """
    return [
        blender,
        "--background",
        "--factory-startup",
        "--python-use-system-env",
        "--python-exit-code",
        "1",
        "--python",
        str(script),
        "--",
    ]


def datagen_render_command(
    launcher: Sequence[str],
    *,
    out: str | os.PathLike[str],
    classes: Sequence[str],
    instances: int,
    views: int,
    resolution: int,
    seed: int,
    samples: int | None = None,
    extra: Sequence[str] = (),
) -> list[str]:
    """``<launcher> render --out OUT --classes a,b --instances N --views V --resolution R --seed S``.

    ``launcher`` is ``[python, "-m", "datagen"]`` or :func:`blender_script_launcher` (flags as in
    docs/DATAGEN.md; the output folder goes as ``--out``).
    """
    cmd = [
        *launcher,
        "render",
        "--out", str(out),
        "--classes", ",".join(classes),
        "--instances", str(int(instances)),
        "--views", str(int(views)),
        "--resolution", str(int(resolution)),
        "--seed", str(int(seed)),
    ]  # fmt: skip
    if samples is not None:
        cmd += ["--samples", str(int(samples))]
    return [*cmd, *extra]


def core_reconstruct_command(
    python: str,
    *,
    checkpoint: str | os.PathLike[str] | None,
    dataset: str | os.PathLike[str],
    instance: str,
    out: str | os.PathLike[str],
    model: str | None = None,
    method: str | None = None,
    device: str | None = None,
    progress_lines: bool = True,
    extra: Sequence[str] = (),
) -> list[str]:
    """``<python> -m core reconstruct (--checkpoint CKPT | --model NAME) --dataset DS --instance ID --out BUNDLE
    [--progress-lines] [--method M] [--device D]`` (docs/CORE.md).

    With one ``--instance``, core writes the bundle into ``--out`` itself. ``--progress-lines``
    makes core print the protocol's NS_PROGRESS lines. ``method`` is passed only when given (the
    checkpoint records it; core then checks they agree), ``device`` likewise. ``model`` names a
    shipped model (``--model NAME``) and replaces ``checkpoint``; with neither, ``method`` must
    be one that needs no training (``--method sap``).
    """
    if model is not None and checkpoint is not None:
        raise ValueError("give exactly one of checkpoint and model")
    if model is None and checkpoint is None and not method:
        raise ValueError("give a checkpoint, a model, or a method that needs no training")
    which = (
        ["--model", model]
        if model is not None
        else ["--checkpoint", str(checkpoint)]
        if checkpoint is not None
        else []
    )
    cmd = [
        python, "-m", "core", "reconstruct",
        *which,
        "--dataset", str(dataset),
        "--instance", instance,
        "--out", str(out),
    ]  # fmt: skip
    if progress_lines:
        cmd.append("--progress-lines")
    if method:
        cmd += ["--method", method]
    if device:
        cmd += ["--device", device]
    return [*cmd, *extra]


def log_path_for(log_dir: str | os.PathLike[str], slot: str) -> Path:
    """A fresh log file name: ``<log_dir>/<slot>-<YYYYmmdd-HHMMSS>-<pid>.log``."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = Path(log_dir) / f"{slot}-{stamp}-{os.getpid()}.log"
    n = 1
    while path.exists():
        path = Path(log_dir) / f"{slot}-{stamp}-{os.getpid()}-{n}.log"
        n += 1
    return path


def python_can_import(python: str, module: str, timeout: float = 60.0) -> bool:
    """Whether ``python -c 'import module'`` succeeds (slow for bpy/torch: cache the answer)."""
    try:
        r = subprocess.run([python, "-c", f"import {module}"], capture_output=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def running_python() -> str:
    return sys.executable
