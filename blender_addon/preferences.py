"""Add-on preferences: which Python runs the background jobs, where logs go, and "Set up
reconstruction" (a venv with torch and core's requirements, made from Blender's own Python).

The preferences are registered under the extension's *root* package name, which Blender decides
(``bl_ext.user_default.neural_scenes`` for a user install, ``bl_ext.<repo>.neural_scenes`` from
another repository, ``neural_scenes`` when loaded from a source tree). It is derived from
``__package__`` here, never spelled out, and :func:`get_prefs` falls back to the defaults when the
add-on is not registered under that name (the ``preferences.addons[...]`` KeyError that extension
migrations hit).
"""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import bpy

from . import jobs

#: The extension's root package (this package is ``<root>.blender_addon``).
ADDON_ID: str = __package__.rpartition(".")[0] or __package__

#: The extension's directory: holds ``datagen/``, ``core/`` and ``blender_addon/``. Put first on
#: the children's PYTHONPATH so that ``-m datagen`` / ``-m core`` run the copies that shipped
#: with the add-on.
EXTENSION_DIR = Path(__file__).resolve().parents[1]
#: core's pinned requirements, shipped in the zip: what "Set up reconstruction" installs.
CORE_REQUIREMENTS = EXTENSION_DIR / "requirements" / "core.txt"
#: The top-level modules datagen's renderer imports that Blender does not ship (the extension's
#: wheels, requirements/extension.txt; ``igl`` needs ``scipy`` at import).
RENDER_MODULES = ("trimesh", "manifold3d", "igl", "OpenEXR", "scipy")


class NS_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    python_path: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Python for datagen",
        description=(
            "Interpreter that can import bpy, used for 'python -m datagen render'. Empty: this "
            "process's Python when Blender runs as the bpy module, else the Blender binary itself"
        ),
        subtype="FILE_PATH",
        default="",
    )
    core_python_path: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Python for core",
        description=(
            "Interpreter with torch and the project's core package, used for 'python -m core "
            "reconstruct'. Empty: the datagen Python if set, else this process's Python when "
            "Blender runs as the bpy module"
        ),
        subtype="FILE_PATH",
        default="",
    )
    project_root: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Project checkout",
        description=(
            "Folder holding the Neural Scenes sources (core/), added to the children's PYTHONPATH. "
            "Empty when core is installed in the core Python"
        ),
        subtype="DIR_PATH",
        default="",
    )
    log_dir: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Log folder",
        description="Where each background job writes its log. Empty: <temp>/neural_scenes_logs",
        subtype="DIR_PATH",
        default="",
    )
    setup_python: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Base Python",
        description=(
            "The Python 'Set up reconstruction' makes the environment with (python -m venv). "
            "Empty: Blender's own Python"
        ),
        subtype="FILE_PATH",
        default="",
    )
    setup_wheels: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Wheel folder",
        description=(
            "A folder of wheels to install from, offline (pip --no-index --find-links). "
            "Empty: download from the package index"
        ),
        subtype="DIR_PATH",
        default="",
    )
    setup_index_url: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Extra index",
        description=(
            "An extra package index for pip (--extra-index-url), e.g. PyTorch's CPU-only index "
            "https://download.pytorch.org/whl/cpu on Linux. Ignored with a wheel folder"
        ),
        default="",
    )
    setup_dir: bpy.props.StringProperty(  # type: ignore[valid-type]
        name="Environments in",
        description=(
            "Folder that holds the environments 'Set up reconstruction' makes. Empty: the "
            "extension's user folder (kept across extension updates)"
        ),
        subtype="DIR_PATH",
        default="",
    )

    def draw(self, context: bpy.types.Context) -> None:
        col = self.layout.column()
        col.prop(self, "python_path")
        col.prop(self, "core_python_path")
        col.prop(self, "project_root")
        col.prop(self, "log_dir")
        col.label(text=f"Effective datagen command: {' '.join(datagen_launcher(self)[:3])} ...")
        box = self.layout.box()
        box.label(
            text="Reconstruction: torch and core's requirements, in an environment of their own"
        )
        box.prop(self, "setup_python")
        box.prop(self, "setup_wheels")
        box.prop(self, "setup_index_url")
        box.prop(self, "setup_dir")
        box.label(text=reconstruction_status(self), icon="INFO")
        box.operator("ns.setup_reconstruction", icon="CONSOLE")
        draw_job(box, context, "setup")


@dataclass
class PrefValues:
    """The defaults, used when the add-on's preferences are not registered (see module doc)."""

    python_path: str = ""
    core_python_path: str = ""
    project_root: str = ""
    log_dir: str = ""
    setup_python: str = ""
    setup_wheels: str = ""
    setup_index_url: str = ""
    setup_dir: str = ""


def get_prefs(context: bpy.types.Context | None = None) -> NS_AddonPreferences | PrefValues:
    """The add-on preferences, or the defaults if Blender does not know the add-on by
    :data:`ADDON_ID` (loaded from a source tree, or mid-registration)."""
    context = context or bpy.context
    prefs = getattr(context, "preferences", None)
    addons = getattr(prefs, "addons", None)
    addon = addons.get(ADDON_ID) if addons is not None else None
    if addon is None or addon.preferences is None:
        return PrefValues()
    return addon.preferences


def running_as_bpy_module() -> bool:
    """True when Blender is the ``bpy`` module inside a plain Python (``binary_path`` is empty),
    so ``sys.executable`` can itself ``import bpy`` and run ``-m datagen``."""
    return not bpy.app.binary_path


def _abs(path: str) -> str:
    return bpy.path.abspath(path) if path.startswith("//") else os.path.expanduser(path)


def datagen_launcher(prefs: NS_AddonPreferences | PrefValues | None = None) -> list[str]:
    """The command prefix that runs ``python -m datagen``; append datagen's arguments."""
    prefs = prefs or get_prefs()
    if prefs.python_path:
        exe = _abs(prefs.python_path)
        if Path(exe).name.lower().startswith("blender"):  # a Blender binary, not a Python
            return jobs.blender_script_launcher(
                exe, EXTENSION_DIR / "datagen" / "blender" / "entry.py"
            )
        return [exe, "-m", "datagen"]
    if running_as_bpy_module():
        return [sys.executable, "-m", "datagen"]
    # Inside the Blender application sys.executable is the bundled Python, which cannot import
    # bpy on its own: run datagen through the Blender binary instead.
    return jobs.blender_script_launcher(
        bpy.app.binary_path, EXTENSION_DIR / "datagen" / "blender" / "entry.py"
    )


def core_python(prefs: NS_AddonPreferences | PrefValues | None = None) -> str | None:
    """The interpreter for ``python -m core``, or None if none is configured and this process's
    Python is Blender's bundled one (which has no torch)."""
    prefs = prefs or get_prefs()
    if prefs.core_python_path:
        return _abs(prefs.core_python_path)
    if prefs.python_path and not Path(_abs(prefs.python_path)).name.lower().startswith("blender"):
        return _abs(prefs.python_path)
    if running_as_bpy_module():
        return sys.executable
    return None


def extension_site_packages() -> Path | None:
    """The site-packages Blender installed the extensions' wheels into
    (``<user extensions>/.local/lib/pythonX.Y/site-packages``, which Blender appends to its own
    ``sys.path``), or None when there is none."""
    try:
        base = bpy.utils.user_resource("EXTENSIONS")
    except (AttributeError, TypeError, ValueError):  # older than 4.2: no extensions
        return None
    v = sys.version_info
    path = Path(base) / ".local" / "lib" / f"python{v.major}.{v.minor}" / "site-packages"
    return path if path.is_dir() else None


def child_pythonpath(
    prefs: NS_AddonPreferences | PrefValues | None = None, for_core: bool = False
) -> list[str]:
    """PYTHONPATH entries for children. datagen jobs: the extension first, so ``-m datagen`` is
    the copy that shipped with this add-on, then the extension's wheels (trimesh, OpenEXR, ...:
    a child Blender or bpy Python does not have them otherwise). core jobs: the checkout first
    when one is set (an override: the zip carries core), then the extension; not the wheels, as
    core's own environment has its versions of them."""
    prefs = prefs or get_prefs()
    paths = [str(EXTENSION_DIR)]
    if not for_core and (site := extension_site_packages()) is not None:
        paths.append(str(site))
    if prefs.project_root:
        root = _abs(prefs.project_root)
        paths = [root, *paths] if for_core else [*paths, root]
    return paths


def missing_render_modules() -> list[str]:
    """Which of :data:`RENDER_MODULES` this Blender cannot import (the extension's wheels are
    on its ``sys.path`` once installed). Looks without importing."""
    return [m for m in RENDER_MODULES if importlib.util.find_spec(m) is None]


def render_blocker(prefs: NS_AddonPreferences | PrefValues | None = None) -> str | None:
    """Why datagen's render cannot run yet (None when it can)."""
    prefs = prefs or get_prefs()
    if prefs.python_path:
        exe = _abs(prefs.python_path)
        if not os.access(exe, os.X_OK) or os.path.isdir(exe):
            return f"'Python for datagen' ({exe}) is not an executable file: fix it in the add-on's preferences"
        return None
    missing = missing_render_modules()
    if missing:
        return (
            f"This Blender cannot import {', '.join(missing)}: install the extension zip built "
            "for this platform (it carries them as wheels), or set 'Python for datagen'"
        )
    return None


def core_blocker(prefs: NS_AddonPreferences | PrefValues | None = None) -> str | None:
    """Why a reconstruction cannot run yet (None when it can): no interpreter with torch."""
    prefs = prefs or get_prefs()
    python = core_python(prefs)
    hint = "use 'Set up reconstruction' in the add-on's preferences (or set 'Python for core')"
    if python is None:
        return f"Reconstruction needs a Python with torch: {hint}"
    if python == sys.executable and not prefs.core_python_path and not prefs.python_path:
        if importlib.util.find_spec("torch") is None:
            return f"This Python ({python}) has no torch: {hint}"
        return None
    if not os.access(python, os.X_OK) or os.path.isdir(python):
        return f"The Python for core ({python}) is not an executable file: {hint}"
    return None


def reconstruction_status(prefs: NS_AddonPreferences | PrefValues | None = None) -> str:
    """One line for the preferences: which interpreter reconstructions use, or why none."""
    prefs = prefs or get_prefs()
    blocker = core_blocker(prefs)
    return blocker if blocker is not None else f"Reconstructions run with {core_python(prefs)}"


def setup_base_python(prefs: NS_AddonPreferences | PrefValues | None = None) -> str:
    """The Python 'Set up reconstruction' makes the venv with: the preference, else this one
    (Blender's bundled Python, or the bpy module's)."""
    prefs = prefs or get_prefs()
    return _abs(prefs.setup_python) if prefs.setup_python else sys.executable


def setup_root(prefs: NS_AddonPreferences | PrefValues | None = None) -> Path:
    """The folder that holds the reconstruction environments (``env-<time>/``)."""
    prefs = prefs or get_prefs()
    if prefs.setup_dir:
        return Path(_abs(prefs.setup_dir))
    try:
        return Path(bpy.utils.extension_path_user(ADDON_ID, path="core-env", create=True))
    except (ValueError, AttributeError, TypeError):  # not loaded as an extension
        return Path(tempfile.gettempdir()) / "neural_scenes_core_env"


def draw_job(layout: bpy.types.UILayout, context: bpy.types.Context, slot: str) -> None:
    """The job box of ``slot`` (progress, Cancel, Log); the panel's is the same."""
    from . import panel

    panel.draw_job(layout, context, slot)


def log_dir(prefs: NS_AddonPreferences | PrefValues | None = None) -> Path:
    prefs = prefs or get_prefs()
    if prefs.log_dir:
        return Path(_abs(prefs.log_dir))
    return Path(tempfile.gettempdir()) / "neural_scenes_logs"


_classes = (NS_AddonPreferences,)


def register() -> None:
    for c in _classes:
        bpy.utils.register_class(c)


def unregister() -> None:
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
