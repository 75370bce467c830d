"""``python -m datagen render|export|preview ...`` (also runnable through Blender, see
``datagen/blender/entry.py``)."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
