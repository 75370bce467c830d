"""The extension zip: built and validated by Blender's own tool, installed into a clean Blender,
enabled, its panel registered, and disabled cleanly."""

import subprocess
import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
EXT_ID = "neural_scenes"


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ext")
    tool = [sys.executable, str(ROOT / "scripts" / "blender_ext.py")]
    v = subprocess.run([*tool, "validate", str(ROOT)], capture_output=True, text=True)
    assert v.returncode == 0, v.stdout + v.stderr
    b = subprocess.run(
        [*tool, "build", "--source-dir", str(ROOT), "--output-dir", str(out)],
        capture_output=True,
        text=True,
    )
    assert b.returncode == 0, b.stdout + b.stderr
    (zip_path,) = out.glob("*.zip")
    return zip_path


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
    addon_utils.disable(module, default_set=True)
    assert not addon_utils.check(module)[1]
    assert not hasattr(bpy.types, "NS_PT_main"), "panel still registered after disable"
