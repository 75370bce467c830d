"""The sidebar panel: View3D > Sidebar > Neural Scenes, with Import, Dataset, Reconstruct parts.

Fields live in ``Scene.neural_scenes``; each button copies them into the operator it runs, so the
operators stay usable headless with explicit arguments.
"""

from __future__ import annotations

import bpy

from . import operators, preferences, props, runner
from .operators import Prefixed

_HAS_PROGRESS = "progress" in bpy.types.UILayout.bl_rna.functions  # UILayout.progress: 4.0+


def draw_job(layout: bpy.types.UILayout, context: bpy.types.Context, slot: str) -> None:
    items = getattr(context.window_manager, "neural_scenes_jobs", [])
    item = next((it for it in items if it.slot == slot), None)
    if item is None or not item.state:
        return
    box = layout.box()
    running = runner.is_running(slot)
    state = item.state.lower()
    text = item.message if item.message.lower().startswith(state) else f"{state}: {item.message}"
    if running and item.known_total and _HAS_PROGRESS:
        box.progress(factor=item.progress, type="BAR", text=text)
    elif running and item.known_total:
        box.prop(item, "progress", text=text, slider=True)
    else:
        box.label(text=text, icon="ERROR" if item.state in ("FAILED",) else "INFO")
    row = box.row(align=True)
    if running:
        row.operator("ns.cancel_job", text="Cancel", icon="CANCEL").slot = slot
    row.operator("ns.show_log", text="Log", icon="TEXT").slot = slot


class NS_PT_main(bpy.types.Panel):
    bl_idname = "NS_PT_main"
    bl_label = "Neural Scenes"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Neural Scenes"

    def draw(self, context: bpy.types.Context) -> None:
        self.layout.label(text="Import, render datasets, reconstruct")
        # First run: say what is missing here, not only in the greyed buttons' tooltips.
        prefs = preferences.get_prefs(context)
        for blocker in (preferences.render_blocker(prefs), preferences.core_blocker(prefs)):
            if blocker:
                self.layout.label(text=blocker, icon="INFO")


class _Sub:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Neural Scenes"
    bl_parent_id = "NS_PT_main"


class NS_PT_import(_Sub, bpy.types.Panel):
    bl_idname = "NS_PT_import"
    bl_label = "Import"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.neural_scenes
        layout = self.layout
        layout.use_property_split = True
        col = layout.column()
        for k in props.import_option_props():
            col.prop(s, "imp_" + k)
        grid = layout.grid_flow(columns=2, align=True)
        for idname, text in (
            ("ns.import_bundle", "Bundle"),
            ("ns.import_dataset_instance", "Instance"),
            ("ns.import_nerf", "NeRF"),
            ("ns.import_srn", "SRN"),
        ):
            op = grid.operator(idname, text=text, icon="IMPORT")
            props.copy_into(op, s, "imp_", props.import_option_props())


class NS_PT_dataset(_Sub, bpy.types.Panel):
    bl_idname = "NS_PT_dataset"
    bl_label = "Dataset"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.neural_scenes
        layout = self.layout
        layout.use_property_split = True
        col = layout.column()
        for k in props.dataset_props():
            col.prop(s, "ds_" + k)
        row = col.row()  # greyed until the settings can run; the tooltip says why
        row.enabled = operators.dataset_settings_blocker(Prefixed(s, "ds_")) is None
        op = row.operator("ns.render_dataset", icon="RENDER_STILL")
        props.copy_into(op, s, "ds_", props.dataset_props())
        op.mode = "ASYNC"
        draw_job(layout, context, "dataset")

        layout.separator()
        layout.label(text="Selected objects to a dataset instance")
        col = layout.column()
        for k in props.selection_props():
            col.prop(s, "sel_" + k)
        row = col.row()
        row.enabled = operators.selection_settings_blocker(context, Prefixed(s, "sel_")) is None
        op = row.operator("ns.render_selection", icon="RESTRICT_RENDER_OFF")
        props.copy_into(op, s, "sel_", props.selection_props())
        op.mode = "ASYNC"
        draw_job(layout, context, "selection")


class NS_PT_reconstruct(_Sub, bpy.types.Panel):
    bl_idname = "NS_PT_reconstruct"
    bl_label = "Reconstruct"

    def draw(self, context: bpy.types.Context) -> None:
        s = context.scene.neural_scenes
        layout = self.layout
        layout.use_property_split = True
        col = layout.column()
        for k in props.reconstruct_props():
            if k in ("dataset", "instance") and s.rc_source == "SELECTION":
                continue
            if k == "selection_views" and s.rc_source != "SELECTION":
                continue
            col.prop(s, "rc_" + k)
        row = col.row()
        row.enabled = operators.reconstruct_settings_blocker(context, Prefixed(s, "rc_")) is None
        op = row.operator("ns.reconstruct", icon="MESH_MONKEY")
        props.copy_into(op, s, "rc_", props.reconstruct_props())
        props.copy_into(op, s, "imp_", props.import_option_props())
        op.mode = "ASYNC"
        # Poisson surfacing of the selected objects, which Blender lacks: SAP needs no checkpoint.
        row = col.row()
        row.enabled = operators.selection_blocker(context, "surface") is None
        sap = row.operator("ns.reconstruct", text="Surface with SAP", icon="MOD_REMESH")
        props.copy_into(sap, s, "rc_", props.reconstruct_props())
        props.copy_into(sap, s, "imp_", props.import_option_props())
        sap.method, sap.source, sap.model, sap.checkpoint = "sap", "SELECTION", "", ""
        sap.selection_views = 0
        sap.mode = "ASYNC"
        draw_job(layout, context, "reconstruct")


_classes = (NS_PT_main, NS_PT_import, NS_PT_dataset, NS_PT_reconstruct)


def register() -> None:
    for c in _classes:
        bpy.utils.register_class(c)


def unregister() -> None:
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
