"""The child process behind "Set up reconstruction": a venv with core's pinned requirements.

    <base python> setup_core.py --env ENV_DIR --requirements core.txt --project EXT_DIR
        [--find-links WHEELS] [--extra-index-url URL]

1. ``<base python> -m venv ENV_DIR`` (Blender's own Python by default; the venv gets pip from
   its ``ensurepip``, offline);
2. ``ENV_DIR/bin/python -m pip install --no-compile -r core.txt`` (with ``--no-index
   --find-links WHEELS`` when a wheel folder is given: nothing from the network);
3. ``ENV_DIR/bin/python -m core --help`` with ``EXT_DIR`` (the extension, which carries core's
   source) on PYTHONPATH: the environment must run the real core.

Progress goes out as the add-on's protocol lines (``NS_PROGRESS``, ``NS_ERROR``:
:mod:`datagen.progress`, found beside this file's package); pip's own output goes to the log
unchanged. Exit 0 and a last line ``NS_SETUP_PYTHON <interpreter>`` on success. On any failure
the half-made ENV_DIR is removed, an ``NS_ERROR`` line says what went wrong in words (no network,
disk full, a requirement pip could not find), and the status is 1. This script runs in a plain
Python (no bpy): standard library only, besides the protocol module.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

if __package__:  # imported by the add-on (for venv_python): relative, like every add-on module
    from ..datagen.progress import error_line, progress_line
else:  # run as a script by the base Python: sys.path[0] is this folder, whose modules must not
    # shadow anything; the extension (datagen beside blender_addon) goes in instead.
    _HERE = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
    sys.path.insert(0, str(_HERE.parent))
    from datagen.progress import error_line, progress_line

RESULT_TAG = "NS_SETUP_PYTHON"
STEPS = 4


def venv_python(env: Path) -> Path:
    """The interpreter of a venv (Windows: ``Scripts/python.exe``)."""
    return env / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


#: pip's words for the failures a user can act on, first match wins.
_PIP_FAILURES: tuple[tuple[str, str], ...] = (
    (r"No space left on device|Errno 28|ENOSPC", "the disk is full"),
    (
        r"NewConnectionError|Temporary failure in name resolution|Name or service not known|"
        r"Failed to establish a new connection|Network is unreachable|ConnectTimeout|ReadTimeout|"
        r"getaddrinfo failed",
        "no network: pip could not reach the package index (give a wheel folder to install offline)",
    ),
    (r"Permission denied|Errno 13", "permission denied writing the environment"),
)


def explain_pip_failure(output: str, find_links: str | None) -> str:
    """A sentence for what went wrong in pip's ``output`` (the tail of its log)."""
    for pattern, words in _PIP_FAILURES:
        if re.search(pattern, output):
            return words
    m = re.search(r"No matching distribution found for (\S+)", output)
    if m:
        where = f"in the wheel folder {find_links}" if find_links else "on the package index"
        return f"pip found no {m.group(1)} {where}"
    lines = [ln.strip() for ln in output.splitlines() if ln.strip().startswith("ERROR:")]
    return lines[-1] if lines else "pip failed (see the log)"


def _say(line: str) -> None:
    print(line, flush=True)


def _run_streaming(cmd: list[str], env: dict[str, str] | None = None) -> tuple[int, str]:
    """Run ``cmd``, copying its output to ours line by line; returns (status, output)."""
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1
    )
    out: list[str] = []
    assert proc.stdout is not None
    for line in proc.stdout:
        out.append(line)
        sys.stdout.write(line)
        sys.stdout.flush()
        m = re.match(
            r"\s*(Collecting|Processing|Downloading|Installing collected packages:)\s*(\S*)", line
        )
        if m:
            what = m.group(2) if m.group(1) != "Installing collected packages:" else "packages"
            step = 3 if m.group(1).startswith("Installing") else 2
            _say(progress_line(step - 1, STEPS, f"pip: {m.group(1).lower().rstrip(':')} {what}"))
    return proc.wait(), "".join(out)


def setup(args: argparse.Namespace) -> Path:
    """Make the environment; raises RuntimeError with the user's message on failure."""
    env_dir = Path(args.env)
    if env_dir.exists():
        raise RuntimeError(f"{env_dir}: already exists; choose another folder")
    _say(progress_line(0, STEPS, f"creating the environment in {env_dir}"))
    status, out = _run_streaming([sys.executable, "-m", "venv", str(env_dir)])
    if status != 0:
        raise RuntimeError(f"{sys.executable} -m venv failed: {explain_pip_failure(out, None)}")
    python = venv_python(env_dir)
    _say(progress_line(1, STEPS, "installing core's requirements"))
    cmd = [str(python), "-m", "pip", "install", "--no-compile", "--progress-bar", "off",
           "--disable-pip-version-check", "-r", str(args.requirements)]  # fmt: skip
    if args.find_links:
        cmd += ["--no-index", "--find-links", str(args.find_links)]
    elif args.extra_index_url:
        cmd += ["--extra-index-url", args.extra_index_url]
    _say(f"$ {shlex.join(cmd)}")  # the log says exactly what pip was asked
    status, out = _run_streaming(cmd)
    if status != 0:
        raise RuntimeError(f"{args.requirements}: {explain_pip_failure(out, args.find_links)}")
    _say(progress_line(3, STEPS, "checking: python -m core --help"))
    env = {**os.environ, "PYTHONPATH": str(args.project), "PYTHONNOUSERSITE": "1"}
    r = subprocess.run(
        [str(python), "-m", "core", "--help"], capture_output=True, text=True, env=env, timeout=300
    )
    sys.stdout.write(r.stdout + r.stderr)
    if r.returncode != 0 or "usage:" not in r.stdout:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"{python}: 'python -m core --help' failed: {last}")
    _say(progress_line(STEPS, STEPS, "core runs"))
    return python


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True, help="the venv folder to create (must not exist)")
    parser.add_argument("--requirements", required=True, type=Path)
    parser.add_argument("--project", required=True, type=Path, help="folder holding core/")
    parser.add_argument("--find-links", default=None, help="install only from this wheel folder")
    parser.add_argument("--extra-index-url", default=None)
    args = parser.parse_args(argv)
    try:
        python = setup(args)
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        shutil.rmtree(args.env, ignore_errors=True)
        message = str(e) if isinstance(e, RuntimeError) else f"{type(e).__name__}: {e}"
        if isinstance(e, OSError) and e.errno == 28:
            message = f"the disk is full ({e})"
        _say(error_line(message))
        return 1
    _say(f"{RESULT_TAG} {python}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
