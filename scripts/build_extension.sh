#!/usr/bin/env bash
# Builds the Blender extension: one zip per platform (linux-x64, windows-x64, macos-arm64,
# macos-x64), each with that platform's wheels, with Blender's own extension tool (shipped inside
# the bpy wheel). Steps: download the wheels the manifest lists (scripts/extension_wheels.py: pip
# download per platform and Python version, cached, so a rerun needs no network), validate the
# manifest, build with --split-platforms, validate each zip, print their sizes.
# Usage: scripts/build_extension.sh [OUTPUT_DIR] [PYTHON]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:-$root/build}"
py="${2:-$root/.venv/bin/python}"
mkdir -p "$out"
"$py" "$root/scripts/extension_wheels.py" fetch
"$py" "$root/scripts/blender_ext.py" validate "$root"
version="$("$py" -c 'import sys, tomllib; print(tomllib.load(open(sys.argv[1], "rb"))["version"])' "$root/blender_manifest.toml")"
rm -f "$out"/neural_scenes-"$version"-*.zip
"$py" "$root/scripts/blender_ext.py" build --source-dir "$root" --output-dir "$out" --split-platforms
for zip in "$out"/neural_scenes-"$version"-*.zip; do
  "$py" "$root/scripts/blender_ext.py" validate "$zip" >/dev/null
  "$py" - "$zip" <<'PY'
import os, sys, zipfile
z = sys.argv[1]
wheels = [n for n in zipfile.ZipFile(z).namelist() if n.startswith("wheels/")]
print(f"{os.path.basename(z)}: {os.path.getsize(z) / 2**20:.1f} MiB, {len(wheels)} wheels, valid")
PY
done
