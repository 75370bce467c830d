"""Operators: thin wrappers over importers, jobs and the selection renderer.

Every operator works from the UI and headless (``bpy.ops.ns.<name>(...)``, EXEC_DEFAULT). Bad input
is reported with ``self.report({'ERROR'}, "<file>: <problem>")`` and ``{'CANCELLED'}``, never a
traceback dialog; called from Python, Blender turns that report into a RuntimeError carrying the
message. Importers leave the file unchanged on any failure (see ``transaction``).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import bpy

from ..datagen.bundle import is_bundle_dir
from ..datagen.dataset import DatasetError, check_instance_id, check_replaceable, make_temp_dir
from . import importers, jobs, preferences, props, runner, selection_dataset
from .formats import InputError
from .setup_core import venv_python

#: The child script of "Set up reconstruction" (stdlib + datagen.progress; run by the base Python).
SETUP_SCRIPT = Path(__file__).resolve().parent / "setup_core.py"


def _run_reporting(op: bpy.types.Operator, fn: Callable[[], set[str]]) -> set[str]:
    """Run ``fn``; turn any failure into an ERROR report and CANCELLED."""
    try:
        return fn()
    except (DatasetError, InputError) as e:
        op.report({"ERROR"}, str(e))
    except (ValueError, OSError, RuntimeError, TimeoutError) as e:
        op.report({"ERROR"}, f"{type(e).__name__}: {e}" if not str(e) else str(e))
    except Exception as e:  # a bug: still no traceback dialog, but the console gets the trace
        traceback.print_exc()
        op.report({"ERROR"}, f"unexpected {type(e).__name__}: {e}")
    return {"CANCELLED"}


def _should_wait(mode: str) -> bool:
    return mode == "WAIT" or (mode == "AUTO" and bpy.app.background)


def _abspath(p: str) -> str:
    return bpy.path.abspath(p) if p else p


def _report_import(op: bpy.types.Operator, what: str, result: importers.ImportResult) -> None:
    for w in result.warnings:
        op.report({"WARNING"}, w)
    op.report(
        {"INFO"},
        f"Imported {what} into '{result.collection.name}': {len(result.meshes)} mesh object(s), "
        f"{len(result.cameras)} camera(s)",
    )


# ----------------------------------------------------------------------------------------------
# Import


class _ImportBase:
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 - Blender reads a plain set
    kind = "BUNDLE"
    uses_directory = False

    def _path(self) -> str:
        return _abspath(self.directory if self.uses_directory else self.filepath)

    def invoke(self, context: bpy.types.Context, event: Any) -> set[str]:
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        def run() -> set[str]:
            path = self._path()
            if not path:
                raise InputError(Path("."), "no file or folder given")
            options = props.import_options_from(self)
            if getattr(self, "file_root", ""):
                options = dataclasses.replace(options, file_root=_abspath(self.file_root))
            result = importers.IMPORTERS[self.kind](path, context, options)
            _report_import(self, path, result)
            return {"FINISHED"}

        return _run_reporting(self, run)

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        for k in props.import_option_props():
            layout.prop(self, k)
        if hasattr(self, "file_root"):
            layout.prop(self, "file_root")


#: NeRF files name their images; by default those must lie in the transforms.json's folder.
FILE_ROOT_PROP = bpy.props.StringProperty(
    name="Files under",
    description="Folder the files a transforms.json names must lie in (empty: the transforms.json's own folder)",
    subtype="DIR_PATH",
    default="",
)


def _import_operator(
    name: str,
    idname: str,
    label: str,
    kind: str,
    directory: bool,
    glob: str,
    extra: dict[str, Any] | None = None,
) -> type:
    annotations: dict[str, Any] = {**props.import_option_props(), **(extra or {})}
    if directory:
        annotations["directory"] = bpy.props.StringProperty(
            name="Folder", subtype="DIR_PATH", default=""
        )
    else:
        annotations["filepath"] = bpy.props.StringProperty(
            name="File", subtype="FILE_PATH", default=""
        )
        annotations["filter_glob"] = bpy.props.StringProperty(default=glob, options={"HIDDEN"})
    cls = type(
        name,
        (_ImportBase, bpy.types.Operator),
        {
            "bl_idname": idname,
            "bl_label": label,
            "bl_description": f"Import {label.removeprefix('Import ')}: cameras with exact intrinsics and poses",
            "kind": kind,
            "uses_directory": directory,
            "__annotations__": annotations,
        },
    )
    return cls


NS_OT_import_bundle = _import_operator(
    "NS_OT_import_bundle",
    "ns.import_bundle",
    "Import Reconstruction Bundle",
    "BUNDLE",
    False,
    "bundle.json",
)
NS_OT_import_dataset_instance = _import_operator(
    "NS_OT_import_dataset_instance",
    "ns.import_dataset_instance",
    "Import Dataset Instance",
    "INSTANCE",
    True,
    "",
)
NS_OT_import_nerf = _import_operator(
    "NS_OT_import_nerf",
    "ns.import_nerf",
    "Import NeRF transforms.json",
    "NERF",
    False,
    "*.json",
    {"file_root": FILE_ROOT_PROP},
)
NS_OT_import_srn = _import_operator(
    "NS_OT_import_srn", "ns.import_srn", "Import SRN Folder", "SRN", True, ""
)


# ----------------------------------------------------------------------------------------------
# Jobs


def _finish_or_leave(op: bpy.types.Operator, slot: str, mode: str, timeout: float) -> set[str]:
    """Wait (headless) or return at once; report the outcome."""
    job = runner.get(slot)
    assert job is not None
    if not _should_wait(mode):
        pid = getattr(job, "pid", None)
        op.report(
            {"INFO"},
            f"{job.label} started" + (f" (pid {pid})" if pid else "") + f"; log: {job.log_path}",
        )
        return {"FINISHED"}
    runner.wait(slot, timeout=timeout if timeout > 0 else None)
    state, message = runner.outcome(slot)
    if state != jobs.FINISHED:
        op.report({"ERROR"}, f"{job.label}: {message} (log: {job.log_path})")
        return {"CANCELLED"}
    op.report({"INFO"}, f"{job.label}: {message}")
    return {"FINISHED"}


# ----------------------------------------------------------------------------------------------
# Readiness: why a button cannot work yet. ``poll`` (greys the button, its tooltip says why via
# ``poll_message_set``) checks what the operator cannot be told: the interpreters, the libraries,
# the selection. The button's own settings (an empty output folder) are checked by
# ``*_settings_blocker``, which the panel uses to grey the button and the operator's
# ``description`` to explain it in the tooltip; execute still checks everything.


def _poll_with(cls: type, reason: str | None) -> bool:
    if reason:
        cls.poll_message_set(reason)
        return False
    return True


def _describe(cls: type, reason: str | None) -> str:
    doc = " ".join((cls.__doc__ or "").split())
    return f"{doc}.\nCannot run yet: {reason}" if reason else doc


def selection_blocker(context: bpy.types.Context, what: str = "render") -> str | None:
    """Why there is nothing to render or reconstruct in the selection (None: there is)."""
    objs = getattr(context, "selected_objects", None) or []
    if not any(o.type in selection_dataset.RENDERABLE for o in objs):
        return f"Select the objects to {what} (meshes, or vertices of a point cloud) in the 3D Viewport"
    return None


def dataset_settings_blocker(p: Any) -> str | None:
    """Why Render Dataset's settings ``p`` (operator properties or the panel's) cannot run."""
    if not p.out:
        return "Choose the Output folder to write the dataset into"
    if not any(c.strip() for c in p.classes.split(",")):
        return "Give at least one class (e.g. chair,mug)"
    return None


def selection_settings_blocker(context: bpy.types.Context, p: Any) -> str | None:
    return selection_blocker(context) or (
        None if p.out else "Choose the Output folder to write the instance into"
    )


def reconstruct_settings_blocker(context: bpy.types.Context, p: Any) -> str | None:
    """Why Reconstruct's settings ``p`` cannot run (the interpreter is poll's business)."""
    if p.source == "SELECTION":
        reason = selection_blocker(context, "reconstruct")
        if reason:
            return reason
    elif not p.dataset:
        return "Choose the Dataset folder that holds the instance"
    elif not p.instance:
        return "Name the Instance to reconstruct (<class>/<id>)"
    if not p.model.strip() and p.method not in props.TRAINING_FREE and not p.checkpoint:
        return "Choose a Checkpoint, name a Shipped model, or pick a method that needs none (SAP)"
    return None


class Prefixed:
    """The panel's settings (``Scene.neural_scenes``) seen with an operator's property names."""

    def __init__(self, settings: Any, prefix: str) -> None:
        self._settings, self._prefix = settings, prefix

    def __getattr__(self, name: str) -> Any:
        return getattr(self._settings, self._prefix + name)


def _require_dir(path: str, what: str) -> Path:
    if not path:
        raise InputError(Path("."), f"choose the {what}")
    return Path(path)


class NS_OT_render_dataset(bpy.types.Operator):
    """Render a procedural dataset with datagen in a background process"""

    bl_idname = "ns.render_dataset"
    bl_label = "Render Dataset"

    __annotations__ = {
        **props.dataset_props(),
        "mode": props.mode_prop(),
        "timeout": bpy.props.FloatProperty(
            name="Timeout", description="Seconds (Wait mode; 0 = none)", default=0.0, min=0.0
        ),
    }

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_with(cls, preferences.render_blocker(preferences.get_prefs(context)))

    @classmethod
    def description(cls, context: bpy.types.Context, properties: Any) -> str:
        return _describe(cls, dataset_settings_blocker(properties))

    def execute(self, context: bpy.types.Context) -> set[str]:
        def run() -> set[str]:
            out = _require_dir(_abspath(self.out), "output folder")
            classes = [c.strip() for c in self.classes.split(",") if c.strip()]
            if not classes:
                raise InputError(out, "give at least one class")
            prefs = preferences.get_prefs(context)
            cmd = jobs.datagen_render_command(
                preferences.datagen_launcher(prefs),
                out=out,
                classes=classes,
                instances=self.instances,
                views=self.views,
                resolution=self.resolution,
                seed=self.seed,
                samples=self.samples,
            )
            env = jobs.child_env(preferences.child_pythonpath(prefs))
            # The child's Blender gets extensions of its own (none): datagen resets it to factory
            # settings, and Blender then syncs the extensions' wheels to that state, which in
            # the shared folder would delete this add-on's wheels (those it runs with, on
            # PYTHONPATH) from under the user's Blender.
            scratch = make_temp_dir(None, "ns-child-extensions-")
            env["BLENDER_USER_EXTENSIONS"] = str(scratch)
            log = jobs.log_path_for(preferences.log_dir(prefs), "dataset")
            try:
                job = jobs.ProcessJob(cmd, log, label="render dataset", env=env)
            except BaseException:
                shutil.rmtree(scratch, ignore_errors=True)
                raise
            runner.start(
                "dataset",
                job,
                on_done=lambda j: f"dataset written to {out}",
                on_end=lambda j: shutil.rmtree(scratch, ignore_errors=True),
            )
            return _finish_or_leave(self, "dataset", self.mode, self.timeout)

        return _run_reporting(self, run)


def _import_after(
    path: Path,
    options: importers.ImportOptions,
    kind: str,
    keep_images_from: Path | None = None,
    anchor: str | None = None,
) -> Callable[[jobs.Job], str]:
    """A completion callback that imports what the job wrote. ``keep_images_from``: a folder about
    to be deleted (the selection's temporary dataset): images loaded from it are packed into the
    .blend file, so the imported cameras keep them. ``anchor``: the name of the object the result
    was made from; the imported meshes take its transform (:func:`adopt_transform`)."""

    def on_done(job: jobs.Job) -> str:
        result = importers.IMPORTERS[kind](path, bpy.context, options)
        if keep_images_from is not None:
            _pack_images_under(keep_images_from)
        source = bpy.data.objects.get(anchor) if anchor else None
        if source is not None:
            for obj in result.meshes:
                adopt_transform(obj, source)
        return f"imported {len(result.cameras)} camera(s), {len(result.meshes)} mesh object(s) into '{result.collection.name}'"

    return on_done


def adopt_transform(obj: Any, source: Any) -> None:
    """Give ``obj`` the transform of ``source`` without moving it in the world: its mesh data goes
    into ``source``'s local frame (``M^-1 @ obj.matrix_world``), its matrix becomes ``M``, and it is
    named after ``source``, so a surface made from an object sits beside it and moves like it
    (the same parent, location, rotation and scale). A singular ``M`` (a zero scale) is left."""
    M = source.matrix_world.copy()
    if abs(M.determinant()) < 1e-12:
        return
    obj.data.transform(M.inverted() @ obj.matrix_world)
    obj.matrix_world = M
    obj.name = f"{source.name} ({obj.name})"


def _pack_images_under(folder: Path) -> None:
    root = Path(folder).resolve()
    for img in bpy.data.images:
        if (
            img.packed_file is None
            and img.filepath
            and Path(bpy.path.abspath(img.filepath)).resolve().is_relative_to(root)
        ):
            img.pack()


class NS_OT_render_selection(bpy.types.Operator):
    """Render the selected objects into a dataset instance from sampled views (in this Blender,
    one view per timer tick)"""

    bl_idname = "ns.render_selection"
    bl_label = "Render Selection to Dataset"

    __annotations__ = {
        **props.selection_props(),
        "mode": props.mode_prop(),
        "import_result": bpy.props.BoolProperty(
            name="Import result", description="Import the written instance", default=False
        ),
        "timeout": bpy.props.FloatProperty(name="Timeout", default=0.0, min=0.0),
    }

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_with(cls, selection_blocker(context))

    @classmethod
    def description(cls, context: bpy.types.Context, properties: Any) -> str:
        return _describe(cls, selection_settings_blocker(context, properties))

    def execute(self, context: bpy.types.Context) -> set[str]:
        def run() -> set[str]:
            out = _require_dir(_abspath(self.out), "output folder")
            settings = props.selection_settings_from(self)
            steps = selection_dataset.render_selection_steps(
                context, out, settings, self.class_name, self.instance_name or None
            )
            name = selection_dataset.safe_name(
                self.instance_name or (context.active_object or context.selected_objects[0]).name
            )
            target = selection_dataset.instance_dir(out, self.class_name, name)
            log = jobs.log_path_for(
                preferences.log_dir(preferences.get_prefs(context)), "selection"
            )
            job = jobs.StepJob(steps, label="render selection", log_path=log)
            on_done = (
                _import_after(target, importers.ImportOptions(images="NONE"), "INSTANCE")
                if self.import_result
                else (lambda j: f"instance written to {target}")
            )
            runner.start("selection", job, on_done=on_done)
            return _finish_or_leave(self, "selection", self.mode, self.timeout)

        return _run_reporting(self, run)


def _then_process(
    first: Iterator[jobs.Progress] | None, make_job: Callable[[], jobs.ProcessJob]
) -> Iterator[jobs.Progress]:
    """Steps: run ``first`` (if any) to the end, then start the process and follow it."""
    if first is not None:
        yield from first
    yield from jobs.follow(make_job())


class NS_OT_reconstruct(bpy.types.Operator):
    """Reconstruct with core in a background process (python -m core reconstruct), then import the
    bundle"""

    bl_idname = "ns.reconstruct"
    bl_label = "Reconstruct"

    __annotations__ = {
        **props.reconstruct_props(),
        **props.import_option_props(),
        "mode": props.mode_prop(),
        "import_result": bpy.props.BoolProperty(name="Import result", default=True),
        "timeout": bpy.props.FloatProperty(name="Timeout", default=0.0, min=0.0),
    }

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _poll_with(cls, preferences.core_blocker(preferences.get_prefs(context)))

    @classmethod
    def description(cls, context: bpy.types.Context, properties: Any) -> str:
        return _describe(cls, reconstruct_settings_blocker(context, properties))

    def execute(self, context: bpy.types.Context) -> set[str]:
        def run() -> set[str]:
            prefs = preferences.get_prefs(context)
            python = preferences.core_python(prefs)
            if python is None:
                raise InputError(
                    Path("preferences"),
                    "set 'Python for core' (an interpreter with torch and core) in the add-on preferences",
                )
            model = self.model.strip() or None
            ckpt: Path | None = None
            untrained = model is None and self.method in props.TRAINING_FREE
            if model is None and not untrained:  # core checks a shipped model's name itself
                ckpt = Path(_abspath(self.checkpoint))
                if not self.checkpoint or not ckpt.is_file():
                    raise InputError(ckpt, "checkpoint file is missing (or name a shipped model)")
            dataset: Path | None = None
            if self.source != "SELECTION":
                dataset = _require_dir(_abspath(self.dataset), "dataset folder")
                if not dataset.is_dir():
                    raise InputError(dataset, "dataset folder does not exist")
                check_instance_id(self.instance, dataset)
            out = Path(_abspath(self.out)) if self.out else None
            if out is not None:
                # core refuses it too, but only after seconds of loading: tell the user now.
                check_replaceable(
                    out,
                    is_bundle_dir,
                    "reconstruction bundle",
                    inputs=(dataset,) if dataset else (),
                )
            first = None
            tmp_ds: Path | None = None
            anchor: str | None = None
            if dataset is None:
                active = context.active_object
                chosen = list(context.selected_objects)
                anchor_obj = active if active in chosen else (chosen[0] if chosen else None)
                anchor = anchor_obj.name if anchor_obj is not None else None
                settings = selection_dataset.SelectionRenderSettings(
                    views=self.selection_views, resolution=64, samples=8
                )
                tmp_ds = make_temp_dir(None, "ns-selection-")
                try:
                    first = selection_dataset.render_selection_steps(
                        context, tmp_ds, settings, "selection", "input"
                    )
                except BaseException:
                    shutil.rmtree(
                        tmp_ds, ignore_errors=True
                    )  # nothing in it yet: validation failed
                    raise
                dataset, instance = tmp_ds, "selection/input"
            else:
                instance = self.instance
            try:
                out = out or make_temp_dir(None, "ns-bundle-")
                cmd = jobs.core_reconstruct_command(
                    python,
                    checkpoint=ckpt,
                    model=model,
                    dataset=dataset,
                    instance=instance,
                    out=out,
                    method=None if self.method == "AUTO" else self.method,
                    device=self.device or None,
                    extra=[a for kv in self.options.split() for a in ("-o", kv)],
                )
                env = jobs.child_env(preferences.child_pythonpath(prefs, for_core=True))
                log = jobs.log_path_for(preferences.log_dir(prefs), "reconstruct")
                if first is None:
                    job: jobs.Job = jobs.ProcessJob(cmd, log, label="reconstruct", env=env)
                else:
                    job = jobs.StepJob(
                        _then_process(
                            first,
                            lambda: jobs.ProcessJob(
                                cmd, log.with_suffix(".core.log"), label="reconstruct", env=env
                            ),
                        ),
                        label="reconstruct",
                        log_path=log,
                    )
                on_done = (
                    _import_after(
                        out,
                        props.import_options_from(self),
                        "BUNDLE",
                        keep_images_from=tmp_ds,
                        anchor=anchor,
                    )
                    if self.import_result
                    else (lambda j: f"bundle written to {out}")
                )
                # The selection's temporary dataset goes once the bundle is imported, or the job
                # failed or was cancelled (images the import showed from it are packed first).
                on_end = (
                    None
                    if tmp_ds is None
                    else (lambda j, d=tmp_ds: shutil.rmtree(d, ignore_errors=True))
                )
                runner.start("reconstruct", job, on_done=on_done, on_end=on_end)
            except BaseException:
                if tmp_ds is not None:  # the job never started: nobody else removes it
                    shutil.rmtree(tmp_ds, ignore_errors=True)
                raise
            return _finish_or_leave(self, "reconstruct", self.mode, self.timeout)

        return _run_reporting(self, run)


class NS_OT_setup_reconstruction(bpy.types.Operator):
    """Make a Python environment for reconstruction: a venv (made with Blender's own Python
    unless another is named) holding torch and core's pinned requirements, checked by running
    python -m core --help, then recorded as 'Python for core'. Takes minutes and about 1.3 GB"""

    bl_idname = "ns.setup_reconstruction"
    bl_label = "Set up reconstruction"

    python: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Base Python", description="Empty: the preference, else Blender's own Python",
        subtype="FILE_PATH", default="",
    )  # fmt: skip
    wheels: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Wheel folder", description="Empty: the preference (empty: the package index)",
        subtype="DIR_PATH", default="",
    )  # fmt: skip
    env_root: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Environments in", description="Empty: the preference, else the extension's user folder",
        subtype="DIR_PATH", default="",
    )  # fmt: skip
    mode: props.mode_prop()  # type: ignore[valid-type]
    timeout: bpy.props.FloatProperty(name="Timeout", default=0.0, min=0.0)  # type: ignore[valid-type]

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if runner.is_running("setup"):
            return _poll_with(cls, "A setup is running: wait for it, or cancel it")
        if not preferences.CORE_REQUIREMENTS.is_file():
            return _poll_with(
                cls, f"{preferences.CORE_REQUIREMENTS} is missing: reinstall the extension"
            )
        return True

    def execute(self, context: bpy.types.Context) -> set[str]:
        def run() -> set[str]:
            prefs = preferences.get_prefs(context)
            base = _abspath(self.python) or preferences.setup_base_python(prefs)
            wheels = _abspath(self.wheels) or (
                preferences._abs(prefs.setup_wheels) if prefs.setup_wheels else ""
            )
            if wheels and not Path(wheels).is_dir():
                raise InputError(Path(wheels), "the wheel folder does not exist")
            root = Path(_abspath(self.env_root)) if self.env_root else preferences.setup_root(prefs)
            root.mkdir(parents=True, exist_ok=True)
            env_dir = root / f"env-{time.strftime('%Y%m%d-%H%M%S')}"
            n = 1
            while env_dir.exists():
                env_dir, n = root / f"env-{time.strftime('%Y%m%d-%H%M%S')}-{n}", n + 1
            cmd = [base, str(SETUP_SCRIPT), "--env", str(env_dir),
                   "--requirements", str(preferences.CORE_REQUIREMENTS),
                   "--project", str(preferences.EXTENSION_DIR)]  # fmt: skip
            env = jobs.child_env()
            if wheels:
                cmd += ["--find-links", wheels]
                # The wheel folder and nothing else: no pip configuration adds an index or links.
                for key in ("PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_FIND_LINKS"):
                    env.pop(key, None)
                env["PIP_CONFIG_FILE"] = os.devnull
            elif prefs.setup_index_url:
                cmd += ["--extra-index-url", prefs.setup_index_url]
            log = jobs.log_path_for(preferences.log_dir(prefs), "setup")
            job = jobs.ProcessJob(cmd, log, label="set up reconstruction", env=env)

            def on_done(j: jobs.Job) -> str:
                python = venv_python(env_dir)
                if not python.is_file():
                    raise RuntimeError(f"{python}: the environment has no interpreter")
                live = preferences.get_prefs()
                if isinstance(live, preferences.PrefValues):
                    return f"environment ready, but the add-on has no preferences to record it in: set 'Python for core' to {python}"
                live.core_python_path = str(python)
                if not runner.is_running("reconstruct"):  # superseded environments go
                    for old in root.glob("env-*"):
                        if old != env_dir and old.is_dir():
                            shutil.rmtree(old, ignore_errors=True)
                return f"reconstruction set up: 'Python for core' is {python}"

            def on_end(j: jobs.Job) -> None:
                if j.state != jobs.FINISHED:  # failed or cancelled: the previous one stays
                    shutil.rmtree(env_dir, ignore_errors=True)

            runner.start("setup", job, on_done=on_done, on_end=on_end)
            return _finish_or_leave(self, "setup", self.mode, self.timeout)

        return _run_reporting(self, run)


class NS_OT_cancel_job(bpy.types.Operator):
    """Cancel a running background job (terminates its whole process group)"""

    bl_idname = "ns.cancel_job"
    bl_label = "Cancel Job"

    slot: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Job", items=[(s, s.title(), "") for s in runner.SLOTS], default="dataset"
    )

    def execute(self, context: bpy.types.Context) -> set[str]:
        if runner.cancel(self.slot):
            self.report({"INFO"}, f"{self.slot} job cancelled")
            return {"FINISHED"}
        self.report({"WARNING"}, f"no {self.slot} job is running")
        return {"CANCELLED"}


class NS_OT_show_log(bpy.types.Operator):
    """Load a job's log into a Text data-block (Text Editor)"""

    bl_idname = "ns.show_log"
    bl_label = "Show Log"

    slot: bpy.props.EnumProperty(
        name="Job", items=[(s, s.title(), "") for s in runner.SLOTS], default="dataset"
    )  # type: ignore[valid-type]

    def execute(self, context: bpy.types.Context) -> set[str]:
        job = runner.get(self.slot)
        if job is None or job.log_path is None or not job.log_path.is_file():
            self.report({"WARNING"}, f"no log for the {self.slot} job")
            return {"CANCELLED"}
        name = f"ns {self.slot} log"
        text = bpy.data.texts.get(name) or bpy.data.texts.new(name)
        text.from_string(job.log_path.read_text(encoding="utf-8", errors="replace"))
        self.report({"INFO"}, f"log in Text '{name}' ({job.log_path})")
        return {"FINISHED"}


class NS_OT_poll_jobs(bpy.types.Operator):
    """Poll the background jobs once (what the timer does; for headless scripts)"""

    bl_idname = "ns.poll_jobs"
    bl_label = "Poll Jobs"

    def execute(self, context: bpy.types.Context) -> set[str]:
        runner.tick()
        return {"FINISHED"}


class NS_OT_export_scene(bpy.types.Operator):
    """Import bundles into a fresh scene, save it as .blend and render an overview PNG (in the
    UI: into the current file, since reloading the file under a running operator is unsafe)"""

    bl_idname = "ns.export_scene"
    bl_label = "Export Scene Picture"

    bundles: bpy.props.StringProperty(
        name="Bundles", description="Bundle folders, separated by ';'"
    )  # type: ignore[valid-type]
    blend_path: bpy.props.StringProperty(name="Blend file", subtype="FILE_PATH")  # type: ignore[valid-type]
    png_path: bpy.props.StringProperty(name="PNG", subtype="FILE_PATH")  # type: ignore[valid-type]
    engine: bpy.props.EnumProperty(  # type: ignore[valid-type]
        name="Engine",
        items=(("WORKBENCH", "Workbench", ""), ("CYCLES", "Cycles", "")),
        default="WORKBENCH",
    )
    width: bpy.props.IntProperty(name="Width", default=960, min=16)  # type: ignore[valid-type]
    height: bpy.props.IntProperty(name="Height", default=540, min=16)  # type: ignore[valid-type]
    samples: bpy.props.IntProperty(name="Samples", default=8, min=1)  # type: ignore[valid-type]

    def execute(self, context: bpy.types.Context) -> set[str]:
        from . import scene_export

        def run() -> set[str]:
            bundles = [b.strip() for b in self.bundles.split(";") if b.strip()]
            info = scene_export.export_scene(
                bundles,
                blend_path=_abspath(self.blend_path) or None,
                png_path=_abspath(self.png_path) or None,
                engine=self.engine,
                resolution=(self.width, self.height),
                samples=self.samples,
                fresh=bpy.app.background,
            )
            self.report({"INFO"}, f"exported {len(bundles)} bundle(s): {info}")
            return {"FINISHED"}

        return _run_reporting(self, run)


_classes = (
    NS_OT_import_bundle,
    NS_OT_import_dataset_instance,
    NS_OT_import_nerf,
    NS_OT_import_srn,
    NS_OT_render_dataset,
    NS_OT_render_selection,
    NS_OT_reconstruct,
    NS_OT_setup_reconstruction,
    NS_OT_cancel_job,
    NS_OT_show_log,
    NS_OT_poll_jobs,
    NS_OT_export_scene,
)


def menu_import(self: Any, context: bpy.types.Context) -> None:
    self.layout.operator(NS_OT_import_bundle.bl_idname, text="Neural Scenes bundle (bundle.json)")
    self.layout.operator(
        NS_OT_import_dataset_instance.bl_idname, text="Neural Scenes dataset instance"
    )
    self.layout.operator(NS_OT_import_nerf.bl_idname, text="NeRF cameras (transforms.json)")
    self.layout.operator(NS_OT_import_srn.bl_idname, text="SRN cameras (folder)")


def register() -> None:
    for c in _classes:
        bpy.utils.register_class(c)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
