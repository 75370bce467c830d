"""``python -m datagen render|export|preview ...``: the datagen command line.

The same arguments work through Blender: ``blender --background --python-exit-code 1 --python
datagen/blender/entry.py -- render OUT ...`` (see :mod:`datagen.blender.entry`). See
``docs/DATAGEN.md`` for examples.

Exit codes: 0 success; 1 a data error (a malformed dataset, a refused resume, failed instances);
2 bad arguments; 130 / 143 interrupted by SIGINT / SIGTERM. Expected errors are one line on
stderr, ``error: <file or argument>: <what is wrong>``, never a traceback. When the Blender
add-on's protocol is on (``NS_PROGRESS_PROTOCOL`` set, or ``render --progress-lines``), that line
is followed by ``NS_ERROR <the same message>`` (:mod:`datagen.progress`), which the add-on shows.
"""

from __future__ import annotations

import argparse
import functools
import shutil
import sys
from pathlib import Path
from typing import Any

from .coordinator import RunOptions, render_dataset
from .dataset import DatasetError
from .errors import PipelineError
from .planning import parse_shard, plan, shard
from .progress import error_line, protocol_requested
from .settings import CAMERA_SAMPLERS, TEXTURES, JobSpec, RenderSettings
from .worker_protocol import DEVICE_REQUESTS
from .workers import inside_blender

EXPORT_FORMATS = ("nerf", "srn", "onet", "idr")
DEFAULT_RESTART_EVERY = 50

_DEFAULT_JOB = JobSpec()
_DEFAULT_SETTINGS = RenderSettings()


class _CLIError(Exception):
    """An expected failure; ``code`` is the exit status."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


# ----------------------------------------------------------------------------------------------
# Argument types (their messages become "argument --x: <message>")


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


def _float_in(low: float | None = None, high: float | None = None):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if (
            value != value
            or (low is not None and value < low)
            or (high is not None and value > high)
        ):
            bounds = (
                f"[{low if low is not None else '-inf'}, {high if high is not None else 'inf'}]"
            )
            raise argparse.ArgumentTypeError(f"must be in {bounds}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


def _shard(text: str) -> tuple[int, int]:
    try:
        return parse_shard(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _known_classes() -> list[str]:
    try:
        from .shapes import CLASSES
    except ImportError as e:
        raise _CLIError(f"the procedural classes (datagen.shapes) cannot be loaded: {e}") from None
    return sorted(CLASSES)


# ----------------------------------------------------------------------------------------------
# Parser


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line plus a pointer to --help (the render usage alone is 16 lines);
    with ``protocol``, then an ``NS_ERROR`` line for the Blender add-on."""

    def __init__(self, *args: Any, protocol: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.protocol = protocol

    def error(self, message: str) -> None:  # type: ignore[override]
        text = f"{self.prog}: error: {message}\n(see '{self.prog} --help')\n"
        self.exit(2, text + (error_line(message) + "\n" if self.protocol else ""))


def build_parser(
    prog: str = "python -m datagen", *, protocol: bool = False
) -> argparse.ArgumentParser:
    """The argument parser; ``protocol``: usage errors also print an ``NS_ERROR`` line."""
    d, s = _DEFAULT_JOB, _DEFAULT_SETTINGS
    parser = _Parser(
        prog=prog,
        description="Procedural objects and rooms rendered by Blender into posed multi-view "
        "datasets with exact ground truth (see docs/DATAGEN.md).",
        protocol=protocol,
    )
    sub = parser.add_subparsers(
        dest="command",
        metavar="{render,export,preview}",
        parser_class=functools.partial(_Parser, protocol=protocol),
    )
    sub.required = True

    r = sub.add_parser(
        "render",
        help="render a dataset (or resume / extend one)",
        description="Render classes x instances (+ rooms) into the dataset folder OUT. Rerunning the "
        "same command resumes an interrupted run; more --instances or --classes extend a dataset "
        "without changing the instances it has. Defaults give the README demo dataset.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    r.set_defaults(parser=r)  # usage errors found after parsing name the subcommand
    r.add_argument(
        "out",
        metavar="OUT",
        type=Path,
        nargs="?",
        help="dataset folder (created; resumed if it exists)",
    )
    r.add_argument(
        "--out",
        dest="out_option",
        type=Path,
        default=None,
        metavar="OUT",
        help="the same as the positional OUT",
    )
    g = r.add_argument_group("what to render")
    g.add_argument(
        "--classes", default=",".join(d.classes), help="comma-separated object classes, or 'all'"
    )
    g.add_argument(
        "--instances",
        type=_int_at_least(0),
        default=d.instances,
        metavar="N",
        help="instances per class",
    )
    g.add_argument(
        "--rooms",
        type=_int_at_least(0),
        default=d.rooms,
        metavar="N",
        help="room scenes (class 'room': floor, walls and 3-8 objects)",
    )
    g.add_argument(
        "--seed",
        type=_int_at_least(0),
        default=d.seed,
        metavar="S",
        help="root seed; each instance's seed derives from (S, class, index)",
    )
    g = r.add_argument_group("cameras and images")
    g.add_argument(
        "--views", type=_int_at_least(1), default=s.views, metavar="N", help="views per instance"
    )
    g.add_argument(
        "--resolution",
        type=_int_at_least(8),
        default=s.resolution,
        metavar="PX",
        help="square image size in pixels",
    )
    g.add_argument(
        "--samples",
        type=_int_at_least(1),
        default=s.samples,
        metavar="N",
        help="Cycles samples per pixel",
    )
    g.add_argument(
        "--denoise",
        action=argparse.BooleanOptionalAction,
        default=s.denoise,
        help="denoise the RGB images (OpenImageDenoise)",
    )
    g.add_argument(
        "--fov",
        type=_float_in(1.0, 170.0),
        default=s.fov,
        metavar="DEG",
        help="horizontal field of view",
    )
    g.add_argument(
        "--sampler",
        choices=CAMERA_SAMPLERS,
        default=s.sampler,
        help="camera placement: uniform sphere, upper hemisphere, Fibonacci, SRN's spiral",
    )
    g.add_argument(
        "--distance",
        type=_float_in(1e-3),
        nargs=2,
        default=list(s.distance),
        metavar=("MIN", "MAX"),
        help="camera distance range (unit-cube units for objects)",
    )
    g.add_argument(
        "--elevation",
        type=_float_in(-90.0, 90.0),
        nargs=2,
        default=list(s.elevation),
        metavar=("MIN", "MAX"),
        help="camera elevation range, degrees above the ground plane",
    )
    g.add_argument(
        "--jitter",
        type=_float_in(0.0),
        default=s.jitter,
        metavar="X",
        help="look-at point jitter, half-size of a cube",
    )
    g.add_argument(
        "--spiral-turns",
        type=_float_in(0.0),
        default=s.spiral_turns,
        metavar="T",
        help="turns of the spiral sampler from pole to pole",
    )
    g.add_argument(
        "--background",
        type=_float_in(0.0, 1.0),
        nargs=3,
        default=None,
        metavar=("R", "G", "B"),
        help="film colour (default: transparent RGBA)",
    )
    g.add_argument(
        "--randomize-lights",
        action=argparse.BooleanOptionalAction,
        default=s.randomize_lights,
        help="random light rig per instance",
    )
    g.add_argument(
        "--texture",
        choices=TEXTURES,
        default=s.texture,
        help="material texture ('random' lets each instance's parameters decide)",
    )
    g = r.add_argument_group("3D supervision")
    g.add_argument(
        "--points",
        type=_int_at_least(1),
        default=s.n_points,
        metavar="N",
        help="occupancy samples in points.npz",
    )
    g.add_argument(
        "--surface-points",
        type=_int_at_least(1),
        default=s.n_surface,
        metavar="N",
        help="surface samples in pointcloud.npz",
    )
    g.add_argument(
        "--near-surface",
        type=_float_in(0.0, 1.0),
        default=s.near_surface_fraction,
        metavar="F",
        help="share of points.npz sampled near the surface",
    )
    g.add_argument(
        "--near-surface-sigma",
        type=_float_in(0.0),
        default=s.near_surface_sigma,
        metavar="S",
        help="std. dev. of the near-surface offsets",
    )
    g.add_argument(
        "--padding",
        type=_float_in(0.0),
        default=s.padding,
        metavar="P",
        help="points.npz samples the cube of side 1 + P",
    )
    g = r.add_argument_group("running")
    g.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=1,
        metavar="W",
        help="parallel Blender worker processes",
    )
    g.add_argument(
        "--shard",
        type=_shard,
        default=None,
        metavar="i/N",
        help="render only shard i of N (1-based) of the job's sorted instance list",
    )
    g.add_argument(
        "--restart-every",
        type=_int_at_least(0),
        default=DEFAULT_RESTART_EVERY,
        metavar="K",
        help="replace each worker after K instances to bound Blender's memory (0: never)",
    )
    g.add_argument(
        "--worker-python",
        default=None,
        metavar="PYTHON",
        help="interpreter with the bpy module for the workers (default: this one)",
    )
    g.add_argument(
        "--device",
        choices=DEVICE_REQUESTS,
        default="cpu",
        help="Cycles device: the CPU; a GPU (OptiX, else CUDA, HIP, oneAPI, Metal; an error "
        "when there is none); or auto (a GPU when there is one). Depth and normals are exact "
        "on either; params.json records the device that rendered each instance",
    )
    g.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="render each shard as a Ray task (one Blender each) on the Ray cluster at ADDRESS "
        "(auto, HOST:PORT, ray://HOST:10001); without ADDRESS a local Ray with --workers CPUs "
        "is started for the run (docs/SCALE_OUT.md)",
    )
    g.add_argument(
        "--no-progress", action="store_true", help="no progress bar or per-instance lines"
    )
    g.add_argument(
        "--progress-lines",
        action="store_true",
        help="print 'NS_PROGRESS <done> <total> <message>' lines instead of a bar, and "
        "'NS_ERROR <message>' after an error (the Blender add-on's protocol; also on "
        "when NS_PROGRESS_PROTOCOL is set)",
    )
    g.add_argument(
        "--dry-run",
        action="store_true",
        help="print the instances (id and seed) this run would render, and exit",
    )

    e = sub.add_parser(
        "export",
        help="export a dataset to another tool's format",
        description="Write DATASET in the layout of another tool into OUT (a new folder).",
    )
    e.add_argument("dataset", metavar="DATASET", type=Path)
    e.add_argument(
        "--format",
        required=True,
        choices=EXPORT_FORMATS,
        help="nerf: transforms_{train,val,test}.json; srn: SRN's rgb/pose/intrinsics; "
        "onet: Occupancy Networks / ConvONet / SAP; idr: IDR/DTU cameras.npz",
    )
    e.add_argument("out", metavar="OUT", type=Path)
    e.add_argument(
        "--split",
        choices=("train", "val", "test"),
        default=None,
        help="only the instances of this split (default: every complete instance)",
    )
    e.add_argument(
        "--up-axis",
        choices=("z", "y"),
        default="z",
        help="y rotates the world to +Y up, (x, y, z) -> (x, z, -y), as ShapeNet-era code expects",
    )
    e.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a non-empty OUT (only once the new export is complete)",
    )
    e.add_argument(
        "--option",
        "-o",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a format option, repeatable; VALUE is parsed as JSON when it can be "
        "(nerf: depth, background, val_fraction, test_fraction; srn: depth, background; "
        "onet: float16, mesh, y_up; idr: background, sphere_margin)",
    )

    p = sub.add_parser(
        "preview",
        help="contact sheet of RGB, depth and normals, and a ground-truth mesh turntable",
        description="Write preview PNGs of DATASET and print their paths.",
    )
    p.add_argument("dataset", metavar="DATASET", type=Path)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default: DATASET/preview)",
    )
    p.add_argument(
        "--instances",
        type=_int_at_least(1),
        default=8,
        metavar="N",
        help="at most N instances (round-robin over the classes)",
    )
    p.add_argument(
        "--views",
        type=_int_at_least(1),
        default=6,
        metavar="N",
        help="at most N views per instance on the contact sheet",
    )
    return parser


# ----------------------------------------------------------------------------------------------
# Commands


def _job_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> JobSpec:
    if (args.out is None) == (args.out_option is None):
        parser.error("give the dataset folder once, as OUT or as --out OUT")
    args.out = args.out if args.out is not None else args.out_option
    known = _known_classes()
    text = args.classes.strip()
    if text == "all":
        classes = known
    else:
        classes = [c.strip() for c in text.split(",") if c.strip()]
        unknown = [c for c in classes if c not in known]
        if not classes or unknown:
            parser.error(
                f"argument --classes: unknown class {', '.join(map(repr, unknown)) or repr(text)} "
                f"(known: {', '.join(known)}, or 'all')"
            )
        classes = list(dict.fromkeys(classes))
    for name in ("distance", "elevation"):
        lo, hi = getattr(args, name)
        if lo > hi:
            parser.error(f"argument --{name}: MIN {lo} is larger than MAX {hi}")
    if args.worker_python is not None and shutil.which(args.worker_python) is None:
        parser.error(f"argument --worker-python: {args.worker_python} is not an executable")
    if args.instances == 0 and args.rooms == 0:
        parser.error("argument --instances: nothing to render (--instances and --rooms are both 0)")
    try:
        settings = RenderSettings(
            views=args.views,
            resolution=args.resolution,
            samples=args.samples,
            denoise=args.denoise,
            fov=args.fov,
            sampler=args.sampler,
            distance=tuple(args.distance),
            elevation=tuple(args.elevation),
            jitter=args.jitter,
            spiral_turns=args.spiral_turns,
            background=tuple(args.background) if args.background else None,
            randomize_lights=args.randomize_lights,
            texture=args.texture,
            n_points=args.points,
            n_surface=args.surface_points,
            padding=args.padding,
            near_surface_fraction=args.near_surface,
            near_surface_sigma=args.near_surface_sigma,
        )
    except ValueError as e:
        parser.error(str(e))
    return JobSpec(
        classes=classes,
        instances=args.instances,
        rooms=args.rooms,
        seed=args.seed,
        settings=settings,
    )


def _print_error(message: str, protocol: bool) -> None:
    """An expected error: one line for people, and the protocol's NS_ERROR line when it is on."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    if protocol:
        print(error_line(message), file=sys.stderr, flush=True)


def _cmd_render(args: argparse.Namespace, in_process: bool | None, protocol: bool) -> int:
    job = _job_from_args(args.parser, args)
    if args.dry_run:
        instances = plan(job)
        if args.shard:
            instances = shard(instances, *args.shard)
        for inst in instances:
            print(f"{inst.id} {inst.seed}")
        return 0
    options = RunOptions(
        workers=args.workers,
        shard=args.shard,
        restart_every=args.restart_every,
        progress="none" if args.no_progress else ("protocol" if args.progress_lines else "auto"),
        # Inside Blender the workers would be further Blenders; one worker is this process.
        # In Blender's own process only on the CPU: a GPU choice is per process (Cycles'
        # preferences), and the user's session keeps its own.
        in_process=(inside_blender() if in_process is None else in_process)
        and args.workers == 1
        and args.device == "cpu",
        worker_python=args.worker_python,
        device=args.device,
    )
    if args.ray is not None:
        from .ray_runner import RayOptions

        options.in_process = False
        options.ray = RayOptions(address=args.ray)
    summary = render_dataset(args.out, job, options)
    print(summary.line())
    if summary.interrupted:
        print(
            f"interrupted: {summary.complete} of {summary.planned} instances are complete; "
            "run the same command again to resume",
            file=sys.stderr,
        )
        return 128 + int(summary.interrupted)
    if summary.failed:
        first = next(iter(summary.failed.items()))
        _print_error(
            f"{len(summary.failed)} instance(s) failed (first: {first[0]}: {first[1]}); "
            f"details in {args.out / 'manifest.json'}; rerun to retry them",
            protocol,
        )
        return 1
    return 0


def _parse_option(text: str) -> tuple[str, Any]:
    import json

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise _CLIError(f"argument --option: expected KEY=VALUE, got {text!r}", code=2)
    try:
        parsed: Any = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return key.strip().replace("-", "_"), parsed


def _cmd_export(args: argparse.Namespace) -> int:
    options = dict(_parse_option(o) for o in args.option)
    for key, value in options.items():
        if isinstance(
            value, list
        ):  # JSON arrays (a background colour) as the tuples writers expect
            options[key] = tuple(value)
    try:
        from .exporters import ExportError, UnknownOptionError, export
    except ImportError as e:
        raise _CLIError(f"the exporters (datagen.exporters) are unavailable: {e}") from None
    try:
        # The exporter builds OUT in a temporary sibling and renames it when complete, so a failed
        # export leaves nothing behind.
        out = export(
            args.dataset,
            args.format,
            args.out,
            split=args.split,
            up_axis=args.up_axis,
            overwrite=args.overwrite,
            **options,
        )
    except UnknownOptionError as e:  # an option the format does not take
        raise _CLIError(f"argument --option: {e}", code=2) from None
    except DatasetError:
        raise
    except (ExportError, ValueError) as e:
        raise _CLIError(str(e)) from None
    print(out)
    return 0


def _cmd_preview(args: argparse.Namespace) -> int:
    try:
        from .preview import write_preview
    except ImportError as e:
        raise _CLIError(f"the preview writer (datagen.preview) is unavailable: {e}") from None
    for p in write_preview(
        args.dataset, args.out, max_instances=args.instances, max_views=args.views
    ):
        print(p)
    return 0


def main(
    argv: list[str] | None = None, *, in_process: bool | None = None, prog: str | None = None
) -> int:
    """Run one command; return the exit status (never raises SystemExit).

    ``in_process``: with one worker, render in this process instead of a worker subprocess. None
    (the default) decides by where we run: in-process inside a Blender executable, whose bundled
    interpreter has bpy built in while no other interpreter may have it; subprocesses otherwise.

    Expected errors print ``error: <message>`` on stderr and, when the add-on's protocol is on
    (``NS_PROGRESS_PROTOCOL`` set, or ``--progress-lines`` among the arguments), an ``NS_ERROR``
    line with the same message.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    protocol = protocol_requested() or "--progress-lines" in argv
    parser = build_parser(prog or "python -m datagen", protocol=protocol)
    try:
        args = parser.parse_args(argv)
        if args.command == "render":
            return _cmd_render(args, in_process, protocol)
        if args.command == "export":
            return _cmd_export(args)
        return _cmd_preview(args)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    except _CLIError as e:
        _print_error(str(e), protocol)
        return e.code
    except (DatasetError, PipelineError) as e:
        _print_error(str(e), protocol)
        return 1
    except OSError as e:  # a folder that cannot be created, a full disk, a permission
        where = f"{e.filename}: " if e.filename else ""
        _print_error(f"{where}{e.strerror or e}", protocol)
        return 1
    except KeyboardInterrupt:  # outside a render (which handles it itself)
        print("interrupted", file=sys.stderr)
        return 130
