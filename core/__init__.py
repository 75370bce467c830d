"""Neural Scenes core: models, training, mesh extraction, metrics and reconstruction bundles.

The torch side of the project; never imports bpy. Importing ``core`` stays cheap (no torch, no
numpy): every submodule imports what it needs, and the CLI (``python -m core``) imports torch only
inside the command that runs.
"""

__version__ = "0.1.0"
