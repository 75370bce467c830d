"""The sidebar panel: View3D > Sidebar > Neural Scenes."""

from __future__ import annotations

import bpy


class NS_PT_main(bpy.types.Panel):
    bl_idname = "NS_PT_main"
    bl_label = "Neural Scenes"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Neural Scenes"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.label(text="Import, render datasets, reconstruct")


_classes = (NS_PT_main,)


def register() -> None:
    for c in _classes:
        bpy.utils.register_class(c)


def unregister() -> None:
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
