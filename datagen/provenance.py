"""What made an output: versions of the tools and libraries, recorded in every file we write."""

from __future__ import annotations

import platform
import sys
from typing import Any


def versions(extra_modules: tuple[str, ...] = ()) -> dict[str, Any]:
    """Versions of Python, this project and the libraries that are already imported.

    Only modules already in ``sys.modules`` are asked (importing bpy or torch just to report a
    version would be slow and could change behaviour), plus ``extra_modules``.
    """
    from . import __version__

    out: dict[str, Any] = {
        "neural_scenes": __version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }
    for name in (
        "numpy",
        "torch",
        "trimesh",
        "manifold3d",
        "igl",
        "scipy",
        "skimage",
        *extra_modules,
    ):
        mod = sys.modules.get(name)
        if mod is None and name in extra_modules:
            import importlib

            mod = importlib.import_module(name)
        if mod is not None:
            out[name] = str(getattr(mod, "__version__", "unknown"))
    bpy = sys.modules.get("bpy")
    if bpy is not None:
        out["blender"] = bpy.app.version_string
    return out
