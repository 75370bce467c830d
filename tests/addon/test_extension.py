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


def test_zip_holds_addon_datagen_core_and_wheels(extension_zip: Path) -> None:
    import zipfile

    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert any(n.startswith("blender_addon/") for n in names)
    assert "datagen/conventions.py" in names and "datagen/dataset.py" in names
    # core's source (never imported by the add-on; the reconstruction jobs run it), its pinned
    # requirements (what "Set up reconstruction" installs) and the shipped models
    assert "core/__main__.py" in names and "core/cli.py" in names
    assert "requirements/core.txt" in names
    assert not [n for n in names if n.startswith("requirements/") and n != "requirements/core.txt"]
    assert "models/convonet-objects/model.pt" in names
    assert not [n for n in names if n.endswith((".pyc", ".png"))]
    for forbidden in ("tests/", "bench/", "docs/", ".venv", "scripts/", "build/"):
        assert not any(n.startswith(forbidden) for n in names), forbidden
    wheels = sorted(n.removeprefix("wheels/") for n in names if n.startswith("wheels/"))
    assert {w.split("-")[0] for w in wheels} == {
        "trimesh",
        "manifold3d",
        "libigl",
        "openexr",
        "scipy",
    }
    source = sum(
        i.file_size
        for i in zipfile.ZipFile(extension_zip).infolist()
        if i.filename.startswith("core/")
    )
    assert source < 1_000_000, source  # plain Python: a few hundred KB


def test_each_platform_zip_validates_and_carries_only_its_wheels(
    platform_zips: dict[str, Path],
) -> None:
    """Blender's tool accepts each zip, and each carries exactly the manifest's wheels that
    install on its platform: cp311 (Blender 4.2 to 5.0) and cp313 (5.1+; not macOS Intel)."""
    import subprocess
    import sys
    import tomllib
    import zipfile

    root = Path(__file__).resolve().parents[2]
    sys.path.insert(0, str(root / "scripts"))
    try:
        import extension_wheels as ew
    finally:
        sys.path.pop(0)
    listed = [
        w.removeprefix("./wheels/")
        for w in tomllib.loads((root / "blender_manifest.toml").read_text())["wheels"]
    ]
    assert ew.check_wheel_set(listed, ew.read_pins()) == []
    for platform, z in platform_zips.items():
        v = subprocess.run([sys.executable, str(root / "scripts" / "blender_ext.py"), "validate", str(z)],
                           capture_output=True, text=True)  # fmt: skip
        assert v.returncode == 0, (platform, v.stdout + v.stderr)
        names = zipfile.ZipFile(z).namelist()
        wheels = sorted(n.removeprefix("wheels/") for n in names if n.startswith("wheels/"))
        expected = sorted(w for w in listed if platform in ew.WheelName.parse(w).platforms())
        assert wheels == expected, platform
        for w in wheels:
            assert platform in ew.WheelName.parse(w).platforms(), (platform, w)
        binary = [ew.WheelName.parse(w) for w in wheels if not w.endswith("-any.whl")]
        pythons = {py for w in binary for py in ("3.11", "3.13") if w.fits_python(py)}
        assert pythons == ({"3.11"} if platform == "macos-x64" else {"3.11", "3.13"}), platform
        # one wheel per pinned package and Python version: Blender installs all that fit
        assert ew.check_wheel_set(wheels, ew.read_pins(), {platform: ew.TARGETS[platform]}) == []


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


def test_wheel_and_core_pins_are_main_txt_pins() -> None:
    """requirements/extension.txt (the zip's wheels) and core.txt ("Set up reconstruction") pin
    exactly the versions requirements/main.txt pins: one set of versions across the project."""
    import sys

    root = Path(__file__).resolve().parents[2]
    sys.path.insert(0, str(root / "scripts"))
    try:
        import extension_wheels as ew
    finally:
        sys.path.pop(0)
    main = ew.read_pins(root / "requirements" / "main.txt")
    for name in ("extension.txt", "core.txt"):
        pins = ew.read_pins(root / "requirements" / name)
        assert pins and {k: main.get(k) for k in pins} == pins, name
    # numpy is Blender's: never a wheel of the extension
    assert "numpy" not in ew.read_pins(root / "requirements" / "extension.txt")
