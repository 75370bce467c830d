"""The extension zip: built and validated by Blender's own tool, installed into a clean Blender,
enabled, its panel registered, and disabled cleanly."""

from pathlib import Path

import bpy

EXT_ID = "neural_scenes"


# extension_zip: tests/addon/conftest.py (shared with the other add-on tests)

OPERATORS = (
    "NS_OT_import_bundle",
    "NS_OT_import_dataset_instance",
    "NS_OT_import_nerf",
    "NS_OT_import_srn",
    "NS_OT_render_dataset",
    "NS_OT_render_selection",
    "NS_OT_reconstruct",
    "NS_OT_cancel_job",
    "NS_OT_export_scene",
)


def test_zip_holds_addon_and_datagen_only(extension_zip: Path) -> None:
    import zipfile

    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert any(n.startswith("blender_addon/") for n in names)
    assert "datagen/conventions.py" in names and "datagen/dataset.py" in names
    for forbidden in ("core/", "tests/", "bench/", "docs/", ".venv"):
        assert not any(n.startswith(forbidden) for n in names), forbidden


def test_install_enable_panel_disable(extension_zip: Path) -> None:
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.extensions.package_install_files(
        filepath=str(extension_zip), repo="user_default", enable_on_install=True
    )
    assert result == {"FINISHED"}
    module = f"bl_ext.user_default.{EXT_ID}"
    assert module in {m.__name__ for m in addon_utils.modules()}
    assert addon_utils.check(module)[1], "extension is not enabled after install"
    assert hasattr(bpy.types, "NS_PT_main")
    assert bpy.types.NS_PT_main.bl_space_type == "VIEW_3D"
    assert bpy.types.NS_PT_main.bl_region_type == "UI"
    for name in OPERATORS:
        assert hasattr(bpy.types, name), f"{name} not registered"
    # preferences are registered under the extension's real package name (bl_ext.<repo>.<id>)
    prefs = bpy.context.preferences.addons[module].preferences
    assert prefs is not None and hasattr(prefs, "python_path")
    assert hasattr(bpy.context.scene, "neural_scenes")
    addon_utils.disable(module, default_set=True)
    assert not addon_utils.check(module)[1]
    assert not hasattr(bpy.types, "NS_PT_main"), "panel still registered after disable"
    for name in OPERATORS:
        assert not hasattr(bpy.types, name), f"{name} still registered after disable"
    assert not hasattr(bpy.types.Scene, "neural_scenes")
