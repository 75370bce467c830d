"""``python -m datagen render --ray``: shards as Ray tasks, one Blender worker each.

- a local Ray started for the run (``--ray``, 2 CPUs) renders the same dataset, every instance
  file's sha256, the manifest records and the splits, as the local path with the same seed;
- a two-node Ray cluster on this machine (``ray start --head`` and a second ``ray start
  --address``, each with its own temporary folder, one CPU each, on 127.0.0.1), with a kill -9 of
  a worker's Blender process mid-render: Ray retries the task and the dataset is again identical.

Every Ray process here (head, node, driver, tasks, Blenders) runs in a network namespace made for
the module (``ip netns add``) with nothing but loopback up: Ray registers its nodes under the
machine's first routable address when it finds one, whatever ``--node-ip-address`` says, so on
the host it would listen on and talk to that address; in the namespace 127.0.0.1 is the only one
there is, and the tests check that every node registered under it.

Tiny instances (32 px, 2 views, 4 spp, 2000 points), as tests/datagen/test_pipeline.py.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest

from datagen import ray_runner
from datagen.dataset import read_json
from datagen.planning import PlannedInstance

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import loopback_netns  # tests/loopback_netns.py
from test_pipeline import instance_files, manifest_records, splits  # the same dataset comparison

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
BIN = Path(sys.executable).parent


def _env(**extra: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("DATAGEN_RENDER_FN", "NS_PROGRESS_PROTOCOL", "RAY_ADDRESS")
    }
    env["PYTHONPATH"] = str(ROOT)
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def netns() -> list[str]:
    """The command prefix that runs a process in this module's own loopback-only network
    namespace (tests/loopback_netns.py); deleted after the module."""
    reason = loopback_netns.available()
    if reason:
        pytest.skip(f"{reason}: Ray's tests run in a loopback-only network namespace")
    with loopback_netns.loopback_namespace() as prefix:
        yield prefix


def datagen(
    *args: str,
    env: dict[str, str] | None = None,
    timeout: float = 150,
    prefix: list[str] | None = None,
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*(prefix or []), sys.executable, "-m", "datagen", *args],
        cwd=ROOT,
        env=env or _env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_same_dataset(a: Path, b: Path) -> None:
    files = instance_files(a)
    assert len(files) > 4 * 5
    assert instance_files(b) == files
    assert manifest_records(b) == manifest_records(a)
    assert splits(b) == splits(a)
    assert not [p for p in b.rglob(".tmp-*")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "ds"
    r = datagen("render", str(out), *JOB, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert sorted(read_json(out / "manifest.json")["instances"]) == IDS
    return out


def test_tasks_are_the_planning_shards() -> None:
    todo = [PlannedInstance("chair", i, i) for i in range(7)]
    tasks = ray_runner.plan_tasks(todo, slots=2, per_task=50)
    assert [[p.index for p in t] for t in tasks] == [[0, 2, 4, 6], [1, 3, 5]]
    tasks = ray_runner.plan_tasks(todo, slots=1, per_task=3)
    assert len(tasks) == 3 and sorted(p.index for t in tasks for p in t) == list(range(7))
    assert ray_runner.plan_tasks([], 4, 4) == []


def test_local_ray_run_equals_the_local_path(
    reference: Path, tmp_path: Path, netns: list[str]
) -> None:
    out = tmp_path / "ray"
    r = datagen(
        "render", str(out), *JOB, "--ray", "--workers", "2", "--progress-lines", prefix=netns
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert_same_dataset(reference, out)
    progress = [line for line in r.stderr.splitlines() if line.startswith("NS_PROGRESS ")]
    assert progress[0].startswith("NS_PROGRESS 0 4 ") and progress[-1].startswith(
        "NS_PROGRESS 4 4 "
    )
    run = read_json(out / "manifest.json")["runs"][-1]
    assert run["ray"]["tasks"] == 2 and run["ray"]["address"] == "local", run
    assert run["ray"]["crashes"] == 0 and run["ray"]["node_addresses"] == ["127.0.0.1"], run


def _ports(n: int) -> list[int]:
    """n distinct free TCP port numbers (the namespace is new, so any free one is free there)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _ray_start(args: list[str], env: dict[str, str], prefix: list[str]) -> subprocess.Popen:
    """``ray start --block`` in the namespace: the node lives as long as this process, and its
    own shutdown (on SIGTERM) stops exactly the processes it started."""
    names = (
        "--node-manager-port",
        "--object-manager-port",
        "--dashboard-agent-listen-port",
        "--dashboard-agent-grpc-port",
        "--runtime-env-agent-port",
        "--metrics-export-port",
    )
    ports = [
        a for name, port in zip(names, _ports(len(names)), strict=True) for a in (name, str(port))
    ]
    return subprocess.Popen(
        [
            *prefix,
            str(BIN / "ray"),
            "start",
            "--block",
            "--node-ip-address",
            "127.0.0.1",
            "--num-cpus",
            "1",
            "--disable-usage-stats",
            *ports,
            "--min-worker-port",
            "0",
            "--max-worker-port",
            "0",
            *args,
        ],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _marked_blenders(mark: str) -> list[int]:
    """pids of Blender worker processes started under this test's nodes (their environment
    carries ``mark``): only ours, never another job's."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            cmd = (proc / "cmdline").read_bytes()
            if (
                b"datagen.blender.worker" in cmd
                and mark.encode() in (proc / "environ").read_bytes()
            ):
                pids.append(int(proc.name))
    return pids


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _alive_nodes(address: str, env: dict[str, str], prefix: list[str]) -> int:
    """How many nodes `ray status` lists as active (0 while the head is not up yet)."""
    r = subprocess.run(
        [*prefix, str(BIN / "ray"), "status", "--address", address],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    if r.returncode != 0:
        return 0
    return r.stdout.split("Active:")[-1].split("Pending:")[0].count("node_")


def test_two_node_cluster_survives_a_killed_blender(
    reference: Path, tmp_path: Path, netns: list[str]
) -> None:
    mark = f"ns-ray-test-{uuid.uuid4().hex}"
    # A token of its own (Ray's token authentication), not the one in ~/.ray.
    env = _env(
        NS_TEST_RAY_MARK=mark,
        RAY_AUTH_MODE="token",
        RAY_AUTH_TOKEN=uuid.uuid4().hex + uuid.uuid4().hex,
    )
    env.pop("RAY_AUTH_TOKEN_PATH", None)
    (port,) = _ports(1)
    address = f"127.0.0.1:{port}"
    # Ray's temporary folders: short paths (its socket names must fit in 107 bytes).
    temps = [Path(tempfile.mkdtemp(prefix="nsray", dir="/tmp")) for _ in range(2)]
    head = _ray_start(
        [
            "--head",
            "--port",
            str(port),
            "--include-dashboard",
            "false",
            "--temp-dir",
            str(temps[0]),
        ],
        env,
        netns,
    )
    nodes = [head]
    try:
        deadline = time.monotonic() + 90
        while _alive_nodes(address, env, netns) < 1:  # the head is up once its GCS answers
            assert head.poll() is None, head.stderr.read()[-2000:]
            assert time.monotonic() < deadline, "the head node did not start"
            time.sleep(1)
        nodes.append(_ray_start(["--address", address, "--temp-dir", str(temps[1])], env, netns))
        while _alive_nodes(address, env, netns) < 2:
            assert all(n.poll() is None for n in nodes), nodes[-1].stderr.read()[-2000:]
            assert time.monotonic() < deadline + 60, "the second node did not join"
            time.sleep(1)
        out = tmp_path / "cluster"
        proc = subprocess.Popen(
            [
                *netns,
                sys.executable,
                "-m",
                "datagen",
                "render",
                str(out),
                *JOB,
                "--ray",
                address,
                "--no-progress",
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        killed = None
        deadline = time.monotonic() + 120
        while killed is None and proc.poll() is None and time.monotonic() < deadline:
            # Mid-render: an instance directory is being assembled (.tmp-*) and a Blender is up.
            if out.exists() and any(out.glob("*/.tmp-*")):
                pids = _marked_blenders(mark)
                if pids:
                    os.kill(pids[0], signal.SIGKILL)
                    killed = pids[0]
            time.sleep(0.05)
        _stdout, stderr = proc.communicate(timeout=150)
        assert killed is not None, "no Blender worker was seen rendering: " + stderr[-2000:]
        assert proc.returncode == 0, stderr[-3000:]
        assert_same_dataset(reference, out)
        run = read_json(out / "manifest.json")["runs"][-1]
        assert run["ray"]["nodes"] == 2 and run["ray"]["tasks"] == 2, run
        assert run["ray"]["node_addresses"] == ["127.0.0.1"], run
        # The kill landed on a worker that was rendering (a retry), or between two instances
        # (the pool replaced it): either way nothing was lost or duplicated.
        assert run["ray"]["crashes"] <= 1, run
        if run["ray"]["crashes"]:
            assert "Ray retries its task" in stderr
        print(json.dumps(run["ray"]))
    finally:
        for node in reversed(nodes):
            _stop(node)
        for t in temps:
            shutil.rmtree(t, ignore_errors=True)
