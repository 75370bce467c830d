"""Shared test set-up.

Blender-side tests must never touch the real user's Blender configuration: before anything imports
bpy, point HOME and Blender's user-resource folder at a throw-away directory for this session.
"""

import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

_home = tempfile.mkdtemp(prefix="ns-test-home-")
os.environ["HOME"] = _home
os.environ["BLENDER_USER_RESOURCES"] = os.path.join(_home, "blender")
