"""``python -m datagen render|export|preview`` and the Blender entry script.

A tiny dataset (32 px, 2 views, 4 spp, 2000 points) is rendered once through the CLI with the
real renderer, read back with the dataset reader, exported and previewed through the CLI; the
entry script is driven with the argv Blender would give it.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from datagen import cli
from datagen.dataset import Dataset, read_json
from datagen.settings import RenderSettings

ROOT = Path(__file__).resolve().parents[2]
ENTRY = ROOT / "datagen" / "blender" / "entry.py"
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
JOB = ["--classes", "chair,mug", "--instances", "1", "--rooms", "1", "--seed", "11", *TINY]


def _env() -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("DATAGEN_RENDER_FN", "NS_PROGRESS_PROTOCOL")
    }
    env["PYTHONPATH"] = str(ROOT)
    return env


def run(*cmd: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        list(cmd), cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout, **kw
    )


def bpy_version() -> str:
    r = run(sys.executable, "-c", "import bpy; print(bpy.app.version_string)")
    return r.stdout.strip()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "ds"
    r = run(sys.executable, "-m", "datagen", "render", str(out), *JOB)
    assert r.returncode == 0, r.stderr
    assert "3/3 instances complete" in r.stdout and "views/s" in r.stdout
    return out


# ----------------------------------------------------------------------------------------------
# Rendering through the CLI


def test_render_writes_a_dataset_the_reader_accepts(dataset: Path) -> None:
    ds = Dataset(dataset)
    assert ds.instance_ids() == ["chair/000000", "mug/000000", "room/000000"]
    assert ds.seed == 11
    expected = RenderSettings(views=2, resolution=32, samples=4, n_points=2000, n_surface=2000)
    assert ds.settings == json.loads(json.dumps(expected.to_dict()))
    assert ds.manifest["blender_version"] == bpy_version()
    assert ds.manifest["classes"] == ["chair", "mug", "room"]
    assert sorted(ds.split("train") + ds.split("val") + ds.split("test")) == ds.instance_ids()
    for inst in ds.instances():
        rec = inst.record
        assert rec["status"] == "complete" and rec["views"] == 2
        for rel, digest in rec["sha256"].items():
            assert hashlib.sha256((inst.root / rel).read_bytes()).hexdigest() == digest, rel
        assert len(inst.views()) == 2
        assert inst.load_rgba(1).shape == (32, 32, 4)
        assert inst.load_depth(0).shape == (32, 32)
        assert inst.load_normal(0).shape == (32, 32, 3)
        assert len(inst.load_points().points) == 2000
        assert len(inst.load_pointcloud().points) == 2000
        assert inst.params()  # non-empty parameter vector
    run_entry = ds.manifest["runs"][-1]
    assert run_entry["rendered"] == 3 and run_entry["views"] == 6 and not run_entry["in_process"]
    assert run_entry["device"] == "cpu" and run_entry["render_devices"] == ["CPU"]


def test_rerun_of_a_complete_dataset_renders_nothing(dataset: Path) -> None:
    before = (dataset / "chair" / "000000" / "cameras.json").stat().st_mtime_ns
    r = run(sys.executable, "-m", "datagen", "render", "--out", str(dataset), *JOB, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "0 rendered now, 3 already there" in r.stdout
    assert (dataset / "chair" / "000000" / "cameras.json").stat().st_mtime_ns == before


def test_dry_run_lists_ids_and_seeds_and_writes_nothing(tmp_path: Path, capsys) -> None:
    out = tmp_path / "ds"
    assert (
        cli.main(
            [
                "render",
                str(out),
                "--classes",
                "mug,chair",
                "--instances",
                "2",
                "--rooms",
                "1",
                "--shard",
                "2/2",
                "--dry-run",
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.split()
    assert lines[0::2] == ["chair/000001", "mug/000001"]  # every 2nd of the sorted plan
    assert all(s.isdigit() for s in lines[1::2])
    assert not out.exists()


def test_export_and_preview_through_the_cli(dataset: Path, tmp_path: Path) -> None:
    r = run(
        sys.executable,
        "-m",
        "datagen",
        "export",
        str(dataset),
        "--format",
        "nerf",
        str(tmp_path / "nerf"),
        "-o",
        "depth=false",
    )
    assert r.returncode == 0, r.stderr
    assert list((tmp_path / "nerf").rglob("transforms_train.json"))
    r = run(
        sys.executable,
        "-m",
        "datagen",
        "export",
        str(dataset),
        "--format",
        "nerf",
        str(tmp_path / "x"),
        "-o",
        "colour=1",
    )
    assert r.returncode == 2 and "--option" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    r = run(sys.executable, "-m", "datagen", "preview", str(dataset), "--out", str(tmp_path / "pv"))
    assert r.returncode == 0, r.stderr
    pngs = [Path(p) for p in r.stdout.split()]
    assert pngs and all(p.suffix == ".png" and p.is_file() for p in pngs)


# ----------------------------------------------------------------------------------------------
# Bad input: exit status, one clear line, no traceback, nothing written


@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["render", "{out}", "--classes", "chair,teapot"], 2, "--classes: unknown class 'teapot'"),
        (["render", "{out}", "--views", "0"], 2, "--views: must be at least 1"),
        (["render", "{out}", "--resolution", "big"], 2, "--resolution: expected an integer"),
        (["render", "{out}", "--shard", "3/2"], 2, "--shard: expected 1 <= i <= N"),
        (
            ["render", "{out}", "--distance", "2", "1"],
            2,
            "--distance: MIN 2.0 is larger than MAX 1.0",
        ),
        (["render", "{out}", "--near-surface", "1.5"], 2, "--near-surface: must be in [0.0, 1.0]"),
        (["render", "{out}", "--sampler", "cube"], 2, "--sampler: invalid choice"),
        (["render", "{out}", "--instances", "0"], 2, "nothing to render"),
        (["render"], 2, "as OUT or as --out OUT"),
        (["render", "{out}", "--out", "{out}"], 2, "as OUT or as --out OUT"),
        (["explode"], 2, "invalid choice: 'explode'"),
        (["export", "{out}", "x"], 2, "--format"),
        (["export", "{out}", "--format", "nerf", "{out}-x"], 1, "dataset directory does not exist"),
        (
            ["export", "{out}", "--format", "nerf", "{out}-x", "-o", "depth"],
            2,
            "expected KEY=VALUE",
        ),
        (["preview", "{out}"], 1, "dataset directory does not exist"),
    ],
)
def test_bad_input_is_one_clear_line(
    tmp_path: Path, capsys, args: list[str], code: int, needle: str
) -> None:
    out = tmp_path / "ds"
    argv = [a.replace("{out}", str(out)) for a in args]
    assert cli.main(argv) == code
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert [line for line in err.splitlines() if "error:" in line] == [err.splitlines()[0]]
    assert not out.exists() and not Path(f"{out}-x").exists()


def test_malformed_dataset_is_named(tmp_path: Path, capsys) -> None:
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "manifest.json").write_text("{not json")
    assert cli.main(["render", str(tmp_path / "ds"), "--classes", "chair"]) == 1
    err = capsys.readouterr().err
    assert f"{tmp_path / 'ds' / 'manifest.json'}: not valid JSON" in err and "Traceback" not in err
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == ["manifest.json"]


def test_errors_end_with_an_ns_error_line_when_the_protocol_is_on(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    """The Blender add-on sets NS_PROGRESS_PROTOCOL (or passes --progress-lines) and shows the
    message of the NS_ERROR line when the job fails."""
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("not a dataset")
    cases = [
        (
            ["render", str(folder), "--classes", "chair"],
            1,
            f"{folder}: not empty and not a datagen dataset",
        ),
        (
            ["render", str(tmp_path / "new"), "--views", "0"],
            2,
            "argument --views: must be at least 1, got 0",
        ),
        (
            ["render", str(tmp_path / "new"), "--classes", "teapot"],
            2,
            "argument --classes: unknown class 'teapot'",
        ),
        (["explode"], 2, "invalid choice: 'explode'"),
        (["preview", str(tmp_path / "none")], 1, "dataset directory does not exist"),
        (
            [
                "export",
                str(tmp_path / "none"),
                "--format",
                "nerf",
                str(tmp_path / "x"),
                "-o",
                "depth",
            ],
            2,
            "argument --option: expected KEY=VALUE",
        ),
    ]
    monkeypatch.setenv("NS_PROGRESS_PROTOCOL", "1")
    for argv, code, needle in cases:
        assert cli.main(argv) == code, argv
        err = capsys.readouterr().err.splitlines()
        assert err[-1].startswith("NS_ERROR ") and needle in err[-1], (argv, err)
        human = [line for line in err if "error: " in line]
        assert len(human) == 1 and human[0].split("error: ", 1)[1] == err[-1][len("NS_ERROR ") :], (
            err
        )
    monkeypatch.delenv("NS_PROGRESS_PROTOCOL")
    for argv, code, _ in cases:  # off: the one human line only
        assert cli.main(argv) == code
        assert "NS_ERROR" not in capsys.readouterr().err
    # --progress-lines turns it on without the environment variable (also for usage errors).
    assert cli.main(["render", str(folder), "--classes", "chair", "--progress-lines"]) == 1
    assert capsys.readouterr().err.splitlines()[-1].startswith(f"NS_ERROR {folder}: not empty")
    assert cli.main(["render", str(folder), "--views", "0", "--progress-lines"]) == 2
    assert capsys.readouterr().err.splitlines()[-1].startswith("NS_ERROR argument --views")
    assert (
        sorted(p.name for p in folder.iterdir()) == ["notes.txt"]
        and not (tmp_path / "new").exists()
    )


def test_progress_lines_option_asks_for_protocol_progress(tmp_path: Path, monkeypatch) -> None:
    from datagen.coordinator import RunSummary

    seen = []

    def fake_render(out, job, options):
        seen.append(options.progress)
        return RunSummary(out=Path(out))

    monkeypatch.setattr(cli, "render_dataset", fake_render)
    monkeypatch.delenv("NS_PROGRESS_PROTOCOL", raising=False)
    for extra in (["--progress-lines"], [], ["--no-progress"]):
        assert cli.main(["render", str(tmp_path / "ds"), *extra]) == 0
    assert seen == ["protocol", "auto", "none"]


def test_bad_arguments_in_a_real_process(tmp_path: Path) -> None:
    r = run(sys.executable, "-m", "datagen", "render", str(tmp_path / "ds"), "--views", "-3")
    assert r.returncode == 2
    assert (
        r.stderr.splitlines()[0]
        == "python -m datagen render: error: argument --views: must be at least 1, got -3"
    )
    assert "Traceback" not in r.stderr and not (tmp_path / "ds").exists()


def test_device_gpu_renders_on_a_gpu_or_stops_before_any_output(tmp_path: Path) -> None:
    """``--device gpu``: on a machine with a GPU the instance renders there (params.json names
    the backend); without one the run stops at the workers' start with the reason, exit 1, and
    leaves no dataset folder."""
    out = tmp_path / "ds"
    r = run(sys.executable, "-m", "datagen", "render", str(out), "--classes", "mug",
            "--instances", "1", *TINY, "--device", "gpu", "--no-progress")  # fmt: skip
    if r.returncode == 0:
        params = read_json(out / "mug" / "000000" / "params.json")
        assert params["render"]["device"] in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")
        run_entry = read_json(out / "manifest.json")["runs"][-1]
        assert run_entry["device"] == "gpu"
        assert run_entry["render_devices"] == [params["render"]["device"]]
    else:
        assert r.returncode == 1, r.stderr
        assert "--device gpu: Cycles finds no GPU here" in r.stderr
        assert "Traceback" not in r.stderr and not out.exists()


@pytest.mark.parametrize("command", [[], ["render"], ["export"], ["preview"]])
def test_help(capsys, command: list[str]) -> None:
    assert cli.main([*command, "--help"]) == 0
    text = capsys.readouterr().out
    assert "usage:" in text
    if command == ["render"]:
        for flag in (
            "--classes",
            "--instances",
            "--rooms",
            "--views",
            "--resolution",
            "--samples",
            "--denoise",
            "--sampler",
            "--distance",
            "--elevation",
            "--jitter",
            "--background",
            "--texture",
            "--points",
            "--surface-points",
            "--near-surface",
            "--seed",
            "--workers",
            "--shard",
            "--restart-every",
            "--no-progress",
            "--progress-lines",
        ):
            assert flag in text, flag


# ----------------------------------------------------------------------------------------------
# The Blender entry script (argv as Blender passes it: its own options, then "--", then ours)


def _blender_argv(*ours: str) -> list[str]:
    # With the bpy module, "python entry.py <blender args> -- <ours>" gives the script the same
    # sys.argv tail that "blender --background ... --python entry.py -- <ours>" does.
    return [
        sys.executable,
        str(ENTRY),
        "--background",
        "--python-exit-code",
        "1",
        "--python",
        str(ENTRY),
        "--",
        *ours,
    ]


def test_entry_script_renders_in_process(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    r = run(
        *_blender_argv(
            "render",
            str(out),
            "--classes",
            "mug",
            "--instances",
            "1",
            "--seed",
            "11",
            *TINY,
            "--no-progress",
        )
    )
    assert r.returncode == 0, r.stderr
    ds = Dataset(out)
    assert ds.instance_ids() == ["mug/000000"]
    assert ds.manifest["runs"][-1]["in_process"] is True  # no worker subprocess inside Blender
    assert ds.manifest["blender_version"] == bpy_version()


def test_entry_script_same_instance_as_python_m(dataset: Path, tmp_path: Path) -> None:
    # In-process (entry) and worker-subprocess (python -m) rendering give identical files.
    out = tmp_path / "ds"
    r = run(
        *_blender_argv(
            "render",
            str(out),
            "--classes",
            "chair",
            "--instances",
            "1",
            "--seed",
            "11",
            *TINY,
            "--no-progress",
        )
    )
    assert r.returncode == 0, r.stderr
    ref = read_json(dataset / "manifest.json")["instances"]["chair/000000"]["sha256"]
    assert read_json(out / "manifest.json")["instances"]["chair/000000"]["sha256"] == ref


@pytest.mark.parametrize(
    ("ours", "code", "needle"),
    [
        (["render", "{out}", "--views", "0"], 2, "entry.py -- render: error: argument --views"),
        (["render", "{out}", "--classes", "teapot"], 2, "unknown class 'teapot'"),
        ([], 2, "arguments go after '--'"),
        (["preview", "{out}"], 1, "dataset directory does not exist"),
    ],
)
def test_entry_script_errors_cleanly(
    tmp_path: Path, ours: list[str], code: int, needle: str
) -> None:
    out = tmp_path / "ds"
    r = run(*_blender_argv(*[a.replace("{out}", str(out)) for a in ours]))
    assert r.returncode == code, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()


def test_entry_script_worker_mode_speaks_the_protocol() -> None:
    # "-- --worker" is how a Blender coordinator starts further Blenders as workers.
    r = run(*_blender_argv("--worker"), input="")
    assert r.returncode == 0, r.stderr
    hello = [
        json.loads(line.split(" ", 1)[1])
        for line in r.stdout.splitlines()
        if line.startswith("@@datagen ")
    ]
    assert hello and hello[0]["type"] == "hello" and hello[0]["blender_version"] == bpy_version()
