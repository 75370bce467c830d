"""``python -m core``: train, reconstruct, eval, export and the shipped models.

::

    python -m core train METHOD --dataset DS [--out DIR] [--iterations N] [--batch-size B]
                                [--device auto|cpu|cuda] [--resume] [--seed S] [method options]
    python -m core reconstruct (--checkpoint CKPT [--dataset DS] | --model NAME --dataset DS)
                               (--instance ID ... | --split S) --out DIR [-o KEY=VALUE ...]
    python -m core eval (--checkpoint CKPT | --model NAME --dataset DS) [--dataset DS]
                        [--split test] --out DIR [-o KEY=VALUE ...]
    python -m core models   # the trained models that ship with the project (models/)
    python -m core export --bundle DIR [--dataset DS] --out DIR [--max-faces F] [--texture-size S]

Errors in the input (a dataset that fails validation, a checkpoint of another method or format
version, an empty or NaN point cloud, a busy out directory) print one line
``error: <file>: <problem>`` on stderr and exit with status 1, before anything is written.
With ``--progress-lines``, machine-readable progress goes to stderr as
``NS_PROGRESS <done> <total> <message>`` (for the Blender add-on).

Importing this module is cheap: torch and the methods load inside the command that needs them.
"""

from __future__ import annotations

import argparse
import sys
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from datagen.progress import PROGRESS_TAG as PROGRESS_PREFIX
from datagen.progress import error_line, progress_line, protocol_requested


class CLIError(ValueError):
    """Bad command-line input; the message is shown as is."""


def progress_printer(enabled: bool) -> Callable[[int, int, str], None] | None:
    """A callback printing the add-on's ``NS_PROGRESS <done> <total> <message>`` lines to stderr
    (:func:`datagen.progress.progress_line`, the one implementation of the protocol)."""
    if not enabled:
        return None

    def emit(done: int, total: int, message: str) -> None:
        print(progress_line(done, total, message), file=sys.stderr, flush=True)

    return emit


# ----------------------------------------------------------------------------------------------
# Dataclass configs as options


def _base_type(tp: Any) -> tuple[Any, bool]:
    """(the non-None type, whether None is allowed) of a field annotation."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return (args[0] if len(args) == 1 else str), len(args) < len(typing.get_args(tp))
    return tp, False


def parse_value(tp: Any, text: str, name: str) -> Any:
    """Parse ``text`` as a value of field type ``tp`` (int, float, bool, str, optional of them)."""
    base, optional = _base_type(tp)
    if optional and text.lower() in ("none", "null"):
        return None
    try:
        if base is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if base is int:
            return int(text)
        if base is float:
            return float(text)
        return str(text)
    except ValueError:
        kind = getattr(base, "__name__", str(base))
        raise CLIError(f"option {name}: {text!r} is not a valid {kind}") from None


def add_config_options(
    parser: argparse.ArgumentParser | Any, cls: type, prefix: str, skip: Sequence[str] = ()
) -> None:
    """One option per leaf field of dataclass ``cls``: ``--field-name``, or for nested configs
    ``--model.c-dim`` (dest ``prefix + "model.c_dim"``).

    Options default to "not given" (argparse.SUPPRESS) so only what the user typed overrides
    the dataclass defaults.
    """
    from core.registry import config_fields

    for path, f in config_fields(cls).items():
        if path in skip:
            continue
        flag = "--" + path.replace("_", "-")
        shown = f" (default: {f.default})"
        base, optional = _base_type(f.tp)
        where = f"{f.owner.__name__}.{f.name}"
        if base is bool:
            parser.add_argument(
                flag,
                dest=prefix + path,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=f"{where}{shown}",
            )
        else:
            parser.add_argument(
                flag,
                dest=prefix + path,
                default=argparse.SUPPRESS,
                metavar=f.name.upper(),
                type=_option_type(f.owner, f.name, f.tp, flag),
                help=f"{where}{shown}" + (" ('none' allowed)" if optional else ""),
            )


def _option_type(cls: type, name: str, tp: Any, flag: str) -> Callable[[str], Any]:
    """An argparse ``type`` that parses a field's value and checks its bounds at parse time
    (argparse shows an ArgumentTypeError's message as is, and exits with status 2)."""

    from core.registry import check_value

    def parse(text: str) -> Any:
        try:
            value = parse_value(tp, text, flag)
        except CLIError as e:
            raise argparse.ArgumentTypeError(str(e).removeprefix(f"option {flag}: ")) from None
        problem = check_value(cls, name, value)
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return value

    return parse


def checked_value(cls: type, name: str, value: Any, label: str) -> Any:
    """``value`` if it fits field ``name`` of ``cls`` (finite, within its bounds), else CLIError."""
    from core.registry import check_value

    problem = check_value(cls, name, value)
    if problem:
        raise CLIError(f"option {label}: {problem}")
    return value


def _number(
    kind: type, *, ge: float | None = None, gt: float | None = None, le: float | None = None
) -> Callable[[str], Any]:
    """An argparse ``type`` for a plain int/float option with bounds (NaN and inf refused)."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a valid {kind.__name__}") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        for limit, ok, op in (
            (ge, lambda: value >= ge, ">="),
            (gt, lambda: value > gt, ">"),
            (le, lambda: value <= le, "<="),
        ):
            if limit is not None and not ok():
                raise argparse.ArgumentTypeError(f"must be {op} {limit}, got {text}")
        return value

    return parse


def given(ns: argparse.Namespace, prefix: str) -> dict[str, Any]:
    """The options with ``prefix`` that the user gave, without the prefix."""
    return {k[len(prefix) :]: v for k, v in vars(ns).items() if k.startswith(prefix)}


def split_options(pairs: Sequence[str], spec: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """``KEY=VALUE`` strings -> (method-config overrides by dotted path, reconstruction-option
    overrides). A config KEY is its path ("extraction.threshold") or, when that is unambiguous,
    its last part ("threshold")."""
    from core.registry import config_fields

    cfg_fields = config_fields(spec.config_cls)
    opt_fields = config_fields(spec.options_cls)
    config: dict[str, Any] = {}
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise CLIError(f"--option {pair!r}: expected KEY=VALUE")
        if key in opt_fields:
            f = opt_fields[key]
            options[key] = checked_value(f.owner, f.name, parse_value(f.tp, value, key), key)
            continue
        matches = [p for p in cfg_fields if p == key] or [
            p for p in cfg_fields if p.endswith("." + key)
        ]
        if len(matches) != 1:
            known = sorted(set(cfg_fields) | set(opt_fields))
            why = "is ambiguous" if matches else "is unknown"
            raise CLIError(f"--option {key!r} {why}: method {spec.name!r} knows {', '.join(known)}")
        f = cfg_fields[matches[0]]
        config[f.path] = checked_value(f.owner, f.name, parse_value(f.tp, value, key), key)
    return config, options


# ----------------------------------------------------------------------------------------------
# Parser


TRAIN_RUNTIME_FLAGS = ("iterations", "device", "num_workers", "threads")


def _train_common(p: argparse.ArgumentParser) -> None:
    from core.trainer import TrainConfig

    p.add_argument("--dataset", help="dataset directory (with --resume: default the checkpoint's)")
    p.add_argument("--out", help="output directory (default out/train/METHOD)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its checkpoint.pt (exactly)",
    )
    p.add_argument(
        "--progress-lines",
        action="store_true",
        help=f"print '{PROGRESS_PREFIX} <done> <total> <message>' lines on stderr",
    )
    p.add_argument("--no-progress-bar", action="store_true", help="no tqdm bar")
    group = p.add_argument_group("trainer options")
    add_config_options(group, TrainConfig, "train.", skip=("out", "progress_bar"))


def build_parser(methods: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The CLI parser. ``methods``: registered names to build ``train METHOD`` subcommands for
    (None: a lightweight placeholder, so ``--help`` of other commands does not import torch)."""
    parser = argparse.ArgumentParser(
        prog="python -m core",
        description="Neural Scenes core: train reconstruction methods on datagen datasets, "
        "reconstruct meshes into bundles, evaluate, and export textured meshes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    train = sub.add_parser(
        "train",
        help="train a method (python -m core train METHOD --help)",
        description="Train a registered method with the shared trainer.",
    )
    if methods is None:
        train.add_argument("method", metavar="METHOD")
        train.add_argument("rest", nargs=argparse.REMAINDER)
    else:
        msub = train.add_subparsers(dest="method", required=True, metavar="METHOD")
        from core.registry import get_method

        for name in methods:
            spec = get_method(name)
            if not spec.needs_training:
                continue
            mp = msub.add_parser(
                name,
                help=(spec.__doc__ or name).strip().splitlines()[0],
                description=f"Train {name}. Trainer options hold the optimiser "
                f"(defaults: the method's {spec.train_defaults}); method options set "
                f"fields of {spec.config_cls.__name__} by concern (--model.*, ...).",
            )
            _train_common(mp)

            add_config_options(
                mp.add_argument_group(f"{name} options ({spec.config_cls.__name__})"),
                spec.config_cls,
                "method.",
            )

    rec = sub.add_parser(
        "reconstruct",
        help="reconstruct instances into bundles",
        description="Reconstruct instances with a trained model and write one bundle each. "
        "With --instance ID the --out directory is the bundle; with several instances or "
        "--split, --out holds one bundle per instance at OUT/<class>/<instance>.",
    )
    _checkpoint_args(rec)
    which = rec.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--instance", action="append", metavar="ID", help="<class>/<instance> (repeatable)"
    )
    which.add_argument("--split", choices=("train", "val", "test"))
    which.add_argument(
        "--input",
        metavar="CLOUD",
        help="reconstruct a point-cloud file instead (.ply, .npz, .xyz; with a method that reads "
        "point clouds: --method sap, or --model/--checkpoint of ONet or ConvONet); no --dataset, "
        "no metrics (there is no ground truth); the bundle is in the file's frame",
    )
    rec.add_argument("--out", required=True, help="bundle directory (see above)")
    rec.add_argument(
        "--no-metrics", action="store_true", help="skip metrics (bundle.json metrics {})"
    )
    rec.add_argument(
        "--preview-view", type=_number(int, ge=0), default=0, help="source view of preview.png"
    )
    rec.add_argument(
        "--n-samples", type=_number(int, ge=1), default=100_000, help="mesh samples for metrics"
    )

    ev = sub.add_parser(
        "eval",
        help="evaluate a checkpoint on a split (metrics.md, metrics.json)",
        description="Reconstruct every instance of a split and write metrics.json and metrics.md: "
        "per-instance and mean IoU, Chamfer-L1, accuracy, completeness, normal consistency and "
        "F-score at 0.5%%, 1%% and 2%% (canonical frame, as in the ONet/ConvONet evaluation).",
    )
    _checkpoint_args(ev)
    ev.add_argument("--split", default="test", choices=("train", "val", "test"))
    ev.add_argument("--out", required=True, help="directory for metrics.json and metrics.md")
    ev.add_argument(
        "--n-samples", type=_number(int, ge=1), default=100_000, help="mesh samples per instance"
    )
    ev.add_argument(
        "--max-instances", type=_number(int, ge=1), help="evaluate only the first N instances"
    )
    ev.add_argument(
        "--bundles",
        action="store_true",
        help="also write a bundle per instance under OUT/bundles/<class>/<instance>",
    )

    ex = sub.add_parser(
        "export",
        help="textured mesh (glb, obj) from a bundle and its dataset's views",
        description="Decimate the bundle's mesh, UV-unwrap it (xatlas), bake colour from the "
        "source instance's views with a depth test, and write a new bundle at --out holding "
        "mesh.glb, mesh.obj + mesh.mtl + texture.png beside the original files.",
    )
    ex.add_argument("--bundle", required=True, help="reconstruction bundle directory")
    ex.add_argument("--dataset", help="dataset of the source views (default: the bundle's)")
    ex.add_argument("--out", required=True, help="output bundle directory (may be --bundle)")
    ex.add_argument(
        "--max-faces", type=_number(int, ge=4), default=20_000, help="decimate to this many faces"
    )
    ex.add_argument(
        "--texture-size",
        type=_number(int, ge=16, le=16384),
        default=1024,
        help="atlas side in texels",
    )
    ex.add_argument(
        "--depth-tolerance",
        type=_number(float, gt=0),
        default=1.0,
        help="visibility tolerance in pixel footprints",
    )
    ex.add_argument(
        "--visibility",
        choices=("dataset", "mesh"),
        default="dataset",
        help="depth maps for the visibility test: the dataset's (default) or the "
        "mesh's own (for reconstructions far from the true surface)",
    )
    ex.add_argument(
        "--views", type=_number(int, ge=0), nargs="+", help="source view indices to bake from"
    )
    ex.add_argument("--progress-lines", action="store_true")

    sub.add_parser(
        "models",
        help="list the trained models that ship with the project (models/)",
        description="Each shipped model with its method, training data and held-out scores, "
        "from its model card (models/NAME/card.json). Use one with --model NAME.",
    )
    return parser


def cmd_models(args: argparse.Namespace) -> int:
    from core.model_zoo import MODELS_DIR, available_models, read_card

    names = available_models()
    if not names:
        print(f"no shipped models in {MODELS_DIR}")
        return 0
    for name in names:
        card = read_card(name)
        data = card.get("training_data", {})
        scores = card.get("evaluation", {}).get("heldout", {}).get("mean", {})
        score = ", ".join(f"{k} {v:.3f}" for k, v in scores.items() if k in ("iou", "chamfer_l1"))
        print(
            f"{name}: {card.get('method')} ({card.get('summary', '')}); trained on "
            f"{data.get('classes')} seed {data.get('seed')}, {card.get('iterations')} iterations"
            + (f"; held-out {score}" if score else "")
        )
    return 0


def _checkpoint_args(p: argparse.ArgumentParser) -> None:
    which = p.add_mutually_exclusive_group()
    which.add_argument("--checkpoint", help="checkpoint.pt or model_best.pt")
    which.add_argument(
        "--model",
        metavar="NAME",
        help="a trained model that ships with the project (models/NAME; `python -m core models` "
        "lists them); needs --dataset",
    )
    p.add_argument(
        "--dataset", help="dataset directory (default: the checkpoint's training dataset)"
    )
    p.add_argument(
        "--method",
        help="fail unless the checkpoint is of this method; alone (no --checkpoint or --model), "
        "run a method that needs no training (sap)",
    )
    p.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    p.add_argument("--threads", type=_number(int, ge=1), help="torch CPU threads")
    p.add_argument(
        "-o",
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a method config field (e.g. threshold=0.3) or a reconstruction "
        "option (e.g. extraction=dense); repeatable",
    )
    p.add_argument(
        "--progress-lines",
        action="store_true",
        help=f"print '{PROGRESS_PREFIX} <done> <total> <message>' lines on stderr",
    )


# ----------------------------------------------------------------------------------------------
# Commands


def _open_dataset(path: str | None, fallback: str | None, what: str) -> Any:
    from datagen.dataset import Dataset

    root = path or fallback
    if root is None:
        raise CLIError(f"{what}: --dataset is required")
    return Dataset(root)


def _anything(path: Path) -> bool:
    return True


def check_train_out(out: Path, dataset: Any) -> None:
    """A new training run's --out: not inside (or around) the dataset, and new, empty or holding
    only files a run of ours writes (a run killed before its first checkpoint)."""
    from core.checkpoint import BEST, LAST
    from core.trainer import CONFIG, CURVE, LOG
    from datagen.dataset import TMP_PREFIX, OutputError, check_replaceable

    check_replaceable(out, _anything, "training run", inputs=(dataset.root,))
    ours = {LOG, CURVE, CONFIG, LAST, BEST}
    foreign = (
        sorted(
            p.name
            for p in out.iterdir()
            if p.name not in ours and not p.name.startswith(TMP_PREFIX)
        )
        if out.is_dir()
        else []
    )
    if foreign:
        raise OutputError(
            out,
            f"holds files a training run did not write ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); choose a new or empty --out",
        )


def _get_path(doc: dict[str, Any], path: str) -> Any:
    """``doc["model"]["c_dim"]`` for path "model.c_dim" (None where it is absent)."""
    for part in path.split("."):
        if not isinstance(doc, dict):
            return None
        doc = doc.get(part)  # type: ignore[assignment]
    return doc


def cmd_train(args: argparse.Namespace) -> int:
    from core.checkpoint import LAST, CheckpointError, load_checkpoint
    from core.registry import get_method, replace_paths
    from core.trainer import RUNTIME_FIELDS, TrainConfig, Trainer

    spec = get_method(args.method)
    out = Path(args.out or f"out/train/{spec.name}")
    train_opts = given(args, "train.")
    method_opts = given(args, "method.")
    progress = progress_printer(args.progress_lines)
    bar = not (args.no_progress_bar or args.progress_lines)
    if args.resume:
        ckpt = out / LAST
        if not ckpt.exists():
            raise CheckpointError(ckpt, "nothing to resume (no checkpoint here)")
        doc = load_checkpoint(ckpt, method=spec.name, require_kind="last")
        # Re-running the original command with --resume is fine; changing a setting is not.
        saved_train, saved_method = doc["train_config"], doc["method_config"]
        fixed = sorted(
            k for k, v in train_opts.items() if k not in RUNTIME_FIELDS and saved_train.get(k) != v
        )
        fixed += sorted(k for k, v in method_opts.items() if _get_path(saved_method, k) != v)
        train_opts = {k: v for k, v in train_opts.items() if k in RUNTIME_FIELDS}
        if fixed:
            raise CLIError(
                f"{ckpt}: --resume continues the saved configs; cannot change {', '.join(fixed)} "
                f"(only {', '.join(f for f in RUNTIME_FIELDS if f not in ('out', 'progress_bar'))})"
            )
        dataset = _open_dataset(args.dataset, doc["dataset"]["root"], "train --resume")
        overrides = {**train_opts, "out": str(out), "progress_bar": bar}
        trainer = Trainer.resume(ckpt, dataset, overrides, on_progress=progress, checkpoint=doc)
    else:
        dataset = _open_dataset(args.dataset, None, "train")
        check_train_out(out, dataset)
        config = replace_paths(spec.config_cls(), method_opts)
        train = TrainConfig(**train_opts, out=str(out), progress_bar=bar)
        trainer = Trainer(spec, dataset, train, config, on_progress=progress)
    summary = trainer.fit()
    best = summary["best"]
    best_text = (
        f"best val {best['metric']} {best['value']:.4f} at iteration {best['iteration']}"
        if best["value"] is not None
        else "no validation split"
    )
    print(
        f"trained {spec.name} to iteration {summary['iterations']} "
        f"({summary['iterations_per_second']:.2f} it/s this session); {best_text}; "
        f"checkpoint {summary['checkpoint']}"
    )
    return 0


def _load_for_inference(args: argparse.Namespace) -> tuple[Any, Any, Any, Any]:
    """(trained model, dataset, method-config, options) from --checkpoint/--dataset/--option."""
    import torch

    from core.registry import replace_paths
    from core.trainer import load_trained

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.model is not None:
        from core.model_zoo import model_path

        if args.dataset is None:
            raise CLIError(f"{args.command} --model {args.model}: --dataset is required")
        args.checkpoint = str(model_path(args.model))
    if args.checkpoint is None:
        from core.trainer import untrained

        if args.method is None:
            raise CLIError(f"{args.command}: give --checkpoint, --model or --method")
        if args.dataset is None:
            raise CLIError(f"{args.command} --method {args.method}: --dataset is required")
        trained = untrained(args.method, args.device)
    else:
        trained = load_trained(args.checkpoint, args.device, method=args.method)
    dataset = _open_dataset(
        args.dataset, trained.checkpoint.get("dataset", {}).get("root"), args.command
    )
    config_over, option_over = split_options(args.option, trained.spec)
    config = replace_paths(trained.config, config_over)
    options = replace_paths(trained.spec.options_cls(), option_over)
    return trained, dataset, config, options


def cmd_reconstruct(args: argparse.Namespace) -> int:
    if args.input is None:
        return _reconstruct(args)
    # --input CLOUD: the file as a one-instance point-cloud dataset, one bundle at --out.
    from core.cloud_input import INSTANCE_ID, cloud_dataset, source_record

    if args.dataset is not None:
        raise CLIError("reconstruct --input: give --input or --dataset, not both")
    inp, out = Path(args.input), Path(args.out)
    if out.resolve() == inp.resolve().parent or inp.resolve().is_relative_to(out.resolve()):
        raise CLIError(f"{out}: the output folder holds the input {inp}; choose another")
    with cloud_dataset(inp) as dataset:
        args.dataset, args.instance = str(dataset.root), [INSTANCE_ID]
        return _reconstruct(args, source=source_record(inp))


def _reconstruct(args: argparse.Namespace, source: dict[str, Any] | None = None) -> int:
    """Reconstruct --instance / --split of --dataset into bundles; ``source`` (a cloud file's
    record) goes into each bundle's source, and then the method must read point clouds."""
    from core import evaluate

    trained, dataset, config, options = _load_for_inference(args)
    if source is not None and "pointcloud" not in trained.spec.reconstruct_inputs:
        raise CLIError(
            f"reconstruct --input: {trained.spec.name} does not reconstruct from a point cloud "
            f"(it reads {', '.join(trained.spec.reconstruct_inputs) or 'nothing'})"
        )
    ids = args.instance if args.instance else dataset.split(args.split)
    instances = [dataset.instance(i) for i in ids]
    if not instances:
        raise CLIError(f"{dataset.root}: split {args.split!r} holds no instances")
    single = args.instance is not None and len(args.instance) == 1
    targets = evaluate.bundle_targets(Path(args.out), dataset, instances, single)
    evaluate.prepare(trained, instances, config, options, args.preview_view)
    evaluate.reconstruct_instances(
        trained,
        dataset,
        instances,
        targets,
        config,
        options,
        with_metrics=not args.no_metrics,  # a point-cloud instance has none to compute
        n_samples=args.n_samples,
        preview_view=args.preview_view,
        progress=progress_printer(args.progress_lines),
        report=print,
        source=source,
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from core import evaluate

    trained, dataset, config, options = _load_for_inference(args)
    instances = dataset.instances(args.split)
    if args.max_instances is not None:
        instances = instances[: args.max_instances]
    if not instances:
        raise CLIError(f"{dataset.root}: split {args.split!r} holds no instances")
    out = Path(args.out)
    doc = evaluate.evaluate_instances(
        trained,
        dataset,
        instances,
        args.split,
        config,
        options,
        out,
        n_samples=args.n_samples,
        bundles=args.bundles,
        checkpoint=args.checkpoint,
        progress=progress_printer(args.progress_lines),
    )
    m = doc["mean"]

    def show(key: str) -> str:
        return "n/a" if m.get(key) is None else f"{m[key]:.4f}"

    shown = ", ".join(
        f"{title} {show(key)}"
        for key, title in evaluate.eval_columns(doc["produces"])
        if key in ("iou", "chamfer_l1", "normal_consistency", "fscore@0.01", "psnr", "ssim")
    )
    print(
        f"{trained.spec.name} on {args.split} ({len(doc['instances'])} instances, {doc['n_empty']} "
        f"empty; means over the non-empty): {shown} -> {out / 'metrics.md'}"
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from core.bundle import write_textured_bundle
    from datagen.bundle import read_bundle

    bundle = read_bundle(args.bundle)
    dataset = _open_dataset(args.dataset, bundle.source.get("dataset"), "export")
    progress = progress_printer(args.progress_lines)
    result = write_textured_bundle(
        bundle,
        dataset,
        args.out,
        max_faces=args.max_faces,
        texture_size=args.texture_size,
        depth_tolerance_px=args.depth_tolerance,
        views=args.views,
        progress=progress,
        visibility=args.visibility,
    )
    print(
        f"textured {result['faces']} faces ({result['coverage'] * 100:.1f}% of texels seen) "
        f"in {result['seconds']['total']:.1f} s -> {args.out}"
    )
    return 0


COMMANDS = {
    "train": cmd_train,
    "reconstruct": cmd_reconstruct,
    "eval": cmd_eval,
    "export": cmd_export,
    "models": cmd_models,
}


def _fail(e: BaseException, argv: Sequence[str]) -> int:
    """One ``error: <file>: <problem>`` line (and the protocol's ``NS_ERROR`` line for the add-on)."""
    print(f"error: {e}", file=sys.stderr)
    if "--progress-lines" in argv or protocol_requested():
        print(error_line(str(e)), file=sys.stderr, flush=True)
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 bad input or failed job, 2 usage)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from core.checkpoint import CheckpointError
    from core.device import DeviceError
    from core.model_zoo import ModelZooError
    from core.registry import RegistryError
    from datagen.dataset import DatasetError

    errors: tuple[type[BaseException], ...] = (
        CLIError,
        ModelZooError,
        DatasetError,
        CheckpointError,
        RegistryError,
        DeviceError,
    )
    try:
        methods = None
        if argv[:1] == ["train"]:
            from core.registry import available_methods

            methods = available_methods()
            if len(argv) > 1 and not argv[1].startswith("-"):
                from core.registry import get_method

                # An unknown name or a module that failed to import: the error names it.
                spec = get_method(argv[1])
                if not spec.needs_training:
                    raise CLIError(
                        f"{argv[1]} needs no training: python -m core reconstruct --method "
                        f"{argv[1]} --dataset DS ..."
                    )
        args = build_parser(methods).parse_args(argv)
        return COMMANDS[args.command](args)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2), already printed
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    except errors as e:
        return _fail(e, argv)
    except Exception as e:
        from core.trainer import TrainingError

        if isinstance(e, TrainingError):
            return _fail(e, argv)
        raise
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
