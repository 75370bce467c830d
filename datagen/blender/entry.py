"""Blender entry script: the datagen command line inside Blender.

    blender --background --python-exit-code 1 --python datagen/blender/entry.py -- render OUT ...

takes the same arguments as ``python -m datagen`` (everything after the first ``--``, which
Blender itself ignores) and runs :func:`datagen.cli.main` on them. Differences from the plain
command, both because Blender's bundled interpreter has bpy built in but cannot start another
Python that has it:

- ``render`` with one worker (the default) renders in this process: there is no worker
  subprocess and ``--restart-every`` has no effect. With ``--workers W > 1`` the workers are
  further Blenders, ``<this blender> --background --factory-startup --python-use-system-env --python entry.py
  -- --worker``.
- ``-- --worker`` makes this process a worker (the protocol of :mod:`datagen.blender.worker`).

The exit status is the command's (0, 1 data error, 2 bad arguments, 130 interrupted), passed to
Blender through ``sys.exit``; ``--python-exit-code 1`` additionally turns an unexpected exception
into status 1 instead of Blender's default 0. Errors are reported as by ``python -m datagen``,
with the ``NS_ERROR`` line of the add-on's protocol when it is on (:mod:`datagen.progress`).

The script also runs with any Python that has the ``bpy`` module (``python entry.py -- render
...``), which is how the tests drive its argument handling.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

PROG = "blender --background --python-exit-code 1 --python datagen/blender/entry.py --"


def arguments_after_dashes(argv: list[str]) -> list[str]:
    """The arguments meant for us: those after the first ``--`` (none if there is no ``--``)."""
    return argv[argv.index("--") + 1 :] if "--" in argv else []


def _datagen_module(name: str) -> ModuleType:
    """``datagen.<name>``, whether this file was imported as part of the package (the extension
    loads it as ``bl_ext.<repo>.<id>.datagen.blender.entry``) or run as a script by Blender."""
    package = globals().get("__package__")  # Blender's script runner may not define it
    if package:
        return importlib.import_module(f"..{name}", package)
    here = Path(__file__).resolve().parent
    # Run as a script, sys.path[0] may be this folder, whose module names (render, camera, ...)
    # must not shadow anything; the folder above the package goes in instead.
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != here]
    package_dir = here.parent
    if str(package_dir.parent) not in sys.path:
        sys.path.insert(0, str(package_dir.parent))
    return importlib.import_module(f"{package_dir.name}.{name}")


def main(argv: list[str] | None = None) -> int:
    args = arguments_after_dashes(sys.argv if argv is None else argv)
    if args[:1] == ["--worker"]:
        return _datagen_module("blender.worker").main(args[1:])
    if not args:
        print(
            f"usage: {PROG} {{render,export,preview}} ...  (arguments go after '--')",
            file=sys.stderr,
        )
        progress = _datagen_module("progress")
        if progress.protocol_requested():  # the Blender add-on's job shows this
            print(
                progress.error_line("no datagen command: its arguments go after '--'"),
                file=sys.stderr,
            )
        return 2
    return _datagen_module("cli").main(args, in_process=True, prog=PROG)


if __name__ == "__main__":
    code = main()
    if code:
        # Blender ends the process with this status (sys.exit in a --python script exits Blender).
        sys.exit(code)
