"""datagen: procedural shapes and rooms rendered by Blender into posed multi-view datasets.

Importing ``datagen`` never imports bpy: only the modules under ``datagen.blender`` do. The format
and conventions modules (:mod:`datagen.conventions`, :mod:`datagen.dataset`) import numpy and the
standard library only, so the Blender add-on, ``core`` and the tests share them.
Inside the package every import is relative, because the extension zip loads it as
``bl_ext.<repo>.neural_scenes.datagen``.
"""

__version__ = "0.1.0"
