"""Command line for headless use with the ``bpy`` module: run this file by path.

    python blender_addon/cli.py export-scene BUNDLE [BUNDLE ...] --blend S.blend --png S.png
    python blender_addon/cli.py --zip build/neural_scenes-0.1.0-linux_x64.zip export-scene ...

Without ``--zip`` the add-on is loaded from the source tree this file is in (a checkout or an
installed extension folder) as the package ``neural_scenes``. With ``--zip`` the built extension is
installed first with ``bpy.ops.extensions.package_install_files`` and the installed copy is used;
unless ``BLENDER_USER_RESOURCES`` is set, the install goes to a temporary folder so that the real
user's Blender configuration is untouched.

The add-on itself never imports this file (it is a script, not a module of the add-on).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType

HERE = Path(__file__).resolve().parent
EXTENSION_ROOT = HERE.parent
EXT_ID = "neural_scenes"

# Running by path puts this folder first on sys.path, where the add-on's modules would shadow
# same-named top-level modules: drop it.
sys.path[:] = [p for p in sys.path if p and Path(p).resolve() != HERE]


def load_from_tree(root: Path = EXTENSION_ROOT) -> ModuleType:
    """Import the extension at ``root`` as package ``neural_scenes`` and register it."""
    # Initialise bpy at top level first: importing it for the first time from inside another
    # module's import made the interpreter hang at exit (bpy 4.5 and 5.0).
    import bpy  # noqa: F401

    if EXT_ID in sys.modules:
        return importlib.import_module(f"{EXT_ID}.blender_addon")
    spec = importlib.util.spec_from_file_location(
        EXT_ID, root / "__init__.py", submodule_search_locations=[str(root)]
    )
    if spec is None or spec.loader is None:
        raise SystemExit(f"{root}: not an extension folder (no __init__.py)")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[EXT_ID] = mod
    spec.loader.exec_module(mod)
    mod.register()
    return importlib.import_module(f"{EXT_ID}.blender_addon")


def load_from_zip(zip_path: Path, repo: str = "user_default") -> ModuleType:
    """Install and enable the built extension, return its ``blender_addon`` package."""
    if "BLENDER_USER_RESOURCES" not in os.environ:
        os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="ns-blender-user-")
    import bpy

    result = bpy.ops.extensions.package_install_files(
        filepath=str(zip_path), repo=repo, enable_on_install=True
    )
    if "FINISHED" not in result:
        raise SystemExit(f"{zip_path}: installing the extension failed ({result})")
    return importlib.import_module(f"bl_ext.{repo}.{EXT_ID}.blender_addon")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="blender_addon/cli.py", description="Neural Scenes add-on, headless"
    )
    p.add_argument("--zip", type=Path, help="install this built extension zip first and use it")
    p.add_argument("command", choices=["export-scene"])
    p.add_argument("args", nargs=argparse.REMAINDER)
    ns = p.parse_args(argv)
    addon = load_from_zip(ns.zip) if ns.zip else load_from_tree()
    try:
        scene_export = importlib.import_module(f"{addon.__name__}.scene_export")
        return scene_export.main(ns.args)
    finally:
        unload(addon)


def unload(addon: ModuleType) -> None:
    """Unregister before the interpreter exits: with bpy 4.5 a class left registered at exit
    made the process hang in a futex wait after Blender's shutdown (seen here; 5.0 exits)."""
    root = addon.__name__.rpartition(".")[0]
    if root.startswith("bl_ext."):
        import addon_utils

        addon_utils.disable(root, default_set=True)
    else:
        sys.modules[root].unregister()


if __name__ == "__main__":
    raise SystemExit(main())
