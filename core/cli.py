"""``python -m core``: train, reconstruct, eval and export.

::

    python -m core train METHOD --dataset DS [--out DIR] [--iterations N] [--batch-size B]
                                [--device auto|cpu|cuda] [--resume] [--seed S] [method options]
    python -m core reconstruct --checkpoint CKPT [--dataset DS] (--instance ID ... | --split S)
                               --out DIR [-o KEY=VALUE ...]
    python -m core eval --checkpoint CKPT [--dataset DS] [--split test] --out DIR [-o KEY=VALUE ...]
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
import dataclasses
import json
import sys
import time
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

PROGRESS_PREFIX = "NS_PROGRESS"


class CLIError(ValueError):
    """Bad command-line input; the message is shown as is."""


def progress_printer(enabled: bool) -> Callable[[int, int, str], None] | None:
    """A callback printing ``NS_PROGRESS <done> <total> <message>`` lines to stderr."""
    if not enabled:
        return None

    def emit(done: int, total: int, message: str) -> None:
        message = " ".join(str(message).split())  # one line, whatever the message holds
        print(f"{PROGRESS_PREFIX} {done} {total} {message}", file=sys.stderr, flush=True)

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
    """One ``--field-name`` option per field of dataclass ``cls`` (dest ``prefix + name``).

    Options default to "not given" (argparse.SUPPRESS) so only what the user typed overrides
    the dataclass defaults.
    """
    from core.registry import field_types

    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    for name, tp in field_types(cls).items():
        if name in skip:
            continue
        flag = "--" + name.replace("_", "-")
        default = defaults.get(name)
        shown = "" if default is dataclasses.MISSING else f" (default: {default})"
        base, optional = _base_type(tp)
        if base is bool:
            parser.add_argument(flag, dest=prefix + name, action=argparse.BooleanOptionalAction,
                                default=argparse.SUPPRESS, help=f"{cls.__name__}.{name}{shown}")
        else:
            parser.add_argument(
                flag, dest=prefix + name, default=argparse.SUPPRESS, metavar=name.upper(),
                type=_option_type(cls, name, tp, flag),
                help=f"{cls.__name__}.{name}{shown}" + (" ('none' allowed)" if optional else ""),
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


def _number(kind: type, *, ge: float | None = None, gt: float | None = None,
            le: float | None = None) -> Callable[[str], Any]:
    """An argparse ``type`` for a plain int/float option with bounds (NaN and inf refused)."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a valid {kind.__name__}") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        for limit, ok, op in ((ge, lambda: value >= ge, ">="), (gt, lambda: value > gt, ">"),
                              (le, lambda: value <= le, "<=")):
            if limit is not None and not ok():
                raise argparse.ArgumentTypeError(f"must be {op} {limit}, got {text}")
        return value

    return parse


def given(ns: argparse.Namespace, prefix: str) -> dict[str, Any]:
    """The options with ``prefix`` that the user gave, without the prefix."""
    return {k[len(prefix):]: v for k, v in vars(ns).items() if k.startswith(prefix)}


def split_options(pairs: Sequence[str], spec: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """``KEY=VALUE`` strings -> (method-config overrides, reconstruction-option overrides)."""
    from core.registry import field_types

    config_fields = field_types(spec.config_cls)
    option_fields = field_types(spec.options_cls)
    config: dict[str, Any] = {}
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise CLIError(f"--option {pair!r}: expected KEY=VALUE")
        if key in option_fields:
            options[key] = checked_value(spec.options_cls, key, parse_value(option_fields[key], value, key), key)
        elif key in config_fields:
            config[key] = checked_value(spec.config_cls, key, parse_value(config_fields[key], value, key), key)
        else:
            known = sorted(set(config_fields) | set(option_fields))
            raise CLIError(f"--option {key!r}: method {spec.name!r} knows {', '.join(known)}")
    return config, options


# ----------------------------------------------------------------------------------------------
# Parser


TRAIN_RUNTIME_FLAGS = ("iterations", "device", "num_workers", "threads")


def _train_common(p: argparse.ArgumentParser) -> None:
    from core.trainer import TrainConfig

    p.add_argument("--dataset", help="dataset directory (with --resume: default the checkpoint's)")
    p.add_argument("--out", help="output directory (default out/train/METHOD)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint.pt (exactly)")
    p.add_argument("--progress-lines", action="store_true",
                   help=f"print '{PROGRESS_PREFIX} <done> <total> <message>' lines on stderr")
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

    train = sub.add_parser("train", help="train a method (python -m core train METHOD --help)",
                           description="Train a registered method with the shared trainer.")
    if methods is None:
        train.add_argument("method", metavar="METHOD")
        train.add_argument("rest", nargs=argparse.REMAINDER)
    else:
        msub = train.add_subparsers(dest="method", required=True, metavar="METHOD")
        from core.registry import get_method

        for name in methods:
            spec = get_method(name)
            mp = msub.add_parser(name, help=(spec.__doc__ or name).strip().splitlines()[0],
                                 description=f"Train {name}. Method options set fields of "
                                 f"{spec.config_cls.__name__}; --lr/--batch-size set both.")
            _train_common(mp)
            from core.trainer import TrainConfig

            add_config_options(
                mp.add_argument_group(f"{name} options ({spec.config_cls.__name__})"),
                spec.config_cls, "method.",
                skip=[f.name for f in dataclasses.fields(TrainConfig)],
            )

    rec = sub.add_parser(
        "reconstruct", help="reconstruct instances into bundles",
        description="Reconstruct instances with a trained model and write one bundle each. "
        "With --instance ID the --out directory is the bundle; with several instances or "
        "--split, --out holds one bundle per instance at OUT/<class>/<instance>.",
    )
    _checkpoint_args(rec)
    which = rec.add_mutually_exclusive_group(required=True)
    which.add_argument("--instance", action="append", metavar="ID", help="<class>/<instance> (repeatable)")
    which.add_argument("--split", choices=("train", "val", "test"))
    rec.add_argument("--out", required=True, help="bundle directory (see above)")
    rec.add_argument("--no-metrics", action="store_true", help="skip metrics (bundle.json metrics {})")
    rec.add_argument("--preview-view", type=_number(int, ge=0), default=0,
                     help="source view of preview.png")
    rec.add_argument("--n-samples", type=_number(int, ge=1), default=100_000,
                     help="mesh samples for metrics")

    ev = sub.add_parser(
        "eval", help="evaluate a checkpoint on a split (metrics.md, metrics.json)",
        description="Reconstruct every instance of a split and write metrics.json and metrics.md: "
        "per-instance and mean IoU, Chamfer-L1, accuracy, completeness, normal consistency and "
        "F-score at 0.5%%, 1%% and 2%% (canonical frame, as in the ONet/ConvONet evaluation).",
    )
    _checkpoint_args(ev)
    ev.add_argument("--split", default="test", choices=("train", "val", "test"))
    ev.add_argument("--out", required=True, help="directory for metrics.json and metrics.md")
    ev.add_argument("--n-samples", type=_number(int, ge=1), default=100_000,
                    help="mesh samples per instance")
    ev.add_argument("--max-instances", type=_number(int, ge=1),
                    help="evaluate only the first N instances")
    ev.add_argument("--bundles", action="store_true", help="also write a bundle per instance "
                    "under OUT/bundles/<class>/<instance>")

    ex = sub.add_parser(
        "export", help="textured mesh (glb, obj) from a bundle and its dataset's views",
        description="Decimate the bundle's mesh, UV-unwrap it (xatlas), bake colour from the "
        "source instance's views with a depth test, and write a new bundle at --out holding "
        "mesh.glb, mesh.obj + mesh.mtl + texture.png beside the original files.",
    )
    ex.add_argument("--bundle", required=True, help="reconstruction bundle directory")
    ex.add_argument("--dataset", help="dataset of the source views (default: the bundle's)")
    ex.add_argument("--out", required=True, help="output bundle directory (may be --bundle)")
    ex.add_argument("--max-faces", type=_number(int, ge=4), default=20_000,
                    help="decimate to this many faces")
    ex.add_argument("--texture-size", type=_number(int, ge=16, le=16384), default=1024,
                    help="atlas side in texels")
    ex.add_argument("--depth-tolerance", type=_number(float, gt=0), default=1.0,
                    help="visibility tolerance in pixel footprints")
    ex.add_argument("--visibility", choices=("dataset", "mesh"), default="dataset",
                    help="depth maps for the visibility test: the dataset's (default) or the "
                    "mesh's own (for reconstructions far from the true surface)")
    ex.add_argument("--views", type=_number(int, ge=0), nargs="+",
                    help="source view indices to bake from")
    ex.add_argument("--progress-lines", action="store_true")
    return parser


def _checkpoint_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="checkpoint.pt or model_best.pt")
    p.add_argument("--dataset", help="dataset directory (default: the checkpoint's training dataset)")
    p.add_argument("--method", help="fail unless the checkpoint is of this method")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    p.add_argument("--threads", type=_number(int, ge=1), help="torch CPU threads")
    p.add_argument("-o", "--option", action="append", default=[], metavar="KEY=VALUE",
                   help="override a method config field (e.g. threshold=0.3) or a reconstruction "
                   "option (e.g. extraction=dense); repeatable")
    p.add_argument("--progress-lines", action="store_true",
                   help=f"print '{PROGRESS_PREFIX} <done> <total> <message>' lines on stderr")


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
    foreign = sorted(p.name for p in out.iterdir()
                     if p.name not in ours and not p.name.startswith(TMP_PREFIX)) if out.is_dir() else []
    if foreign:
        raise OutputError(out, f"holds files a training run did not write ({', '.join(foreign[:3])}"
                          f"{', ...' if len(foreign) > 3 else ''}); choose a new or empty --out")


def cmd_train(args: argparse.Namespace) -> int:
    from core.checkpoint import LAST, CheckpointError, load_checkpoint
    from core.registry import get_method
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
        fixed = sorted(k for k, v in train_opts.items()
                       if k not in RUNTIME_FIELDS and saved_train.get(k) != v)
        fixed += sorted(k for k, v in method_opts.items() if saved_method.get(k) != v)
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
        # Options named like trainer fields (lr, batch_size) set both, so the saved method config
        # tells the truth about the run.
        shared = {k: v for k, v in train_opts.items() if k in {f.name for f in dataclasses.fields(spec.config_cls)}}
        config = dataclasses.replace(spec.config_cls(), **method_opts, **shared)
        train = TrainConfig(**train_opts, out=str(out), progress_bar=bar)
        trainer = Trainer(spec, dataset, train, config, on_progress=progress)
    summary = trainer.fit()
    best = summary["best"]
    best_text = (
        f"best val {best['metric']} {best['value']:.4f} at iteration {best['iteration']}"
        if best["value"] is not None else "no validation split"
    )
    print(f"trained {spec.name} to iteration {summary['iterations']} "
          f"({summary['iterations_per_second']:.2f} it/s this session); {best_text}; "
          f"checkpoint {summary['checkpoint']}")
    return 0


def _load_for_inference(args: argparse.Namespace) -> tuple[Any, Any, Any, Any]:
    """(trained model, dataset, method-config, options) from --checkpoint/--dataset/--option."""
    import torch

    from core.trainer import load_trained

    if args.threads:
        torch.set_num_threads(args.threads)
    trained = load_trained(args.checkpoint, args.device, method=args.method)
    dataset = _open_dataset(args.dataset, trained.checkpoint.get("dataset", {}).get("root"),
                            args.command)
    config_over, option_over = split_options(args.option, trained.spec)
    config = dataclasses.replace(trained.config, **config_over)
    options = dataclasses.replace(trained.spec.options_cls(), **option_over)
    return trained, dataset, config, options


def _check_instances(instances: list[Any], preview_view: int | None = None) -> None:
    """Read each instance's point data and cameras now, so bad input fails before writing."""
    from core.data import load_shape
    from datagen.dataset import CAMERAS, DatasetError

    for inst in instances:
        load_shape(inst)
        views = inst.views()
        if preview_view is not None and views and preview_view >= len(views):
            raise DatasetError(inst.path(CAMERAS), f"has {len(views)} views; --preview-view "
                               f"{preview_view} does not exist (0 to {len(views) - 1})")


def bundle_targets(out: Path, dataset: Any, instances: list[Any], single: bool) -> list[Path]:
    """Where each instance's bundle goes, each checked now (before any work): a new or empty
    folder or a bundle of ours, outside the dataset, and (for several) inside ``out``."""
    from core.bundle import check_bundle_out
    from datagen.dataset import check_replaceable, resolve_inside

    if single:
        return [check_bundle_out(out, dataset)]
    check_replaceable(out, _anything, "folder of bundles", inputs=(dataset.root,))
    targets = [resolve_inside(out, inst.id, out, "bundle folder") for inst in instances]
    for target in targets:
        check_bundle_out(target, dataset)
    return targets


EVAL_KIND = "neural-scenes-evaluation"


def is_evaluation(out: Path) -> bool:
    """Whether ``out/metrics.json`` is an evaluation of ours (so eval may replace it)."""
    try:
        doc = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and (
        doc.get("kind") == EVAL_KIND or {"method", "split", "instances", "mean"} <= set(doc)
    )


def check_eval_out(out: Path, dataset: Any) -> None:
    """eval's --out: outside the dataset, not a file, and any metrics.md/metrics.json in it ours."""
    from datagen.dataset import OutputError, check_replaceable

    check_replaceable(out, _anything, "evaluation", inputs=(dataset.root,))
    present = [n for n in ("metrics.json", "metrics.md") if (out / n).exists()]
    if present and not is_evaluation(out):
        raise OutputError(out / present[0], "exists and is not an evaluation this command wrote; "
                          "refusing to replace it: choose another --out")


def _reconstruct_one(trained: Any, inst: Any, config: Any, options: Any, with_metrics: bool,
                     n_samples: int) -> tuple[Any, dict[str, Any]]:
    from core.bundle import reconstruction_metrics

    rec = trained.spec.reconstruct(trained.model, inst, config, options, trained.device)
    metrics = reconstruction_metrics(rec.mesh, inst, n_samples=n_samples) if with_metrics else {}
    return rec, metrics


def _bundle_for(trained: Any, dataset: Any, inst: Any, rec: Any, metrics: dict[str, Any],
                config: Any, options: Any, out: Path, preview_view: int = 0) -> Path:
    from core.bundle import write_bundle
    from core.registry import config_to_dict

    train_cfg = trained.checkpoint.get("train_config", {})
    return write_bundle(
        out,
        method=trained.spec.name,
        dataset=dataset,
        instance=inst,
        mesh=rec.mesh,
        metrics=metrics,
        config={"method": config_to_dict(config), "options": config_to_dict(options),
                "train": train_cfg},
        seed=train_cfg.get("seed"),
        extras=rec.extras,
        source={"checkpoint": str(Path(trained.path).resolve()),
                "checkpoint_iteration": int(trained.checkpoint["iteration"])},
        views=rec.views,
        preview_view=preview_view,
    )


def cmd_reconstruct(args: argparse.Namespace) -> int:
    trained, dataset, config, options = _load_for_inference(args)
    ids = args.instance if args.instance else dataset.split(args.split)
    instances = [dataset.instance(i) for i in ids]
    if not instances:
        raise CLIError(f"{dataset.root}: split {args.split!r} holds no instances")
    single = args.instance is not None and len(args.instance) == 1
    targets = bundle_targets(Path(args.out), dataset, instances, single)
    trained.spec.check_reconstruction(config, options)
    _check_instances(instances, args.preview_view)
    progress = progress_printer(args.progress_lines)
    for k, (inst, target) in enumerate(zip(instances, targets, strict=True)):
        rec, metrics = _reconstruct_one(trained, inst, config, options, not args.no_metrics,
                                        args.n_samples)
        _bundle_for(trained, dataset, inst, rec, metrics, config, options, target, args.preview_view)
        note = f" iou {metrics['iou']:.3f}" if "iou" in metrics else ""
        if progress:
            progress(k + 1, len(instances), f"reconstructed {inst.id}{note}")
        print(f"{inst.id}: {len(rec.mesh.faces)} faces{note} -> {target}")
    return 0


#: (key in the metrics dict, column title) of metrics.md.
EVAL_COLUMNS = (
    ("iou", "IoU"),
    ("chamfer_l1", "Chamfer-L1"),
    ("accuracy", "Accuracy"),
    ("completeness", "Completeness"),
    ("normal_consistency", "NC"),
    ("fscore@0.005", "F@0.5%"),
    ("fscore@0.01", "F@1%"),
    ("fscore@0.02", "F@2%"),
)


def _mean_of(rows: list[dict[str, Any]]) -> dict[str, float | None]:
    """Per-key mean of the numeric (not bool, not None) values of ``rows``."""
    import numpy as np

    keys = sorted({k for m in rows for k, v in m.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)})
    out: dict[str, float | None] = {}
    for key in keys:
        vals = [m[key] for m in rows
                if isinstance(m.get(key), (int, float)) and not isinstance(m.get(key), bool)]
        out[key] = float(np.mean(vals)) if vals else None
    return out


def summarise(per: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The eval summary: ``mean`` over the non-empty reconstructions, ``mean_penalised`` over all
    (an empty mesh counted at the worst-case values core.metrics gives it: distances sqrt(3),
    IoU, normal consistency and F-scores 0), and ``n_empty``. One empty mesh would otherwise
    dominate the Chamfer mean (sqrt(3) against a few hundredths), so the two are never mixed."""
    rows = list(per.values())
    kept = [m for m in rows if not m.get("empty_mesh")]
    return {"mean": _mean_of(kept), "mean_penalised": _mean_of(rows),
            "n_empty": len(rows) - len(kept), "n_instances": len(rows)}


def metrics_markdown(doc: dict[str, Any]) -> str:
    """metrics.md: one row per instance, the mean over non-empty meshes and the penalised mean."""
    def cell(v: Any) -> str:
        return "n/a" if v is None else f"{v:.4f}"

    head = "| instance | " + " | ".join(t for _, t in EVAL_COLUMNS) + " |"
    rule = "|---|" + "---:|" * len(EVAL_COLUMNS)
    rows = [
        f"| {iid}{' (empty)' if m.get('empty_mesh') else ''} | "
        + " | ".join(cell(m.get(k)) for k, _ in EVAL_COLUMNS) + " |"
        for iid, m in doc["instances"].items()
    ]
    n, n_empty = len(doc["instances"]), doc.get("n_empty", 0)
    means = doc.get("mean_penalised", doc["mean"])
    rows.append(f"| **mean** ({n - n_empty} non-empty) | "
                + " | ".join(cell(doc["mean"].get(k)) for k, _ in EVAL_COLUMNS) + " |")
    rows.append(f"| penalised mean (all {n}) | "
                + " | ".join(cell(means.get(k)) for k, _ in EVAL_COLUMNS) + " |")
    return "\n".join([
        f"# {doc['method']} on {doc['split']} ({n} instances, {n_empty} empty)",
        "",
        f"Checkpoint `{doc['checkpoint']}` (iteration {doc['checkpoint_iteration']}), dataset "
        f"`{doc['dataset']}`. Canonical object frame (longest side 1); Chamfer-L1 = (accuracy + "
        "completeness) / 2, not x10; F-score thresholds in that frame's units. The mean is over "
        "the non-empty reconstructions; the penalised mean counts each empty mesh at the worst "
        "values (accuracy and completeness sqrt(3), IoU, NC and F-scores 0), this project's "
        "convention.",
        "",
        head, rule, *rows, "",
    ])


def cmd_eval(args: argparse.Namespace) -> int:
    from core.bundle import json_safe
    from core.registry import config_to_dict
    from datagen.dataset import atomic_write_bytes
    from datagen.provenance import versions

    trained, dataset, config, options = _load_for_inference(args)
    instances = dataset.instances(args.split)
    if args.max_instances is not None:
        instances = instances[: args.max_instances]
    if not instances:
        raise CLIError(f"{dataset.root}: split {args.split!r} holds no instances")
    out = Path(args.out)
    check_eval_out(out, dataset)
    if args.bundles:
        bundle_targets(out / "bundles", dataset, instances, False)
    trained.spec.check_reconstruction(config, options)
    _check_instances(instances)
    progress = progress_printer(args.progress_lines)
    per: dict[str, dict[str, Any]] = {}
    for k, inst in enumerate(instances):
        t0 = time.perf_counter()
        rec, metrics = _reconstruct_one(trained, inst, config, options, True, args.n_samples)
        metrics["seconds"] = time.perf_counter() - t0
        metrics["faces"] = len(rec.mesh.faces)
        per[inst.id] = json_safe({**metrics, **{f"reconstruction_{k2}": v for k2, v in rec.extras.items()}})
        if args.bundles:
            _bundle_for(trained, dataset, inst, rec, metrics, config, options,
                        out / "bundles" / inst.class_name / inst.name)
        if progress:
            progress(k + 1, len(instances), f"evaluated {inst.id} iou {metrics['iou']:.3f}")
    summary = summarise(per)
    doc = {
        "kind": EVAL_KIND,
        "method": trained.spec.name,
        "checkpoint": str(Path(args.checkpoint).resolve()),
        "checkpoint_iteration": int(trained.checkpoint["iteration"]),
        "dataset": str(dataset.root.resolve()),
        "split": args.split,
        "config": {"method": config_to_dict(config), "options": config_to_dict(options)},
        "n_samples": args.n_samples,
        "instances": per,
        **summary,
        "versions": versions(),
    }
    doc = json_safe(doc)
    atomic_write_bytes(out / "metrics.md", metrics_markdown(doc).encode())
    atomic_write_bytes(out / "metrics.json", (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode())
    m = doc["mean"]

    def show(key: str) -> str:
        return "n/a" if m.get(key) is None else f"{m[key]:.4f}"

    print(f"{trained.spec.name} on {args.split} ({len(per)} instances, {doc['n_empty']} empty; "
          f"means over the non-empty): IoU {show('iou')}, "
          f"Chamfer-L1 {show('chamfer_l1')}, NC {show('normal_consistency')}, "
          f"F@1% {show('fscore@0.01')} -> {out / 'metrics.md'}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from core.bundle import write_textured_bundle
    from datagen.bundle import read_bundle

    bundle = read_bundle(args.bundle)
    dataset = _open_dataset(args.dataset, bundle.source.get("dataset"), "export")
    progress = progress_printer(args.progress_lines)
    result = write_textured_bundle(
        bundle, dataset, args.out, max_faces=args.max_faces, texture_size=args.texture_size,
        depth_tolerance_px=args.depth_tolerance, views=args.views, progress=progress,
        visibility=args.visibility,
    )
    print(f"textured {result['faces']} faces ({result['coverage'] * 100:.1f}% of texels seen) "
          f"in {result['seconds']['total']:.1f} s -> {args.out}")
    return 0


COMMANDS = {"train": cmd_train, "reconstruct": cmd_reconstruct, "eval": cmd_eval, "export": cmd_export}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 bad input or failed job, 2 usage)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from core.checkpoint import CheckpointError
    from core.device import DeviceError
    from core.registry import RegistryError
    from datagen.dataset import DatasetError

    errors: tuple[type[BaseException], ...] = (
        CLIError, DatasetError, CheckpointError, RegistryError, DeviceError,
    )
    try:
        methods = None
        if argv[:1] == ["train"]:
            from core.registry import available_methods

            methods = available_methods()
        args = build_parser(methods).parse_args(argv)
        return COMMANDS[args.command](args)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2), already printed
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except Exception as e:
        from core.trainer import TrainingError

        if isinstance(e, TrainingError):
            print(f"error: {e}", file=sys.stderr)
            return 1
        raise
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
