"""Add-on preferences: which Python runs the background jobs, where logs go.

The preferences are registered under the extension's *root* package name, which Blender decides
(``bl_ext.user_default.neural_scenes`` for a user install, ``bl_ext.<repo>.neural_scenes`` from
another repository, ``neural_scenes`` when loaded from a source tree). It is derived from
``__package__`` here, never spelled out, and :func:`get_prefs` falls back to the defaults when the
add-on is not registered under that name (the ``preferences.addons[...]`` KeyError that extension
migrations hit).
"""

from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import bpy

from . import jobs

#: The extension's root package (this package is ``<root>.blender_addon``).
ADDON_ID: str = __package__.rpartition(".")[0] or __package__

#: The extension's directory: holds ``datagen/`` and ``blender_addon/``. Put first on the
#: children's PYTHONPATH so that ``-m datagen`` runs the copy that shipped with the add-on.
EXTENSION_DIR = Path(__file__).resolve().parents[1]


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

    def draw(self, context: bpy.types.Context) -> None:
        col = self.layout.column()
        col.prop(self, "python_path")
        col.prop(self, "core_python_path")
        col.prop(self, "project_root")
        col.prop(self, "log_dir")
        col.label(text=f"Effective datagen command: {' '.join(datagen_launcher(self)[:3])} ...")


@dataclass
class PrefValues:
    """The defaults, used when the add-on's preferences are not registered (see module doc)."""

    python_path: str = ""
    core_python_path: str = ""
    project_root: str = ""
    log_dir: str = ""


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


def child_pythonpath(
    prefs: NS_AddonPreferences | PrefValues | None = None, for_core: bool = False
) -> list[str]:
    """PYTHONPATH entries for children. datagen jobs: the extension first, so ``-m datagen`` is
    the copy that shipped with this add-on. core jobs: the checkout first (core and the datagen
    it was written against), then the extension."""
    prefs = prefs or get_prefs()
    paths = [str(EXTENSION_DIR)]
    if prefs.project_root:
        root = _abs(prefs.project_root)
        paths = [root, *paths] if for_core else [*paths, root]
    return paths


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
