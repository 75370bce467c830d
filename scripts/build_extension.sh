#!/usr/bin/env bash
# Builds the Blender extension zip with Blender's own extension tool (shipped inside the bpy wheel),
# after validating the manifest with it. Usage: scripts/build_extension.sh [OUTPUT_DIR] [PYTHON]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:-$root/build}"
py="${2:-$root/.venv/bin/python}"
mkdir -p "$out"
"$py" "$root/scripts/blender_ext.py" validate "$root"
"$py" "$root/scripts/blender_ext.py" build --source-dir "$root" --output-dir "$out"
