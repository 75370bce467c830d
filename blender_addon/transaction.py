"""All-or-nothing changes to the Blender file: on failure, remove every data-block created since the
start and put back the scene settings, active collection and selection that were touched.

Importers validate their input before creating anything; this is the second line of defence for
failures that only show up while creating (Blender's mesh importer rejecting a file, an image that
will not load, a bug): the user must never be left with half an import.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import bpy

#: Scene render settings that importers change (resolution and pixel aspect come with the views).
RENDER_KEYS = (
    "resolution_x",
    "resolution_y",
    "resolution_percentage",
    "pixel_aspect_x",
    "pixel_aspect_y",
)


def _id_collections() -> list[str]:
    """Every ``bpy.data`` collection of data-blocks (objects, meshes, images, ...)."""
    names = []
    for name in dir(bpy.data):
        if name.startswith("_"):
            continue
        try:
            value = getattr(bpy.data, name)
        except AttributeError:
            continue
        if isinstance(value, bpy.types.bpy_prop_collection) and name not in (
            "window_managers",
            "screens",
            "workspaces",
        ):
            names.append(name)
    return names


def snapshot_ids() -> dict[str, set[int]]:
    return {
        name: {idb.as_pointer() for idb in getattr(bpy.data, name)} for name in _id_collections()
    }


def new_ids(before: dict[str, set[int]]) -> list[Any]:
    out = []
    for name, ptrs in before.items():
        out += [idb for idb in getattr(bpy.data, name) if idb.as_pointer() not in ptrs]
    return out


class SceneState:
    """What an import may change besides adding data-blocks."""

    def __init__(self, context: bpy.types.Context) -> None:
        self.scene = context.scene
        self.view_layer = context.view_layer
        self.render = {k: getattr(self.scene.render, k) for k in RENDER_KEYS}
        self.scene_camera = self.scene.camera
        # Keep the Collection, not the LayerCollection: layer collections are rebuilt when
        # collections are removed, and an old reference to one would dangle.
        self.active_collection = self.view_layer.active_layer_collection.collection
        self.active = self.view_layer.objects.active
        self.selected = {
            o.as_pointer()
            for o in self.view_layer.objects
            if o.select_get(view_layer=self.view_layer)
        }

    def restore(self) -> None:
        for k, v in self.render.items():
            setattr(self.scene.render, k, v)
        with contextlib.suppress(ReferenceError, AttributeError, TypeError, RuntimeError):
            self.scene.camera = self.scene_camera
        layer = find_layer_collection(self.view_layer.layer_collection, self.active_collection)
        if layer is not None:
            self.view_layer.active_layer_collection = layer
        for o in self.view_layer.objects:
            o.select_set(o.as_pointer() in self.selected, view_layer=self.view_layer)
        with contextlib.suppress(ReferenceError, AttributeError, TypeError, RuntimeError):
            self.view_layer.objects.active = self.active


def find_layer_collection(root: Any, collection: Any) -> Any | None:
    """The LayerCollection of ``collection`` under ``root`` (depth first), or None."""
    if root.collection == collection:
        return root
    for child in root.children:
        hit = find_layer_collection(child, collection)
        if hit is not None:
            return hit
    return None


@contextlib.contextmanager
def all_or_nothing(context: bpy.types.Context) -> Iterator[SceneState]:
    """Run the body; if it raises (anything, KeyboardInterrupt included), delete what it created
    and restore the scene state, then re-raise."""
    before = snapshot_ids()
    state = SceneState(context)
    try:
        yield state
    except BaseException:
        rollback(before, state)
        raise


def rollback(before: dict[str, set[int]], state: SceneState | None) -> None:
    created = new_ids(before)
    if created:
        # batch_remove unlinks users first; removing one by one could leave dangling users.
        bpy.data.batch_remove(created)
    if state is not None:
        state.restore()
    # Images/materials that lost their last user are gone; anything still orphaned was ours.
    leftover = new_ids(before)
    if leftover:
        bpy.data.batch_remove(leftover)
