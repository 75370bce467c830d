"""blender_addon.jobs without Blender: progress parsing, process jobs (finish, fail, cancel of the
whole process group), step jobs, the command lines, and a real datagen error reaching a job.

``jobs`` imports the protocol relatively (``from ..datagen.progress import ...``), as every module
of the extension does, so it is loaded here the way the extension zip loads it: as a module of a
package that holds both ``blender_addon`` and ``datagen`` (the repository root).
"""

from __future__ import annotations

import importlib
import os
import sys
import textwrap
import time
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_TREE = "ns_source_tree"  # the repository root as a package, like bl_ext.<repo>.neural_scenes


def _from_tree(module: str) -> types.ModuleType:
    if _TREE not in sys.modules:
        pkg = types.ModuleType(_TREE)
        pkg.__path__ = [
            str(ROOT)
        ]  # only a search path: the root __init__ (registration) never runs
        sys.modules[_TREE] = pkg
    return importlib.import_module(f"{_TREE}.{module}")


jobs = _from_tree("blender_addon.jobs")
progress = _from_tree("datagen.progress")


@pytest.mark.parametrize(
    ("line", "done", "total", "message"),
    [
        ("NS_PROGRESS 3 10 rendering chair/000001", 3, 10, "rendering chair/000001"),
        ("NS_PROGRESS 0 2 render", 0, 2, "render"),
        ("NS_PROGRESS 5 ? training", 5, None, "training"),
        ("NS_PROGRESS 1.5 4", 1.5, 4, ""),
        (
            "[worker 2] NS_PROGRESS 7 8 chair/000007 complete, 3.1 views/s",
            7,
            8,
            "chair/000007 complete, 3.1 views/s",
        ),
        ("render:  45%|####5     | 9/20 [00:01<00:02,  8.10it/s]", 9, 20, "render"),
        (" 10%|#         | 1/10 [00:00<?, ?it/s]", 1, 10, ""),
        (
            "epoch 3: 100%|##########| 1.20k/1.20k [01:02<00:00, 19.3it/s, loss=0.1]",
            1200,
            1200,
            "epoch 3",
        ),
    ],
)
def test_parse_progress(line: str, done: float, total: float | None, message: str) -> None:
    p = jobs.parse_progress(line)
    assert p is not None
    assert (p.done, p.total, p.message) == (done, total, message)


@pytest.mark.parametrize(
    "line",
    [
        "",
        "Fra:1 Mem:12.3M | Rendering 5/16 samples",
        "loss 0.5 at 3/10",
        "NS_PROGRESS oops",
        "100% done",
        "NS_PROGRESSIVE 1 2",
    ],
)
def test_parse_progress_ignores_other_output(line: str) -> None:
    assert jobs.parse_progress(line) is None


def test_progress_line_round_trips() -> None:
    line = jobs.progress_line(2, 5, "two\nlines  here")
    assert line == "NS_PROGRESS 2 5 two lines here"
    assert jobs.parse_progress(line) == jobs.Progress(2, 5, "two lines here")
    assert jobs.parse_progress(jobs.progress_line(1, None)) == jobs.Progress(1, None, "")
    assert jobs.parse_error("NS_ERROR checkpoint: not found") == "checkpoint: not found"
    assert jobs.parse_error("NS_ERRORS") is None
    assert (
        jobs.parse_error("error: /d/chair/0/points.npz: file is missing")
        == "/d/chair/0/points.npz: file is missing"
    )
    assert jobs.parse_error(
        "python -m datagen render: error: argument --classes: unknown class 'x'"
    ) == ("argument --classes: unknown class 'x'")
    assert jobs.parse_error("no errors here: all good") is None


def test_the_protocol_is_datagens() -> None:
    # One implementation: the add-on's names are datagen.progress's objects.
    assert jobs.Progress is progress.Progress and jobs.parse_progress is progress.parse_progress
    assert jobs.parse_error is progress.parse_error and jobs.progress_line is progress.progress_line
    assert (jobs.PROGRESS_TAG, jobs.ERROR_TAG, jobs.PROTOCOL_ENV) == (
        "NS_PROGRESS",
        "NS_ERROR",
        "NS_PROGRESS_PROTOCOL",
    )
    assert issubclass(jobs.Waiting, jobs.Progress)


def test_log_follower_splits_carriage_returns_and_keeps_partial_lines(tmp_path: Path) -> None:
    log = tmp_path / "x.log"
    log.write_bytes(b"a\r\nb 1/2\rb 2/2\npart")
    f = jobs.LogFollower(log)
    assert f.read_lines() == ["a", "b 1/2", "b 2/2"]
    with open(log, "ab") as fh:
        fh.write(b"ial\n")
    assert f.read_lines() == ["partial"]
    assert f.read_lines(final=True) == []


def _script(tmp_path: Path, body: str) -> list[str]:
    p = tmp_path / "child.py"
    p.write_text(textwrap.dedent(body))
    return [sys.executable, str(p)]


def test_process_job_finishes_with_progress(tmp_path: Path) -> None:
    cmd = _script(
        tmp_path,
        """
        import os, sys
        assert os.environ["NS_PROGRESS_PROTOCOL"] == "1"
        for i in range(1, 4):
            print(f"NS_PROGRESS {i} 3 step", flush=True)
        print("bye", file=sys.stderr)
        """,
    )
    job = jobs.ProcessJob(cmd, tmp_path / "logs" / "a.log", label="child", env=jobs.child_env())
    assert job.wait(timeout=30) == jobs.FINISHED
    assert job.returncode == 0 and job.fraction == 1.0
    assert job.progress == jobs.Progress(3, 3, "step")
    text = (tmp_path / "logs" / "a.log").read_text()
    assert text.startswith("# ") and "bye" in text  # the command, then stdout + stderr


def test_process_job_failure_carries_the_error(tmp_path: Path) -> None:
    cmd = _script(
        tmp_path,
        'print("NS_ERROR /data/x.ckpt: not a checkpoint", flush=True); raise SystemExit(3)',
    )
    job = jobs.ProcessJob(cmd, tmp_path / "b.log", env=jobs.child_env())
    assert job.wait(timeout=30) == jobs.FAILED
    assert job.returncode == 3
    assert "exit code 3" in job.message and "/data/x.ckpt: not a checkpoint" in job.message


def test_an_ns_error_line_wins_over_later_error_like_output(tmp_path: Path) -> None:
    cmd = _script(
        tmp_path,
        """
        import sys
        print("NS_ERROR the real problem", flush=True)
        print("error: a later, less exact line", file=sys.stderr, flush=True)
        raise SystemExit(1)
    """,
    )
    job = jobs.ProcessJob(cmd, tmp_path / "e.log", env=jobs.child_env())
    assert job.wait(timeout=30) == jobs.FAILED
    assert job.message == "failed: exit code 1: the real problem"


def _datagen_env() -> dict[str, str]:
    base = {
        k: v
        for k, v in os.environ.items()
        if k not in ("DATAGEN_RENDER_FN", "NS_PROGRESS_PROTOCOL")
    }
    return jobs.child_env([ROOT], base=base)  # sets NS_PROGRESS_PROTOCOL, as for every add-on job


def test_a_datagen_error_reaches_the_job_through_its_ns_error_line(tmp_path: Path) -> None:
    """The real ``python -m datagen render`` into a folder that is not a dataset: datagen refuses
    it, prints NS_ERROR with the reason, and the add-on's job shows exactly that."""
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("not a dataset")
    cmd = jobs.datagen_render_command(
        [sys.executable, "-m", "datagen"],
        out=folder,
        classes=["chair"],
        instances=1,
        views=2,
        resolution=32,
        seed=0,
        samples=4,
    )
    log = tmp_path / "render.log"
    job = jobs.ProcessJob(cmd, log, env=_datagen_env(), cwd=ROOT)
    assert job.wait(timeout=120) == jobs.FAILED
    assert job.returncode == 1
    tagged = [line for line in log.read_text().splitlines() if line.startswith("NS_ERROR ")]
    assert len(tagged) == 1, log.read_text()
    reason = progress.parse_error_tag(tagged[0])
    assert (
        reason.startswith(f"{folder}: not empty and not a datagen dataset")
        and "notes.txt" in reason
    )
    assert job.message == f"failed: exit code 1: {reason}"
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]  # nothing written

    # A usage error too (exit status 2): argparse's message, on the NS_ERROR line.
    bad = jobs.datagen_render_command(
        [sys.executable, "-m", "datagen"],
        out=tmp_path / "new",
        classes=["teapot"],
        instances=1,
        views=2,
        resolution=32,
        seed=0,
    )
    job = jobs.ProcessJob(bad, tmp_path / "usage.log", env=_datagen_env(), cwd=ROOT)
    assert job.wait(timeout=120) == jobs.FAILED and job.returncode == 2
    assert (
        "NS_ERROR argument --classes: unknown class 'teapot'"
        in (tmp_path / "usage.log").read_text()
    )
    assert job.message.startswith("failed: exit code 2: argument --classes: unknown class 'teapot'")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(os.name != "posix", reason="process groups")
def test_cancel_terminates_the_whole_process_group(tmp_path: Path) -> None:
    """The child starts a grandchild that ignores SIGTERM; cancel must leave neither behind."""
    pidfile = tmp_path / "grandchild.pid"
    cmd = _script(
        tmp_path,
        f"""
        import subprocess, sys, time
        g = subprocess.Popen([sys.executable, "-c",
            "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(120)"])
        open({str(pidfile)!r}, "w").write(str(g.pid))
        print("NS_PROGRESS 1 100 working", flush=True)
        time.sleep(120)
        """,
    )
    job = jobs.ProcessJob(cmd, tmp_path / "c.log", env=jobs.child_env(), grace=1.0)
    deadline = time.monotonic() + 30
    while not (pidfile.exists() and pidfile.read_text()) or job.progress is None:
        assert job.poll() == jobs.RUNNING
        assert time.monotonic() < deadline
        time.sleep(0.05)
    grandchild = int(pidfile.read_text())
    assert _alive(job.pid) and _alive(grandchild)
    assert job.fraction == pytest.approx(0.01)
    job.cancel()
    assert job.state == jobs.CANCELLED
    deadline = time.monotonic() + 10
    while _alive(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(job.pid)
    assert not _alive(grandchild)


def test_step_job_cancel_runs_cleanup_and_wait_times_out(tmp_path: Path) -> None:
    cleaned = []

    def steps():
        try:
            for i in range(1000):
                yield jobs.Progress(i, 1000, "step")
        finally:
            cleaned.append(True)

    job = jobs.StepJob(steps(), "steps", log_path=tmp_path / "s.log")
    for _ in range(3):
        job.poll()
    assert job.progress == jobs.Progress(2, 1000, "step")
    job.cancel()
    assert job.state == jobs.CANCELLED and cleaned == [True]

    def forever():
        while True:
            yield jobs.Waiting(0, None, "waiting")

    with pytest.raises(TimeoutError):
        jobs.StepJob(forever(), "forever").wait(timeout=0.3, interval=0.05)


def test_step_job_failure_is_a_state_not_an_exception() -> None:
    def steps():
        yield jobs.Progress(1, 2)
        raise ValueError("bad data")

    job = jobs.StepJob(steps(), "failing")
    assert job.wait(timeout=5) == jobs.FAILED
    assert "ValueError: bad data" in job.message


def test_commands() -> None:
    cmd = jobs.datagen_render_command(
        ["py", "-m", "datagen"],
        out="/o",
        classes=["chair", "mug"],
        instances=2,
        views=3,
        resolution=32,
        seed=5,
        samples=4,
    )
    assert cmd == [
        "py", "-m", "datagen", "render", "--out", "/o", "--classes", "chair,mug", "--instances", "2",
        "--views", "3", "--resolution", "32", "--seed", "5", "--samples", "4",
    ]  # fmt: skip
    cmd = jobs.core_reconstruct_command(
        "py", checkpoint="c.pt", dataset="/d", instance="chair/000000", out="/b"
    )
    assert cmd == [
        "py", "-m", "core", "reconstruct", "--checkpoint", "c.pt", "--dataset", "/d", "--instance", "chair/000000",
        "--out", "/b", "--progress-lines",
    ]  # fmt: skip
    assert jobs.core_reconstruct_command("py", checkpoint="c", dataset="d", instance="a/b", out="o", method="onet", device="cpu")[-4:] == [
        "--method", "onet", "--device", "cpu",
    ]  # fmt: skip
    shipped = jobs.core_reconstruct_command(
        "py", checkpoint=None, model="convonet-objects", dataset="/d", instance="a/b", out="/b"
    )
    assert shipped[4:6] == ["--model", "convonet-objects"] and "--checkpoint" not in shipped
    with pytest.raises(ValueError, match="exactly one"):
        jobs.core_reconstruct_command(
            "py", checkpoint="c", model="m", dataset="d", instance="a/b", out="o"
        )
    launcher = jobs.blender_script_launcher("/opt/blender", "/ext/datagen/blender/entry.py")
    assert launcher[0] == "/opt/blender" and launcher[-1] == "--" and "--background" in launcher
    env = jobs.child_env(["/ext", "/repo"], base={"PYTHONPATH": "/old"})
    assert env["PYTHONPATH"] == os.pathsep.join(["/ext", "/repo", "/old"])
    assert env["PYTHONUNBUFFERED"] == "1" and env[jobs.PROTOCOL_ENV] == "1"


def test_commands_parse_with_the_real_clis() -> None:
    """Contract: the command lines the add-on builds are accepted by datagen's and core's own
    argument parsers (nothing runs)."""
    import datagen.cli as datagen_cli

    cmd = jobs.datagen_render_command(
        ["py", "-m", "datagen"],
        out="/o",
        classes=["chair"],
        instances=2,
        views=3,
        resolution=32,
        seed=5,
        samples=4,
    )
    ns = datagen_cli.build_parser().parse_args(cmd[3:])
    assert (ns.command, ns.out_option, ns.classes, ns.instances, ns.views, ns.resolution, ns.seed, ns.samples) == (
        "render", Path("/o"), "chair", 2, 3, 32, 5, 4,
    )  # fmt: skip
    import core.cli as core_cli

    cmd = jobs.core_reconstruct_command(
        "py",
        checkpoint="c.pt",
        dataset="/d",
        instance="chair/000001",
        out="/b",
        method="onet",
        device="cpu",
    )
    ns = core_cli.build_parser(None).parse_args(cmd[3:])
    assert (ns.command, ns.checkpoint, ns.dataset, ns.instance, ns.out, ns.method, ns.device, ns.progress_lines) == (
        "reconstruct", "c.pt", "/d", ["chair/000001"], "/b", "onet", "cpu", True,
    )  # fmt: skip
    cmd = jobs.core_reconstruct_command(
        "py", checkpoint=None, model="convonet-objects", dataset="/d", instance="a/b", out="/b"
    )
    ns = core_cli.build_parser(None).parse_args(cmd[3:])
    assert (ns.model, ns.checkpoint, ns.dataset) == ("convonet-objects", None, "/d")
