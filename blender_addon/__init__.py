"""The Blender add-on: a View3D sidebar panel, its operators and importers.

Every import here is relative (``from ..datagen import ...``): inside the extension zip this package
loads as ``bl_ext.<repo>.neural_scenes.blender_addon``. It never imports torch or core; long jobs
run ``python -m core ...`` / ``python -m datagen ...`` in a background process instead.
"""

from __future__ import annotations

from . import panel

_modules = (panel,)


def register() -> None:
    for m in _modules:
        m.register()


def unregister() -> None:
    for m in reversed(_modules):
        m.unregister()
