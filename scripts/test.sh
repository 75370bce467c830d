#!/usr/bin/env bash
# The test command: sets everything up, then runs
#   1. the Blender-side suite (datagen + add-on) with bpy 4.5 LTS,
#   2. the tests of that suite that drive Blender, with bpy 5.0 (API-change coverage),
#   3. the torch-side suite (core), beside 1 and 2,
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
# The torch side runs beside the Blender suites: those wait on Blender and core subprocesses
# much of the time (the whole command used about one of the two cores on average when the suites
# ran one after another), so together they finish in less wall time. Its output is printed after
# theirs.
torch_log="$(mktemp)"
( .venv/bin/python -m pytest -q tests/core "$@" >"$torch_log" 2>&1; echo $? >"$torch_log.rc" ) &
torch_pid=$!
run "Blender side, bpy 4.5" .venv/bin/python -m pytest -q tests/datagen tests/addon "$@"
# bpy 5.0 (API-change coverage) runs the tests whose subject is Blender's API: rendering and
# cameras, the entry script, the extension's install, panel, importers, scene export, operators
# and bad input in the scene. The tests that never touch bpy (numpy-only formats, conventions,
# shapes, supervision; the coordinator's worker/resume logic of test_pipeline; the add-on's job
# runner in test_jobs) ran above with the same numpy pin and would only repeat themselves.
bpy_datagen=(tests/datagen/test_blender_camera.py tests/datagen/test_cli.py
             tests/datagen/test_leftovers.py tests/datagen/test_render.py)
bpy_addon=(tests/addon/test_background.py tests/addon/test_bad_input.py
           tests/addon/test_blender_python.py tests/addon/test_extension.py
           tests/addon/test_import.py tests/addon/test_panel.py tests/addon/test_scene_export.py
           tests/addon/test_stock_blender.py tests/addon/test_untrusted_input.py)
# Run once, on bpy 4.5: the whole render -> train -> reconstruct -> import pipeline
# (test_real_pipeline; with bpy 5.0 its parts run in the tests above), "Set up reconstruction"
# (about a minute of pip building a torch venv, and its failure path: Blender is only the
# launcher there), and the operator tests whose extra work is core's, not Blender's (the
# selection reconstructed by a trained ONet, by the shipped ConvONet, a vertex cloud surfaced:
# the selection's export and the import of the result run in the other operator tests; a
# --deselect is a node-id prefix, so the selection's clean-up-on-failure test goes with the first).
# The stock-Blender test runs on both (each with a bare venv of its own bpy, under build/).
# The bpy 5.0 venv has no torch; add-on tests that launch `python -m core` use the main venv's.
bg=tests/addon/test_background.py
NS_TORCH_PYTHON="$root/.venv/bin/python" \
  run "Blender side, bpy 5.0" .venv-bpy5/bin/python -m pytest -q "${bpy_datagen[@]}" "${bpy_addon[@]}" \
  --deselect "$bg::test_reconstruct_from_the_selection" \
  --deselect "$bg::test_reconstruct_the_selection_with_the_shipped_convonet" \
  --deselect "$bg::test_surface_a_vertices_only_object_with_sap" "$@"
wait "$torch_pid"
echo "=== torch side (ran beside the Blender suites)"
cat "$torch_log"
torch_rc="$(cat "$torch_log.rc" 2>/dev/null || echo 1)"
if [ "$torch_rc" -ne 0 ]; then echo "=== FAILED ($torch_rc): pytest tests/core"; status=1; fi
rm -f "$torch_log" "$torch_log.rc"
run "ruff" .venv/bin/ruff check .
run "ruff format" .venv/bin/ruff format --check .
exit $status
