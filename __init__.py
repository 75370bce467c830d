"""Blender extension entry point (the zip's root package, loaded as ``bl_ext.<repo>.neural_scenes``).

The add-on lives in ``blender_addon``; this file only forwards registration. Outside Blender the
repository root is not a package anyone imports.
"""

from .blender_addon import register, unregister

__all__ = ["register", "unregister"]
