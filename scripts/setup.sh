#!/usr/bin/env bash
# Creates or refreshes the project's two virtual environments from requirements/*.txt.
#   .venv       Python 3.11: torch 2.13.0 (CPU), bpy 4.5 LTS and everything else
#   .venv-bpy5  Python 3.11: bpy 5.0.1 for the Blender-side tests (no torch)
# Idempotent: an environment is rebuilt only when its requirements file changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
PYTHON="${PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
"$PYTHON" - <<'PY'
import sys
if sys.version_info[:2] != (3, 11):
    sys.exit(f"Python 3.11 is required (bpy wheels exist for 3.11 only), found {sys.version.split()[0]}")
PY

make_env() {  # make_env DIR REQUIREMENTS
  local dir="$1" req="$2" stamp="$1/.requirements.sha256"
  local want
  want="$(sha256sum "$req" | cut -d' ' -f1)"
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    return 0
  fi
  echo "setup: building $dir from $req" >&2
  rm -rf "$dir"
  "$PYTHON" -m venv "$dir"
  "$dir/bin/python" -m pip install --quiet --upgrade pip
  "$dir/bin/python" -m pip install --quiet -r "$req"
  # Guard against a dependency having pulled in a different torch build.
  "$dir/bin/python" - <<'PY'
import importlib.util
if importlib.util.find_spec("torch") is not None:
    import torch
    assert torch.__version__.startswith("2.13.0"), f"unexpected torch {torch.__version__}"
    assert torch.version.cuda is None, "a CUDA build of torch was installed; only the CPU build is allowed"
PY
  echo "$want" > "$stamp"
}

make_env .venv requirements/main.txt
if [ "${NS_SKIP_BPY5:-0}" != "1" ]; then
  make_env .venv-bpy5 requirements/bpy5.txt
fi
