#!/usr/bin/env bash
# The test command: sets everything up, then runs
#   1. the Blender-side suite (datagen + add-on) with bpy 4.5 LTS,
#   2. the tests of that suite that drive Blender, with bpy 5.0 (API-change coverage),
#   3. the torch-side suite (core),
#   4. ruff (lint, and the formatting `ruff format` gives).
# Fails if any of them fails; pytest's "no tests collected" counts as a failure.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh || exit 1
export PYTHONDONTWRITEBYTECODE=1
# Two cores: one torch thread per test process keeps the suites from fighting over them.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"

status=0
run() {  # run LABEL CMD...
  echo "=== $1"
  shift
  "$@"
  local rc=$?
  if [ $rc -ne 0 ]; then echo "=== FAILED ($rc): $*"; status=1; fi
}
run "Blender side, bpy 4.5" .venv/bin/python -m pytest -q tests/datagen tests/addon "$@"
# bpy 5.0 (API-change coverage) runs every test that drives Blender: the add-on and the datagen
# modules that render, build scenes or run Blender workers. The datagen tests that never touch
# bpy (numpy-only formats, conventions, shapes, supervision; the same numpy pin in both venvs)
# ran above and would only repeat themselves.
bpy_datagen=(tests/datagen/test_blender_camera.py tests/datagen/test_cli.py
             tests/datagen/test_leftovers.py tests/datagen/test_pipeline.py
             tests/datagen/test_render.py)
# The whole render -> train -> reconstruct -> import pipeline (test_real_pipeline) runs once, on
# bpy 4.5: with bpy 5.0 its parts run in the datagen tests above and the add-on's operator tests.
# "Set up reconstruction" building a torch venv (about a minute of pip) likewise runs on bpy 4.5
# only; the stock-Blender test runs on both (each with a bare venv of its own bpy, under build/).
# The bpy 5.0 venv has no torch; add-on tests that launch `python -m core` use the main venv's.
NS_TORCH_PYTHON="$root/.venv/bin/python" \
  run "Blender side, bpy 5.0" .venv-bpy5/bin/python -m pytest -q "${bpy_datagen[@]}" tests/addon \
  --deselect tests/addon/test_real_pipeline.py::test_render_train_reconstruct_import \
  --deselect tests/addon/test_setup_reconstruction.py::test_setup_builds_core_and_reconstruct_runs_it "$@"
run "torch side" .venv/bin/python -m pytest -q tests/core "$@"
run "ruff" .venv/bin/ruff check .
run "ruff format" .venv/bin/ruff format --check .
exit $status
