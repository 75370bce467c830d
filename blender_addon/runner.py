"""Jobs as Blender sees them: one job per slot, a ``bpy.app.timers`` tick that polls them and
mirrors their state into ``WindowManager.neural_scenes_jobs`` (drawn by the panel as a progress
bar), and a completion callback run on Blender's main thread (e.g. import the bundle a
reconstruction wrote).

Headless (``blender --background``, the bpy module) there is no event loop, so timers never fire:
operators then :func:`wait` for the job, or a script calls :func:`tick` itself.
"""

from __future__ import annotations

import contextlib
import traceback
from collections.abc import Callable

import bpy

from . import jobs

SLOTS = ("dataset", "selection", "reconstruct", "setup")
TICK_SECONDS = 0.25

#: on_done callbacks return a message for the UI (or raise: the message becomes an error).
OnDone = Callable[[jobs.Job], str | None]
#: on_end callbacks clean up after a job, however it ended (finished, failed, cancelled).
OnEnd = Callable[[jobs.Job], None]

_jobs: dict[str, jobs.Job] = {}
_on_done: dict[str, OnDone] = {}
_on_end: dict[str, OnEnd] = {}
_after: dict[str, tuple[str, str]] = {}  # slot -> (state, message) after the callback ran


class NS_JobItem(bpy.types.PropertyGroup):
    """UI mirror of one job (WindowManager data is not saved in .blend files)."""

    slot: bpy.props.StringProperty()  # type: ignore[valid-type]
    label: bpy.props.StringProperty()  # type: ignore[valid-type]
    state: bpy.props.StringProperty(default="")  # type: ignore[valid-type]
    progress: bpy.props.FloatProperty(min=0.0, max=1.0, subtype="FACTOR")  # type: ignore[valid-type]
    known_total: bpy.props.BoolProperty(default=False)  # type: ignore[valid-type]
    message: bpy.props.StringProperty()  # type: ignore[valid-type]
    log_path: bpy.props.StringProperty(subtype="FILE_PATH")  # type: ignore[valid-type]
    pid: bpy.props.IntProperty(default=0)  # type: ignore[valid-type]


def get(slot: str) -> jobs.Job | None:
    return _jobs.get(slot)


def is_running(slot: str) -> bool:
    job = _jobs.get(slot)
    return job is not None and not job.done


def start(
    slot: str, job: jobs.Job, on_done: OnDone | None = None, on_end: OnEnd | None = None
) -> jobs.Job:
    """Register a started job under ``slot`` (one job per slot) and make sure the timer runs.

    ``on_done(job)`` runs once when the job FINISHED (its message is shown; raising fails the
    job); ``on_end(job)`` runs once after that, whatever the outcome (failed, cancelled, the
    add-on disabled), for clean-up such as removing a temporary dataset.
    """
    if slot not in SLOTS:
        raise ValueError(f"unknown job slot {slot!r}; expected one of {SLOTS}")
    if is_running(slot):
        job.cancel()
        if on_end is not None:
            on_end(job)
        raise RuntimeError(f"a {slot} job is already running; cancel it first")
    _jobs[slot] = job
    _after.pop(slot, None)
    for table, callback in ((_on_done, on_done), (_on_end, on_end)):
        if callback is not None:
            table[slot] = callback
        else:
            table.pop(slot, None)
    _sync(slot)
    if not bpy.app.timers.is_registered(tick):
        bpy.app.timers.register(tick, first_interval=TICK_SECONDS, persistent=True)
    return job


@contextlib.contextmanager
def _window_context():
    """Timers run without a window in the context; importers and renders called from one get
    the first window's (no-op headless, where there is none or it is already set)."""
    ctx = bpy.context
    wm = getattr(ctx, "window_manager", None)
    windows = list(getattr(wm, "windows", []) or [])
    if getattr(ctx, "window", None) is None and windows and hasattr(ctx, "temp_override"):
        win = windows[0]
        with ctx.temp_override(window=win, screen=win.screen, scene=win.scene):
            yield
    else:
        yield


def _finish(slot: str) -> None:
    """Run the completion callback once, on the main thread, then the clean-up callback."""
    job = _jobs[slot]
    callback = _on_done.pop(slot, None)
    try:
        if callback is None or job.state != jobs.FINISHED:
            return
        try:
            with _window_context():
                msg = callback(job)
            _after[slot] = (jobs.FINISHED, msg or "finished")
        except Exception as e:
            traceback.print_exc()
            _after[slot] = (jobs.FAILED, f"finished, then failed: {e}")
    finally:
        _end(slot)


def _end(slot: str) -> None:
    """Run the slot's clean-up callback once (a failing clean-up is printed, not raised)."""
    callback = _on_end.pop(slot, None)
    job = _jobs.get(slot)
    if callback is not None and job is not None:
        try:
            callback(job)
        except Exception:
            traceback.print_exc()


def poll(slot: str) -> str | None:
    """Poll one job once; returns its state (None when the slot is empty)."""
    job = _jobs.get(slot)
    if job is None:
        return None
    if not job.done:
        with _window_context():  # a step job may render or create data
            job.poll()
        if job.done:
            _finish(slot)
    _sync(slot)
    return job.state


def tick() -> float | None:
    """The timer function: poll every job; keep ticking while any runs."""
    running = False
    for slot in list(_jobs):
        poll(slot)
        running = running or not _jobs[slot].done
    _redraw()
    return TICK_SECONDS if running else None


def wait(slot: str, timeout: float | None = None) -> jobs.Job:
    """Block until the slot's job is done (headless runs), then run its callback."""
    job = _jobs[slot]
    job.wait(timeout=timeout, on_poll=lambda j: _sync(slot))
    _finish(slot)
    _sync(slot)
    return job


def cancel(slot: str) -> bool:
    job = _jobs.get(slot)
    if job is None or job.done:
        return False
    job.cancel()
    _on_done.pop(slot, None)
    _end(slot)
    _sync(slot)
    _redraw()
    return True


def cancel_all() -> None:
    """On unregister / exit: leave no orphaned children behind."""
    for slot in list(_jobs):
        with contextlib.suppress(Exception):
            cancel(slot)
    if bpy.app.timers.is_registered(tick):
        bpy.app.timers.unregister(tick)


def outcome(slot: str) -> tuple[str, str]:
    """(state, message) as shown in the UI, the callback's outcome included."""
    job = _jobs.get(slot)
    if job is None:
        return "", ""
    if slot in _after:
        return _after[slot]
    return job.state, job.message


def _item(slot: str):  # -> NS_JobItem | None
    wm = getattr(bpy.context, "window_manager", None)
    items = getattr(wm, "neural_scenes_jobs", None)
    if items is None:
        return None
    for it in items:
        if it.slot == slot:
            return it
    it = items.add()
    it.slot = slot
    return it


def _sync(slot: str) -> None:
    job = _jobs.get(slot)
    it = _item(slot)
    if job is None or it is None:
        return
    state, message = outcome(slot)
    it.label = job.label
    it.state = state
    frac = job.fraction
    it.known_total = frac is not None
    it.progress = frac or 0.0
    it.message = message[:1000]
    it.log_path = str(job.log_path or "")
    it.pid = int(getattr(job, "pid", 0) or 0)


def _redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    for window in getattr(wm, "windows", []):
        screen = window.screen
        for area in getattr(screen, "areas", []):
            if area.type == "VIEW_3D":
                area.tag_redraw()


_classes = (NS_JobItem,)


def register() -> None:
    for c in _classes:
        bpy.utils.register_class(c)
    bpy.types.WindowManager.neural_scenes_jobs = bpy.props.CollectionProperty(type=NS_JobItem)


def unregister() -> None:
    cancel_all()
    _jobs.clear()
    _on_done.clear()
    _on_end.clear()
    _after.clear()
    del bpy.types.WindowManager.neural_scenes_jobs
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
