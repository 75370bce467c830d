"""The Blender side of datagen: everything here imports bpy (run inside Blender or with the bpy module).

Supported: bpy 4.5 LTS and 5.0 (see docs/BLENDER.md for the API differences handled here).
"""
