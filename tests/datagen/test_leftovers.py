"""What renders leave outside and inside a dataset: scratch folders, Blender's session folders,
file modes (bpy 4.5 and 5.0).

- The renderer's scratch folder is ``ns-render-<pid>-*`` (in /dev/shm); it goes when the renderer
  closes or the process exits, and a dead process's is removed by the next renderer.
- Every worker gets a TMPDIR of its own, ``ns-worker-<coordinator pid>-*``, where Blender's
  ``blender_*`` session folder lands; the coordinator removes it (and a killed worker's scratch)
  once the worker has exited, kill -9 included.
- Every file of a rendered dataset has mode 0666 & ~umask and every folder 0777 & ~umask (no
  mkstemp/mkdtemp 0600/0700).

The subprocess tests point TMPDIR at a private folder, so other processes' temporaries on the
machine cannot disturb them (nor they those).
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import bpy  # noqa: F401  (the Blender-side suite always has bpy: a venv without it must fail)
import pytest

from datagen import coordinator
from datagen.blender import render as R
from datagen.dataset import read_json
from datagen.scratch import RENDER_SCRATCH_PREFIX, WORKER_TMP_PREFIX, scratch_base
from datagen.settings import JobSpec, RenderSettings

ROOT = Path(__file__).resolve().parents[2]
TINY = [
    "--views",
    "2",
    "--resolution",
    "32",
    "--samples",
    "4",
    "--points",
    "2000",
    "--surface-points",
    "2000",
]
TINY_SETTINGS = RenderSettings(views=2, resolution=32, samples=4, n_points=2000, n_surface=2000)

needs_proc = pytest.mark.skipif(
    not list(Path("/proc/self/task").glob("*/children")),
    reason="needs Linux /proc/<pid>/task/<tid>/children",
)


def _env(**extra: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("DATAGEN_RENDER_FN", "NS_PROGRESS_PROTOCOL")
    }
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


def _children(pid: int) -> set[int]:
    """The child processes of ``pid`` (from /proc; every thread's, though workers are started
    from the main one)."""
    kids = set()
    for f in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            kids.update(int(x) for x in f.read_text().split())
        except OSError:
            continue
    return kids


def _scratch_dirs(pid: int, tmp: Path) -> list[Path]:
    """Render scratch folders of process ``pid`` (in /dev/shm, or under ``tmp`` without one)."""
    found = list(scratch_base().glob(f"{RENDER_SCRATCH_PREFIX}{pid}-*"))
    return found + list(tmp.rglob(f"{RENDER_SCRATCH_PREFIX}{pid}-*"))


def assert_modes(root: Path, umask: int) -> None:
    """Every file under ``root`` (hidden ones too) is 0666 & ~umask, every folder 0777 & ~umask."""
    wrong = []
    for p in [root, *root.rglob("*")]:
        mode = stat.S_IMODE(p.lstat().st_mode)
        want = (0o777 if p.is_dir() else 0o666) & ~umask
        if mode != want:
            wrong.append(f"{p.relative_to(root.parent)}: {oct(mode)}, want {oct(want)}")
    assert not wrong, wrong[:10]


def test_render_scratch_is_named_after_its_process_and_swept_when_that_is_gone() -> None:
    base = scratch_base()
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()  # a pid whose process has just ended
    tag = f"test{os.getpid()}"
    stale = base / f"ns-render-{ended.pid}-{tag}"
    live = base / f"ns-render-{os.getppid()}-{tag}"  # pytest's parent: alive
    unnamed = base / f"ns-render-{tag}x"  # no pid in the name: not ours to judge
    for d in (stale, live, unnamed):
        d.mkdir()
    (stale / "image.exr").write_bytes(b"left by a killed render")
    try:
        r = R.Renderer(reset=False)
        try:
            assert not stale.exists()
            assert live.is_dir() and unnamed.is_dir()
            assert r._tmp.parent == base and r._tmp.name.startswith(f"ns-render-{os.getpid()}-")
            assert r._tmp.is_dir()
        finally:
            r.close()
        assert not r._tmp.exists()
    finally:
        for d in (stale, live, unnamed):
            shutil.rmtree(d, ignore_errors=True)


def test_render_scratch_goes_at_process_exit(tmp_path: Path) -> None:
    """A process that exits without closing its renderer (a worker at the end of its stdin, or
    after SIGTERM) leaves no scratch folder."""
    code = (
        "import sys\nfrom datagen.blender import render as R\n"
        "r = R.get_renderer()\nprint(r._tmp)\nsys.exit(0)\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=_env(TMPDIR=str(tmp_path)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    scratch = Path(r.stdout.strip().splitlines()[-1])
    assert scratch.name.startswith(RENDER_SCRATCH_PREFIX)
    assert not scratch.exists()
    assert not list(tmp_path.iterdir())  # Blender's own session folder went too


def test_in_process_render_follows_umask_022(tmp_path: Path) -> None:
    """Rendered in this process under umask 022: files 0644, folders 0755 (locks, manifest,
    splits, instance files and folders); closing the renderer removes its scratch folder."""
    job = JobSpec(classes=["mug"], instances=1, seed=0, settings=TINY_SETTINGS)
    old = os.umask(0o022)
    try:
        summary = coordinator.render_dataset(
            tmp_path / "ds", job, coordinator.RunOptions(in_process=True, progress="none")
        )
    finally:
        os.umask(old)
    try:
        assert summary.rendered == 1 and not summary.failed
        assert len(_scratch_dirs(os.getpid(), tmp_path)) == 1  # the process-wide renderer's
    finally:
        R.reset_scene()
    assert not _scratch_dirs(os.getpid(), tmp_path)
    assert (tmp_path / "ds" / "mug" / "000000" / "rgb" / "000000.png").is_file()
    assert_modes(tmp_path / "ds", 0o022)


@needs_proc
def test_killed_worker_leaves_no_temporaries_and_files_follow_umask_027(tmp_path: Path) -> None:
    """A worker is SIGKILLed while it renders the second of two instances (the coordinator lives
    on and fails that instance). No worker TMPDIR, Blender session folder, render scratch folder
    or instance temporary is left, and under umask 027 every file of the dataset is 0640, every
    folder 0750."""
    tmp = tmp_path / "tmp"  # the run's TMPDIR
    tmp.mkdir()
    out = tmp_path / "ds"
    cmd = [
        sys.executable,
        "-m",
        "datagen",
        "render",
        str(out),
        "--classes",
        "mug",
        "--instances",
        "2",
        *TINY,
        "--no-progress",
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=_env(TMPDIR=str(tmp)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        umask=0o027,
    )
    seen: set[int] = set()
    killed: list[Path] = []  # what the killed worker had: its scratch folder and TMPDIR
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        workers = _children(proc.pid)
        seen |= workers
        # The second instance's temporary exists only while the worker renders it.
        if not killed and len(workers) == 1 and list((out / "mug").glob(".tmp-000001-*")):
            (pid,) = workers
            killed = [*_scratch_dirs(pid, tmp), *tmp.glob(f"{WORKER_TMP_PREFIX}{proc.pid}-*")]
            blender = list(tmp.glob(f"{WORKER_TMP_PREFIX}{proc.pid}-*/blender_*"))
            os.kill(pid, signal.SIGKILL)
            assert len(killed) == 2 and len(blender) == 1, (
                killed,
                blender,
            )  # Blender used its TMPDIR
        time.sleep(0.02)
    _, err = proc.communicate(timeout=60)
    assert killed, "the worker was never seen rendering the second instance: " + err
    assert proc.returncode == 1, err
    doc = read_json(out / "manifest.json")
    assert doc["instances"]["mug/000000"]["status"] == "complete"
    assert doc["instances"]["mug/000001"]["status"] == "failed"
    assert "exited with code -9" in doc["instances"]["mug/000001"]["error"]
    assert not [p for p in killed if p.exists()]
    assert not list(tmp.iterdir()), sorted(p.name for p in tmp.rglob("*"))
    assert not [d for pid in seen for d in _scratch_dirs(pid, tmp)]
    assert sorted(p.name for p in (out / "mug").iterdir()) == ["000000"]
    assert_modes(out, 0o027)
