""" "Set up reconstruction" (the add-on's preferences): a venv with core's pinned requirements,
made from a local wheel folder (pip --no-index --find-links, never the network), recorded as
'Python for core' and checked with ``python -m core --help``; then the Reconstruct operator runs
the real core through it, from the extension's own copy of core (no project checkout). When pip
fails the report says why with the log, and the previous interpreter stays.

The wheel folder is made once by ``pip download -r requirements/core.txt`` (cached under
``~/.cache/neural_scenes/core-wheels``; torch is this machine's CPU build, checked). Installing
torch and the rest into a fresh venv takes about a minute on two cores, so scripts/test.sh runs
this file with bpy 4.5 only.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import subprocess
import sys
from pathlib import Path

import bpy
import pytest

ROOT = Path(__file__).resolve().parents[2]
CORE_REQUIREMENTS = ROOT / "requirements" / "core.txt"


@pytest.fixture(scope="session")
def core_wheels() -> Path:
    """A folder holding every wheel core's requirements need (made once, then reused)."""
    digest = hashlib.sha256(CORE_REQUIREMENTS.read_bytes()).hexdigest()[:16]
    base = Path(
        os.environ.get("NS_CORE_WHEELS", Path.home() / ".cache" / "neural_scenes" / "core-wheels")
    )
    folder = base / digest
    stamp = folder / ".complete"
    if not stamp.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(
            [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:",
             "--dest", str(folder), "-r", str(CORE_REQUIREMENTS)],
            capture_output=True, text=True,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr[-3000:]
        stamp.write_text(digest)
    names = [p.name for p in folder.glob("*.whl")]
    (torch,) = [n for n in names if n.startswith("torch-")]
    assert torch.startswith("torch-2.13.0+cpu-"), torch  # the CPU build, never a CUDA one
    assert not [n for n in names if n.startswith(("nvidia", "triton"))], names
    return folder


def _ops(addon):
    return importlib.import_module(f"{addon.__name__}.operators")


def _prefs_mod(addon):
    return importlib.import_module(f"{addon.__name__}.preferences")


def test_pip_failures_are_explained(addon) -> None:
    setup_core = importlib.import_module(f"{addon.__name__}.setup_core")
    explain = setup_core.explain_pip_failure
    assert explain("OSError: [Errno 28] No space left on device: '/x'", None) == "the disk is full"
    net = "WARNING: Retrying ... NewConnectionError('<...>: Failed to establish a new connection')"
    assert explain(net, None).startswith("no network")
    missing = "ERROR: No matching distribution found for torch==2.13.0"
    assert explain(missing, "/w") == "pip found no torch==2.13.0 in the wheel folder /w"
    assert explain(missing, None) == "pip found no torch==2.13.0 on the package index"
    assert explain("ERROR: something else\n", None) == "ERROR: something else"


def test_a_failed_setup_reports_why_and_keeps_the_previous_interpreter(
    addon, addon_prefs, tmp_path: Path
) -> None:
    addon_prefs.log_dir = str(tmp_path / "logs")
    addon_prefs.core_python_path = previous = sys.executable  # a working one, from before
    envs = tmp_path / "envs"
    with pytest.raises(RuntimeError, match=r"wheel folder does not exist"):
        bpy.ops.ns.setup_reconstruction(
            wheels=str(tmp_path / "nope"), env_root=str(envs), mode="WAIT"
        )
    empty = tmp_path / "wheels"
    empty.mkdir()
    with pytest.raises(RuntimeError) as info:
        bpy.ops.ns.setup_reconstruction(
            wheels=str(empty), env_root=str(envs), mode="WAIT", timeout=600
        )
    text = str(info.value)
    assert "set up reconstruction: failed" in text and "Traceback" not in text
    assert f"pip found no torch==2.13.0 in the wheel folder {empty}" in text, text
    assert "(log: " in text
    assert addon_prefs.core_python_path == previous
    assert envs.is_dir() and list(envs.iterdir()) == []  # the half-made venv is gone
    # The log, one click away (the preferences' Log button).
    assert bpy.ops.ns.show_log(slot="setup") == {"FINISHED"}
    log = bpy.data.texts["ns setup log"].as_string()
    assert "No matching distribution found for torch==2.13.0" in log and "--no-index" in log


def test_setup_builds_core_and_reconstruct_runs_it(
    addon, addon_prefs, core_wheels: Path, tiny_model, tmp_path: Path
) -> None:
    prefs_mod = _prefs_mod(addon)
    addon_prefs.log_dir = str(tmp_path / "logs")
    addon_prefs.project_root = ""  # no checkout: core comes from the extension zip
    addon_prefs.core_python_path = ""
    envs = tmp_path / "envs"
    (envs / "env-older").mkdir(parents=True)  # a superseded environment
    assert bpy.ops.ns.setup_reconstruction.poll()
    result = bpy.ops.ns.setup_reconstruction(
        wheels=str(core_wheels), env_root=str(envs), mode="WAIT", timeout=900
    )
    assert result == {"FINISHED"}
    python = Path(addon_prefs.core_python_path)
    assert python.is_file() and python.parent.parent.parent == envs, python
    assert [p.name for p in envs.iterdir()] == [python.parent.parent.name]  # the older one went
    log = (tmp_path / "logs").glob("setup-*.log")
    text = next(log).read_text()
    assert "--no-index" in text and "usage: python -m core" in text and "NS_SETUP_PYTHON" in text
    torch = subprocess.run([str(python), "-c", "import torch; print(torch.__version__, torch.version.cuda)"],
                           capture_output=True, text=True)  # fmt: skip
    assert torch.stdout.split() == ["2.13.0+cpu", "None"], torch.stdout + torch.stderr
    assert prefs_mod.core_blocker(addon_prefs) is None
    assert prefs_mod.reconstruction_status(addon_prefs) == f"Reconstructions run with {python}"
    # The core a reconstruction job imports is the extension's own copy, even when started from
    # a folder holding another core/ (this checkout: pytest's working directory).
    jobs = importlib.import_module(f"{addon.__name__}.jobs")
    env = jobs.child_env(prefs_mod.child_pythonpath(addon_prefs, for_core=True))
    where = subprocess.run([str(python), "-c", "import core; print(core.__file__)"], env=env,
                           capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    assert Path(where.stdout.strip()).is_relative_to(prefs_mod.EXTENSION_DIR), (
        where.stdout + where.stderr
    )
    # Reconstruct, through the new interpreter, with the real core.
    out = tmp_path / "bundle"
    result = bpy.ops.ns.reconstruct(
        checkpoint=str(tiny_model["checkpoint"]), dataset=str(tiny_model["dataset"]),
        instance=str(tiny_model["instance"]), out=str(out), device="cpu", mode="WAIT", timeout=300,
    )  # fmt: skip
    assert result == {"FINISHED"}
    (rlog,) = (tmp_path / "logs").glob("reconstruct-*.log")
    assert rlog.read_text().splitlines()[0].startswith(f"# {python} -m core reconstruct")
    from datagen.bundle import read_bundle

    b = read_bundle(out)
    assert b.method == "onet" and b.source["instance"] == str(tiny_model["instance"])
    cams = [o for o in bpy.data.objects if o.type == "CAMERA"]
    assert len(cams) == len(tiny_model["views"])  # the bundle was imported with its cameras
