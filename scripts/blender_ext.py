"""Runs Blender's own extension CLI (``blender_ext.py``) from the installed bpy wheel.

Usage: python scripts/blender_ext.py validate|build ARGS...  (same arguments as Blender's
``blender --command extension ...``).
"""

import importlib.util
import runpy
import sys
from pathlib import Path


def blender_ext_path() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        sys.exit("bpy is not installed in this interpreter; run scripts/setup.sh first")
    pkg = Path(spec.origin).parent
    hits = sorted(pkg.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not hits:
        sys.exit(f"Blender's blender_ext.py was not found under {pkg}")
    return hits[-1]


if __name__ == "__main__":
    path = blender_ext_path()
    sys.argv = [str(path), *sys.argv[1:]]
    runpy.run_path(str(path), run_name="__main__")
