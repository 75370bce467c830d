"""The Blender add-on: a View3D sidebar panel, its operators and importers.

Every import here is relative (``from ..datagen import ...``): inside the extension zip this package
loads as ``bl_ext.<repo>.neural_scenes.blender_addon``. It never imports torch or core; long jobs
run ``python -m core ...`` / ``python -m datagen ...`` in a background process instead.

Modules (operators are thin; the logic is in plain functions that tests and scripts call):
    formats            bpy-free readers/validators: bundle, dataset instance, NeRF, SRN
    importers          import_bundle, import_dataset_instance, import_nerf_transforms, import_srn_folder
    frusta             frustum sizing, image planes, renderable frusta
    transaction        all-or-nothing: roll back everything an import created on failure
    jobs               bpy-free background processes, progress protocol, command construction
    runner             jobs in Blender: timer, UI state, completion callbacks
    selection_dataset  render the selected objects into a dataset instance (in-process, stepwise)
    scene_export       bundles -> fresh scene -> .blend + overview PNG (headless)
    preferences, props, operators, panel

Submodules are imported in :func:`register`, not at import time, so that the bpy-free modules
(``jobs``) can be imported and tested without Blender's module tree being set up.
"""

from __future__ import annotations

_registered: list = []


def _modules() -> tuple:
    from . import operators, panel, preferences, props, runner

    return (preferences, runner, props, operators, panel)


def register() -> None:
    try:
        for m in _modules():
            m.register()
            _registered.append(m)
    except Exception:
        unregister()  # a half-registered add-on would break the next enable
        raise


def unregister() -> None:
    while _registered:
        _registered.pop().unregister()
