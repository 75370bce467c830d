"""The render coordinator: seeds, shards, resume after kill -9 / Ctrl-C, refusals, failures.

End-to-end cases drive ``python -m datagen render`` in a subprocess with the real renderer at tiny
sizes (32 px, 2 views, 4 spp, 2000 points) and compare datasets file by file (sha256).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from datagen import coordinator, errors, manifest, planning
from datagen.dataset import Dataset, read_json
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
JOB = ["--classes", "chair,mug", "--instances", "2", "--seed", "3", *TINY]
IDS = ["chair/000000", "chair/000001", "mug/000000", "mug/000001"]


def _env(**extra: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("DATAGEN_RENDER_FN", "NS_PROGRESS_PROTOCOL")
    }
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


def datagen(
    *args: str, env: dict[str, str] | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "datagen", *args],
        cwd=ROOT,
        env=env or _env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def start(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "datagen", *args],
        cwd=ROOT,
        env=env or _env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def instance_files(root: Path) -> dict[str, str]:
    """sha256 of every file inside instance directories (not manifest, splits or locks)."""
    out = {}
    for cls in sorted(
        p for p in root.iterdir() if p.is_dir() and p.name not in ("splits", "preview")
    ):
        for f in sorted(cls.rglob("*")):
            if f.is_file():
                out[f.relative_to(root).as_posix()] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def manifest_records(root: Path) -> dict[str, tuple]:
    """What must not depend on how a dataset was produced: seed, status, views, file hashes."""
    doc = read_json(root / "manifest.json")
    return {
        k: (r["seed"], r["status"], r.get("views"), r.get("sha256"))
        for k, r in doc["instances"].items()
    }


def splits(root: Path) -> dict[str, list[str]]:
    return {s: (root / "splits" / f"{s}.lst").read_text().split() for s in ("train", "val", "test")}


def wait_for_complete(root: Path, proc: subprocess.Popen, n: int = 1, timeout: float = 90) -> None:
    """Wait until the manifest records ``n`` complete instances while the run is still going."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, (
            "the run ended before it could be interrupted: " + proc.stderr.read()
        )
        try:
            doc = json.loads((root / "manifest.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            doc = {"instances": {}}
        if sum(r["status"] == "complete" for r in doc["instances"].values()) >= n:
            return
        time.sleep(0.05)
    raise AssertionError("no instance completed in time")


def assert_consistent(root: Path) -> None:
    """No half-written instance: every directory is complete and recorded, no leftovers."""
    ds = Dataset(root)
    doc = ds.manifest
    dirs = sorted(
        f"{c.name}/{i.name}"
        for c in root.iterdir()
        if c.is_dir() and c.name not in ("splits", "preview")
        for i in c.iterdir()
    )
    assert not [d for d in dirs if "/.tmp-" in d], dirs
    assert dirs == ds.instance_ids() == sorted(doc["instances"])
    for iid in dirs:
        rec = doc["instances"][iid]
        files = {
            f.relative_to(root / iid).as_posix(): hashlib.sha256(f.read_bytes()).hexdigest()
            for f in (root / iid).rglob("*")
            if f.is_file()
        }
        assert rec["sha256"] == files, iid
    listed = [i for s in splits(root).values() for i in s]
    assert sorted(listed) == dirs


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One uninterrupted, unsharded run of the job: what every other way must reproduce."""
    out = tmp_path_factory.mktemp("reference") / "ds"
    r = datagen("render", str(out), *JOB, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert_consistent(out)
    assert sorted(read_json(out / "manifest.json")["instances"]) == IDS
    return out


# ----------------------------------------------------------------------------------------------
# Module structure: no import cycle, the worker apart from the coordinator, datagen.pipeline kept

DATAGEN = ROOT / "datagen"
PIPELINE_MODULES = [
    "datagen.progress",
    "datagen.errors",
    "datagen.planning",
    "datagen.manifest",
    "datagen.scratch",
    "datagen.worker_protocol",
    "datagen.workers",
    "datagen.coordinator",
    "datagen.pipeline",
    "datagen.blender.worker",
    "datagen.cli",
]


def _modules() -> dict[str, Path]:
    out = {}
    for path in DATAGEN.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, known: set[str], *, import_time: bool) -> set[str]:
    """The datagen modules that module ``name`` imports: only those imported when it is imported
    (``import_time``: module and class bodies, not functions or ``if TYPE_CHECKING:``), or all."""
    import ast

    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: set[str] = set()

    def visit(nodes: list) -> None:
        for node in nodes:
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                found.add(target)
                found.update(
                    f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in known
                )
                # (importing a module imports its packages first: an edge to one is no cycle)
            elif (
                isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                and import_time
            ):
                continue
            elif (
                isinstance(node, ast.If)
                and import_time
                and "TYPE_CHECKING" in ast.unparse(node.test)
            ):
                visit(node.orelse)
                continue
            if not isinstance(node, ast.ImportFrom):
                visit(list(ast.iter_child_nodes(node)))

    visit(ast.parse(path.read_text()).body)
    return {m for m in found if m in known and m != name and not name.startswith(m + ".")}


def test_datagen_has_no_import_cycle() -> None:
    mods = _modules()
    graph = {m: _imports(m, p, set(mods), import_time=True) for m, p in mods.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*stack[stack.index(n) :], n]))
            if n not in state:
                dfs(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            dfs(m)
    # The worker runs in Blender and shares only the message schema and the record hashes with
    # the coordinator; it never imports the coordinator's side, not even inside a function.
    worker = _imports(
        "datagen.blender.worker", mods["datagen.blender.worker"], set(mods), import_time=False
    )
    assert not worker & {"datagen.pipeline", "datagen.coordinator", "datagen.workers"}, worker
    assert {"datagen.worker_protocol", "datagen.manifest"} <= worker


@pytest.mark.parametrize("module", PIPELINE_MODULES)
def test_each_module_imports_first_without_bpy(module: str) -> None:
    code = f"import json, sys; import {module}; print(json.dumps(sorted(sys.modules)))"
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    loaded = set(json.loads(r.stdout))
    assert "bpy" not in loaded and "torch" not in loaded and "core" not in loaded
    if module == "datagen.blender.worker":
        assert not loaded & {"datagen.pipeline", "datagen.coordinator", "datagen.workers"}


def test_manifest_and_its_locks_need_no_numpy(tmp_path: Path) -> None:
    code = textwrap.dedent(f"""
        import sys
        from pathlib import Path
        sys.modules["numpy"] = None  # any import of numpy now fails
        from datagen import manifest
        lock = manifest.FileLock(Path({str(tmp_path)!r}) / manifest.RUN_LOCK)
        assert lock.acquire(shared=True, blocking=False)
        lock.release()
        print(manifest.shard_lock_name(1, 2))
    """)
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [".datagen-shard-1-of-2.lock"]


def test_datagen_pipeline_still_has_its_names() -> None:
    from datagen import pipeline, progress, scratch, worker_protocol, workers

    homes = (coordinator, errors, manifest, planning, scratch, progress, worker_protocol, workers)
    for name in pipeline.__all__:
        value = getattr(pipeline, name)
        if name not in ("DatasetError", "PROGRESS_PROTOCOL_ENV"):
            assert any(getattr(h, name, None) is value for h in homes), name
    assert pipeline.PROGRESS_PROTOCOL_ENV == progress.PROTOCOL_ENV == "NS_PROGRESS_PROTOCOL"
    # What the one-module pipeline exported, and what datagen/blender/render.py imports from it.
    assert {
        "ROOM_CLASS",
        "DatasetError",
        "ManifestStore",
        "PipelineError",
        "PlannedInstance",
        "RunOptions",
        "RunSummary",
        "instance_id",
        "instance_seed",
        "parse_shard",
        "plan",
        "record_from_directory",
        "render_dataset",
        "settings_differences",
        "shard",
        "worker_command",
        "RENDER_SCRATCH_PREFIX",
        "make_owned_dir",
        "scratch_base",
        "sweep_dead_owned_dirs",
    } <= set(pipeline.__all__)


# ----------------------------------------------------------------------------------------------
# Seeds and shards (no rendering)


def test_instance_seeds_are_pinned_and_independent_of_the_rest_of_the_job() -> None:
    # Pinned values: changing instance_seed silently would change every dataset ever rendered.
    assert planning.instance_seed(0, "chair", 0) == 46978475
    assert planning.instance_seed(0, "chair", 1) == 1231700899
    assert planning.instance_seed(0, "mug", 1) == 1223956556
    assert planning.instance_seed(0, "room", 0) == 1936615676

    small = {
        p.id: p.seed for p in planning.plan(JobSpec(classes=["mug", "chair"], instances=2, seed=5))
    }
    big = {
        p.id: p.seed
        for p in planning.plan(
            JobSpec(classes=["chair", "lamp", "mug"], instances=5, rooms=2, seed=5)
        )
    }
    assert set(small) < set(big)
    assert all(
        big[k] == v for k, v in small.items()
    )  # adding classes/instances/rooms changes nothing
    assert len(set(big.values())) == len(big)  # distinct instances, distinct seeds
    assert all(0 <= s < 2**31 for s in big.values())
    other = {
        p.id: p.seed for p in planning.plan(JobSpec(classes=["chair", "mug"], instances=2, seed=6))
    }
    assert all(other[k] != v for k, v in small.items())  # the root seed matters
    ids = [p.id for p in planning.plan(JobSpec(classes=["mug", "chair"], instances=2, rooms=1))]
    assert ids == ["chair/000000", "chair/000001", "mug/000000", "mug/000001", "room/000000"]


@pytest.mark.parametrize("n_instances", [1, 7, 24])
def test_shards_partition_the_plan(n_instances: int) -> None:
    everything = planning.plan(
        JobSpec(classes=["chair", "mug", "car"], instances=n_instances, rooms=2)
    )
    ids = [p.id for p in everything]
    for n in (1, 2, 3, 5):
        parts = [[p.id for p in planning.shard(everything, i, n)] for i in range(1, n + 1)]
        flat = [i for part in parts for i in part]
        assert sorted(flat) == sorted(ids) and len(flat) == len(set(flat))  # union = all, disjoint
        sizes = [len(p) for p in parts]
        assert max(sizes) - min(sizes) <= 1
        # The partition depends on the job, not on the order the plan was given in.
        shuffled = [everything[k] for k in np.random.default_rng(n).permutation(len(everything))]
        assert [[p.id for p in planning.shard(shuffled, i, n)] for i in range(1, n + 1)] == parts


@pytest.mark.parametrize("text", ["0/2", "3/2", "1/0", "a/b", "1", "1/2/3", ""])
def test_parse_shard_rejects(text: str) -> None:
    with pytest.raises(ValueError, match=r"i/N|1 <= i <= N"):
        planning.parse_shard(text)
    assert planning.parse_shard("2/3") == (2, 3)


# ----------------------------------------------------------------------------------------------
# In-process bookkeeping with a stand-in renderer (fast; the real renderer is exercised below)


def _fake_render_job(fail: set[str]):
    def run_job(job: dict, progress=None) -> dict:
        if job["id"] in fail:
            return {
                "type": "error",
                "id": job["id"],
                "error": "ShapeBuildError: no solid",
                "traceback": "tb",
            }
        out = Path(job["out"])
        out.mkdir(parents=True)
        (out / "cameras.json").write_text(json.dumps({"format_version": 1, "views": []}))
        return {
            "type": "result",
            "id": job["id"],
            "record": {"seed": job["seed"], "status": "complete", "views": 3, "sha256": {}},
        }

    return run_job


def test_failed_instances_are_recorded_and_retried(tmp_path: Path) -> None:
    job = JobSpec(classes=["chair", "mug"], instances=2, seed=1, settings=RenderSettings(views=3))
    opts = coordinator.RunOptions(in_process=True, progress="none")
    s = coordinator.render_dataset(
        tmp_path / "ds", job, opts, run_job=_fake_render_job({"mug/000001"})
    )
    assert s.rendered == 3 and list(s.failed) == ["mug/000001"] and s.views == 9
    doc = read_json(tmp_path / "ds" / "manifest.json")
    assert doc["instances"]["mug/000001"]["status"] == "failed"
    assert "ShapeBuildError" in doc["instances"]["mug/000001"]["error"]
    assert "mug/000001" not in [i for lst in splits(tmp_path / "ds").values() for i in lst]
    s = coordinator.render_dataset(tmp_path / "ds", job, opts, run_job=_fake_render_job(set()))
    assert (s.skipped, s.rendered, s.failed) == (3, 1, {})
    assert (
        read_json(tmp_path / "ds" / "manifest.json")["instances"]["mug/000001"]["status"]
        == "complete"
    )


def test_progress_protocol_for_the_blender_addon(tmp_path: Path, monkeypatch) -> None:
    # The add-on's job runner sets NS_PROGRESS_PROTOCOL and parses "NS_PROGRESS done total msg".
    import io
    import re

    monkeypatch.setenv("NS_PROGRESS_PROTOCOL", "1")
    stream = io.StringIO()
    job = JobSpec(classes=["chair"], instances=2, settings=RenderSettings(views=3))
    coordinator.render_dataset(
        tmp_path / "ds",
        job,
        coordinator.RunOptions(in_process=True, stream=stream),
        run_job=_fake_render_job(set()),
    )
    lines = stream.getvalue().splitlines()
    assert lines[0] == "NS_PROGRESS 0 2 render"
    assert re.fullmatch(r"NS_PROGRESS 1 2 chair/000000 complete, [\d.]+ views/s", lines[1])
    assert lines[2].startswith("NS_PROGRESS 2 2 chair/000001 complete")


def test_refuses_a_folder_that_is_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    job = JobSpec(classes=["chair"], instances=1)
    with pytest.raises(errors.PipelineError, match="not a datagen dataset"):
        coordinator.render_dataset(
            tmp_path,
            job,
            coordinator.RunOptions(in_process=True, progress="none"),
            run_job=_fake_render_job(set()),
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_worker_crash_fails_that_instance_and_the_run_goes_on(tmp_path: Path) -> None:
    # A worker that dies mid-instance (a segfault, the OOM killer) is replaced; the instance is
    # marked failed and no half-written directory remains.
    stub = tmp_path / "crashy.py"
    stub.write_text(
        "import os, json\n"
        "def render(class_name, seed, settings, out_dir, progress=None):\n"
        "    (out_dir / 'params.json').write_text('{}')\n"
        "    if class_name == 'mug':\n"
        "        os._exit(3)\n"
        "    (out_dir / 'cameras.json').write_text(json.dumps({'format_version': 1, 'views': []}))\n"
        "    return {'seed': seed, 'status': 'complete', 'views': 0, 'sha256': {}}\n"
    )
    env = _env(
        DATAGEN_RENDER_FN="crashy:render",
        PYTHONPATH=f"{ROOT}{os.pathsep}{tmp_path}",
        NS_PROGRESS_PROTOCOL="1",
    )  # as the add-on runs it: the error also as NS_ERROR
    r = datagen(
        "render",
        str(tmp_path / "ds"),
        "--classes",
        "chair,mug",
        "--instances",
        "2",
        "--no-progress",
        env=env,
    )
    assert r.returncode == 1, r.stderr
    assert "2 instance(s) failed" in r.stderr and "Traceback" not in r.stderr
    assert r.stderr.splitlines()[-1].startswith(
        "NS_ERROR 2 instance(s) failed (first: mug/000000: "
    )
    doc = read_json(tmp_path / "ds" / "manifest.json")
    assert {k: v["status"] for k, v in doc["instances"].items()} == {
        "chair/000000": "complete",
        "chair/000001": "complete",
        "mug/000000": "failed",
        "mug/000001": "failed",
    }
    assert "exited with code 3" in doc["instances"]["mug/000000"]["error"]
    assert not (tmp_path / "ds" / "mug").exists() or not any((tmp_path / "ds" / "mug").iterdir())


def test_concurrent_runs_on_one_folder_are_refused(tmp_path: Path) -> None:
    import fcntl

    out = tmp_path / "ds"
    job = JobSpec(classes=["chair"], instances=2)
    opts = coordinator.RunOptions(in_process=True, progress="none")
    coordinator.render_dataset(out, job, opts, run_job=_fake_render_job(set()))
    with open(out / manifest.RUN_LOCK, "a") as held:  # an unsharded run in progress
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(errors.PipelineError, match="another datagen render"):
            coordinator.render_dataset(
                out, job, coordinator.RunOptions(in_process=True, progress="none", shard=(1, 2))
            )
    with open(out / manifest.RUN_LOCK, "a") as held:  # a shard in progress
        fcntl.flock(held, fcntl.LOCK_SH)
        with pytest.raises(errors.PipelineError, match="another datagen render"):
            coordinator.render_dataset(out, job, opts)
        # ... but another shard may run beside it
        s = coordinator.render_dataset(
            out, job, coordinator.RunOptions(in_process=True, progress="none", shard=(2, 2))
        )
        assert s.planned == 1 and s.skipped == 1


def test_a_worker_that_cannot_start_leaves_nothing(tmp_path: Path) -> None:
    bad = tmp_path / "python-without-bpy"
    bad.write_text("#!/bin/sh\necho 'no bpy here' >&2\nexit 3\n")
    bad.chmod(0o755)
    r = datagen(
        "render",
        str(tmp_path / "ds"),
        "--classes",
        "mug",
        "--instances",
        "1",
        "--worker-python",
        str(bad),
        "--no-progress",
    )
    assert r.returncode == 1
    assert (
        "worker failed to start" in r.stderr
        and "exit code 3" in r.stderr
        and "no bpy here" in r.stderr
    )
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "ds").exists()


# ----------------------------------------------------------------------------------------------
# End to end with the real renderer


def test_two_shards_in_one_folder_equal_one_run(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    # Concurrently, as on a cluster with a shared folder: the manifest lock merges their records.
    # Shard 1 replaces its worker after every instance, shard 2 runs two workers in parallel:
    # neither may change a byte.
    procs = [
        start("render", str(out), *JOB, "--shard", "1/2", "--restart-every", "1", "--no-progress"),
        start("render", str(out), *JOB, "--shard", "2/2", "--workers", "2", "--no-progress"),
    ]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert instance_files(out) == instance_files(reference)
    assert manifest_records(out) == manifest_records(reference)
    assert splits(out) == splits(reference)
    assert_consistent(out)
    doc = read_json(out / "manifest.json")
    assert doc["classes"] == read_json(reference / "manifest.json")["classes"] == ["chair", "mug"]
    runs = {tuple(r["shard"]): r for r in doc["runs"]}
    assert sorted(runs) == [(1, 2), (2, 2)]
    assert runs[1, 2]["worker_starts"] == 2 and runs[1, 2]["rendered"] == 2  # restarted once
    assert runs[2, 2]["worker_starts"] == 2 and runs[2, 2]["workers"] == 2


def _children(pid: int) -> set[int]:
    kids: set[int] = set()
    for f in Path(f"/proc/{pid}/task").glob("*/children"):
        with contextlib.suppress(OSError):
            kids.update(int(x) for x in f.read_text().split())
    return kids


def test_kill_9_then_rerun_completes_identically(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    tmp = tmp_path / "tmp"  # the runs' TMPDIR: where worker TMPDIRs (and Blender's folders) go
    tmp.mkdir()
    env = _env(TMPDIR=str(tmp))
    proc = start("render", str(out), *JOB, "--no-progress", env=env)
    wait_for_complete(out, proc, 1)
    workers = _children(proc.pid)
    proc.kill()  # SIGKILL: no cleanup at all in the coordinator
    proc.wait(timeout=30)
    time.sleep(0.3)  # the worker dies with its parent (PR_SET_PDEATHSIG)
    # What the killed run left outside the dataset: its worker's TMPDIR with Blender's session
    # folder, and (in /dev/shm) the worker's render scratch folder.
    assert list(tmp.glob(f"{WORKER_TMP_PREFIX}{proc.pid}-*/blender_*"))
    scratch = [p for w in workers for p in scratch_base().glob(f"{RENDER_SCRATCH_PREFIX}{w}-*")]
    if list(Path("/proc/self/task").glob("*/children")):  # Linux: the worker's pid was seen
        assert len(workers) == 1 and len(scratch) == 1, (workers, scratch)
    done = [d for d in IDS if (out / d).is_dir()]
    assert done and len(done) < len(IDS)
    ref = instance_files(reference)
    # What the killed run left is either complete and right, or a .tmp-* sibling to be removed.
    for path, digest in instance_files(out).items():
        assert "/.tmp-" in path or ref[path] == digest, path
    r = datagen("render", str(out), *JOB, "--no-progress", env=env)
    assert r.returncode == 0, r.stderr
    assert f"{len(IDS)}/{len(IDS)} instances complete" in r.stdout
    # The rerun swept the killed run's leftovers, and left none of its own.
    assert not list(tmp.iterdir()), sorted(p.name for p in tmp.rglob("*"))
    assert not [p for p in scratch if p.exists()]
    assert instance_files(out) == ref
    assert manifest_records(out) == manifest_records(reference)  # each instance once, same hashes
    assert splits(out) == splits(reference)
    assert_consistent(out)


def test_ctrl_c_exits_130_and_leaves_a_consistent_dataset(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    proc = start("render", str(out), *JOB, "--no-progress")
    wait_for_complete(out, proc, 1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert_consistent(out)
    ref = instance_files(reference)
    assert all(ref[p] == d for p, d in instance_files(out).items())
    assert read_json(out / "manifest.json")["runs"][-1]["interrupted"] is True


def test_record_lost_between_rename_and_manifest_is_rebuilt(
    reference: Path, tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    shutil.copytree(reference, out)
    doc = read_json(out / "manifest.json")
    lost = doc["instances"].pop("mug/000001")
    (out / "manifest.json").write_text(json.dumps(doc))
    (out / "chair" / ".tmp-000001-leftover").mkdir()  # and a killed worker's temporary
    r = datagen("render", str(out), *JOB, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "0 rendered now" in r.stdout
    rebuilt = read_json(out / "manifest.json")["instances"]["mug/000001"]
    assert rebuilt["recovered"] is True
    assert (rebuilt["seed"], rebuilt["sha256"], rebuilt["views"]) == (
        lost["seed"],
        lost["sha256"],
        lost["views"],
    )
    assert not (out / "chair" / ".tmp-000001-leftover").exists()
    assert_consistent(out)


def test_different_settings_or_seed_are_refused_and_nothing_changes(
    reference: Path, tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    shutil.copytree(reference, out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = datagen("render", str(out), *JOB, "--views", "3")
    assert r.returncode == 1
    assert "manifest.json" in r.stderr and "views: 2 in the dataset, 3 requested" in r.stderr
    assert "Traceback" not in r.stderr
    r = datagen("render", str(out), *[a if a != "3" else "4" for a in JOB])  # --seed 4
    assert r.returncode == 1 and "--seed 3" in r.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
