"""Reconstruction and evaluation loops: what ``python -m core reconstruct`` and ``eval`` run.

The CLI and the add-on's operators are thin callers of these functions. Every check that can
fail (inputs a method declares, output folders, settings) runs before the first reconstruction,
so bad input never leaves half an output.

- :func:`check_inputs`: read each instance's files that a method declares it reads
  (``MethodSpec.train_inputs`` / ``reconstruct_inputs``, names from ``core.registry.INPUTS``).
- :func:`mesh_scores`, :func:`image_scores`: the default ``MethodSpec.evaluate`` pieces.
- :func:`reconstruct_instances`: one bundle per instance.
- :func:`evaluate_instances`: metrics.json / metrics.md for a split (``summarise``,
  ``metrics_markdown``), optionally bundles too.

Metrics: mesh metrics are in the instance's canonical object frame (longest side 1), as in the
ONet/ConvONet evaluation; image metrics compare a rendered view with the ground-truth view
composited on white (PSNR in dB, SSIM with scikit-image's defaults).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.data import load_points
from datagen.dataset import CAMERAS, Dataset, DatasetError, Instance

ProgressFn = Callable[[int, int, str], None]

EVAL_KIND = "neural-scenes-evaluation"


# ----------------------------------------------------------------------------------------------
# Inputs


def _check_views(instance: Instance) -> None:
    views = instance.views()
    if not views:
        raise DatasetError(instance.path(CAMERAS), "has no views")
    for i, v in enumerate(views):
        if v.rgb is None:
            raise DatasetError(instance.path(CAMERAS), f"views[{i}] has no rgb image")
        if not instance.path(v.rgb).is_file():
            raise DatasetError(instance.path(v.rgb), f"file is missing (views[{i}].rgb)")


_READERS: dict[str, Callable[[Instance], Any]] = {
    "points": load_points,
    "pointcloud": lambda inst: inst.load_pointcloud(),
    "views": _check_views,
    "mesh": lambda inst: inst.load_mesh(),
}


def check_inputs(instances: Sequence[Instance], inputs: Sequence[str], what: str = "") -> None:
    """Read every file of ``inputs`` for each instance now; :class:`DatasetError` naming the
    first missing or malformed file (``what``: the method and stage, for the message)."""
    for inst in instances:
        for name in inputs:
            try:
                _READERS[name](inst)
            except DatasetError as e:
                if what and e.problem.startswith("file is missing"):
                    raise DatasetError(e.path, f"{e.problem}; {what} reads {name}") from None
                raise


# ----------------------------------------------------------------------------------------------
# Scores


def mesh_scores(
    mesh: Any, instance: Instance, n_samples: int = 100_000, seed: int = 0
) -> dict[str, Any]:
    """Chamfer-L1 (accuracy, completeness), normal consistency and F-scores of a canonical-frame
    mesh against the instance's pointcloud.npz, and IoU against its points.npz when it has one."""
    from core.metrics import mesh_iou, mesh_metrics

    cloud = instance.load_pointcloud()
    out: dict[str, Any] = {}
    if instance.has("points.npz"):
        pts = instance.load_points()
        out["iou"] = float(mesh_iou(mesh, pts.points, pts.occupancies))
    out.update(mesh_metrics(mesh, cloud.points, cloud.normals, n_samples=n_samples, seed=seed))
    return out


def image_scores(views: dict[str, Any], instance: Instance) -> dict[str, Any]:
    """Mean PSNR and SSIM of rendered views against the ground truth. ``views`` maps a view
    index of the instance ("3" or "000003") to an (H, W, 3) float image in [0, 1]; the truth is
    that view's RGBA composited on white (as the training data is)."""
    from core.metrics import psnr, ssim
    from datagen.dataset import composite

    n = len(instance.views())
    scores: list[tuple[float, float]] = []
    for name, img in views.items():
        if not name.isdigit() or not 0 <= int(name) < n:
            continue
        gt = composite(instance.load_rgba(int(name)))
        img = np.asarray(img, dtype=np.float64)
        if img.shape != gt.shape:
            raise ValueError(f"rendered view {name} is {img.shape}, the ground truth {gt.shape}")
        scores.append((psnr(img, gt), ssim(img, gt)))
    if not scores:
        raise ValueError(
            f"{instance.id}: no rendered view is named after a view index (0 to {n - 1})"
        )
    return {
        "psnr": float(np.mean([s[0] for s in scores])),
        "ssim": float(np.mean([s[1] for s in scores])),
        "views_scored": len(scores),
    }


# ----------------------------------------------------------------------------------------------
# Reconstruction


def reconstruct_one(
    trained: Any,
    instance: Instance,
    config: Any,
    options: Any,
    *,
    with_metrics: bool = True,
    n_samples: int = 100_000,
) -> tuple[Any, dict[str, Any]]:
    """(Reconstruction, metrics) of one instance with a loaded model (``core.trainer.TrainedModel``)."""
    spec = trained.spec
    rec = spec.reconstruct(trained.model, instance, config, options, trained.device)
    if "mesh" in spec.produces and rec.mesh is None:
        raise ValueError(
            f"method {spec.name!r} produces a mesh but returned none for {instance.id}"
        )
    # A point-cloud instance (a user's cloud) has no ground truth to score against.
    scored = with_metrics and not instance.is_point_cloud()
    metrics = spec.evaluate(instance, rec, n_samples) if scored else {}
    return rec, metrics


def bundle_for(
    trained: Any,
    dataset: Dataset,
    instance: Instance,
    rec: Any,
    metrics: dict[str, Any],
    config: Any,
    options: Any,
    out: Path,
    preview_view: int = 0,
    source: dict[str, Any] | None = None,
) -> Path:
    """Write one reconstruction bundle (``core.bundle.write_bundle``) with full provenance;
    ``source`` adds to (or replaces) its source record (:func:`core.cloud_input.source_record`)."""
    from core.bundle import write_bundle
    from core.registry import config_to_dict

    train_cfg = trained.checkpoint.get("train_config", {})
    return write_bundle(
        out,
        method=trained.spec.name,
        dataset=dataset,
        instance=instance,
        mesh=rec.mesh,
        metrics=metrics,
        config={
            "method": config_to_dict(config),
            "options": config_to_dict(options),
            "train": train_cfg,
        },
        seed=train_cfg.get("seed"),
        extras=rec.extras,
        source={
            "checkpoint": None if trained.path is None else str(Path(trained.path).resolve()),
            "checkpoint_iteration": int(trained.checkpoint["iteration"]),
            **(source or {}),
        },
        views=rec.views,
        preview_view=preview_view,
    )


def bundle_targets(
    out: Path, dataset: Dataset, instances: Sequence[Instance], single: bool
) -> list[Path]:
    """Where each instance's bundle goes, each checked now: a new or empty folder or a bundle of
    ours, outside the dataset, and (for several instances) ``OUT/<class>/<instance>``."""
    from core.bundle import check_bundle_out
    from datagen.dataset import check_replaceable, resolve_inside

    if single:
        return [check_bundle_out(out, dataset)]
    check_replaceable(out, lambda _: True, "folder of bundles", inputs=(dataset.root,))
    targets = [resolve_inside(out, inst.id, out, "bundle folder") for inst in instances]
    for target in targets:
        check_bundle_out(target, dataset)
    return targets


def prepare(
    trained: Any,
    instances: Sequence[Instance],
    config: Any,
    options: Any,
    preview_view: int | None = None,
) -> None:
    """Every check before reconstructing ``instances``: the method's settings, the inputs it
    declares, and that ``preview_view`` exists."""
    spec = trained.spec
    spec.check_reconstruction(config, options)
    check_inputs(instances, spec.reconstruct_inputs, f"{spec.name} reconstruct")
    for inst in instances:
        inst.frame()  # a canonical frame (loc, scale) to place the result in the world
        views = inst.views()
        if preview_view is not None and views and preview_view >= len(views):
            raise DatasetError(
                inst.path(CAMERAS),
                f"has {len(views)} views; --preview-view "
                f"{preview_view} does not exist (0 to {len(views) - 1})",
            )


def reconstruct_instances(
    trained: Any,
    dataset: Dataset,
    instances: Sequence[Instance],
    targets: Sequence[Path],
    config: Any,
    options: Any,
    *,
    with_metrics: bool = True,
    n_samples: int = 100_000,
    preview_view: int = 0,
    progress: ProgressFn | None = None,
    report: Callable[[str], None] | None = None,
    source: dict[str, Any] | None = None,
) -> list[tuple[Path, dict[str, Any]]]:
    """Reconstruct each instance into its bundle folder (checked with :func:`bundle_targets` and
    :func:`prepare` by the caller); returns (bundle, metrics) per instance. ``source``: added to
    every bundle's source record."""
    written = []
    for k, (inst, target) in enumerate(zip(instances, targets, strict=True)):
        rec, metrics = reconstruct_one(
            trained, inst, config, options, with_metrics=with_metrics, n_samples=n_samples
        )
        bundle_for(
            trained, dataset, inst, rec, metrics, config, options, target, preview_view, source
        )
        note = "".join(f" {k2} {metrics[k2]:.3f}" for k2 in ("iou", "psnr") if k2 in metrics)
        if progress:
            progress(k + 1, len(instances), f"reconstructed {inst.id}{note}")
        if report:
            what = (
                f"{len(rec.mesh.faces)} faces"
                if rec.mesh is not None
                else f"{len(rec.views)} views"
            )
            report(f"{inst.id}: {what}{note} -> {target}")
        written.append((target, metrics))
    return written


# ----------------------------------------------------------------------------------------------
# Evaluation


#: (key in the metrics dict, column title) of metrics.md, per thing a method produces.
MESH_COLUMNS = (
    ("iou", "IoU"),
    ("chamfer_l1", "Chamfer-L1"),
    ("accuracy", "Accuracy"),
    ("completeness", "Completeness"),
    ("normal_consistency", "NC"),
    ("fscore@0.005", "F@0.5%"),
    ("fscore@0.01", "F@1%"),
    ("fscore@0.02", "F@2%"),
)
IMAGE_COLUMNS = (("psnr", "PSNR (dB)"), ("ssim", "SSIM"))
#: Image baselines a method may score beside its renders (SRN: the paper's table), shown when
#: the evaluation has them.
BASELINE_COLUMNS = (
    ("psnr_mean_colour", "PSNR mean colour"),
    ("ssim_mean_colour", "SSIM mean colour"),
    ("psnr_nearest_view", "PSNR nearest view"),
    ("ssim_nearest_view", "SSIM nearest view"),
)
#: Metrics of rendered images (averaged over every instance, empty mesh or not).
IMAGE_KEYS = ("psnr", "ssim", "views_scored", *(k for k, _ in BASELINE_COLUMNS))


def eval_columns(produces: Sequence[str]) -> tuple[tuple[str, str], ...]:
    return (MESH_COLUMNS if "mesh" in produces else ()) + (
        IMAGE_COLUMNS if "images" in produces else ()
    )


def is_evaluation(out: Path) -> bool:
    """Whether ``out/metrics.json`` is an evaluation of ours (so eval may replace it)."""
    try:
        doc = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and (
        doc.get("kind") == EVAL_KIND or {"method", "split", "instances", "mean"} <= set(doc)
    )


def check_eval_out(out: Path, dataset: Dataset) -> None:
    """eval's output folder: outside the dataset, not a file, and any metrics.md/metrics.json
    in it ours (:class:`datagen.dataset.OutputError` otherwise)."""
    from datagen.dataset import OutputError, check_replaceable

    check_replaceable(out, lambda _: True, "evaluation", inputs=(dataset.root,))
    present = [n for n in ("metrics.json", "metrics.md") if (out / n).exists()]
    if present and not is_evaluation(out):
        raise OutputError(
            out / present[0],
            "exists and is not an evaluation this command wrote; "
            "refusing to replace it: choose another --out",
        )


def _mean_of(rows: list[dict[str, Any]]) -> dict[str, float | None]:
    """Per-key mean of the numeric (not bool, not None) values of ``rows``."""
    keys = sorted(
        {
            k
            for m in rows
            for k, v in m.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)
        }
    )
    out: dict[str, float | None] = {}
    for key in keys:
        vals = [
            m[key]
            for m in rows
            if isinstance(m.get(key), (int, float)) and not isinstance(m.get(key), bool)
        ]
        out[key] = float(np.mean(vals)) if vals else None
    return out


def summarise(per: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The eval summary: ``mean`` over the non-empty reconstructions, ``mean_penalised`` over all
    (an empty mesh counted at the worst-case values core.metrics gives it: distances sqrt(3),
    IoU, normal consistency and F-scores 0), ``n_empty``, and ``per_class`` (the class of
    ``<class>/<instance>``: its non-empty mean with its n_instances and n_empty). One empty mesh would otherwise
    dominate the Chamfer mean (sqrt(3) against a few hundredths), so the two are never mixed."""
    rows = list(per.values())
    kept = [m for m in rows if not m.get("empty_mesh")]

    def mean(members: list[dict[str, Any]], nonempty: list[dict[str, Any]]) -> dict[str, Any]:
        # An empty mesh says nothing about rendered images: image metrics average every row.
        images = {k: v for k, v in _mean_of(members).items() if k in IMAGE_KEYS}
        return {**_mean_of(nonempty), **images}

    classes: dict[str, list[dict[str, Any]]] = {}
    for iid, m in per.items():
        classes.setdefault(iid.split("/", 1)[0], []).append(m)
    per_class = {}
    for cls, members in sorted(classes.items()):
        nonempty = [m for m in members if not m.get("empty_mesh")]
        per_class[cls] = {
            **mean(members, nonempty),
            "n_instances": len(members),
            "n_empty": len(members) - len(nonempty),
        }
    return {
        "mean": mean(rows, kept),
        "mean_penalised": _mean_of(rows),
        "n_empty": len(rows) - len(kept),
        "n_instances": len(rows),
        "per_class": per_class,
    }


def metrics_markdown(doc: dict[str, Any]) -> str:
    """metrics.md: one row per instance, the mean over non-empty meshes and the penalised mean."""

    def cell(v: Any) -> str:
        return "n/a" if v is None else f"{v:.4f}"

    columns = eval_columns(doc.get("produces", ("mesh",)))
    columns += tuple(c for c in BASELINE_COLUMNS if c[0] in doc.get("mean", {}))
    head = "| instance | " + " | ".join(t for _, t in columns) + " |"
    rule = "|---|" + "---:|" * len(columns)
    rows = [
        f"| {iid}{' (empty)' if m.get('empty_mesh') else ''} | "
        + " | ".join(cell(m.get(k)) for k, _ in columns)
        + " |"
        for iid, m in doc["instances"].items()
    ]
    n, n_empty = len(doc["instances"]), doc.get("n_empty", 0)
    means = doc.get("mean_penalised", doc["mean"])
    rows.append(
        f"| **mean** ({n - n_empty} non-empty) | "
        + " | ".join(cell(doc["mean"].get(k)) for k, _ in columns)
        + " |"
    )
    if n_empty or "mesh" in doc.get("produces", ("mesh",)):
        rows.append(
            f"| penalised mean (all {n}) | "
            + " | ".join(cell(means.get(k)) for k, _ in columns)
            + " |"
        )
    per_class = doc.get("per_class") or {}
    class_rows = []
    if len(per_class) > 1:
        class_rows = [
            "",
            "Per class (means over each class's non-empty reconstructions):",
            "",
            "| class | " + " | ".join(t for _, t in columns) + " |",
            rule,
            *(
                f"| {cls} ({row.get('n_instances', 0) - row.get('n_empty', 0)} non-empty) | "
                + " | ".join(cell(row.get(k)) for k, _ in columns)
                + " |"
                for cls, row in per_class.items()
            ),
        ]
    notes = []
    if "mesh" in doc.get("produces", ("mesh",)):
        notes.append(
            "Canonical object frame (longest side 1); Chamfer-L1 = (accuracy + completeness) / 2, "
            "not x10; F-score thresholds in that frame's units. The mean is over the non-empty "
            "reconstructions; the penalised mean counts each empty mesh at the worst values "
            "(accuracy and completeness sqrt(3), IoU, NC and F-scores 0), this project's convention."
        )
    if "images" in doc.get("produces", ()):
        notes.append("PSNR and SSIM against the held-out ground-truth views composited on white.")
    return "\n".join(
        [
            f"# {doc['method']} on {doc['split']} ({n} instances, {n_empty} empty)",
            "",
            f"Checkpoint `{doc['checkpoint']}` (iteration {doc['checkpoint_iteration']}), dataset "
            f"`{doc['dataset']}`. " + " ".join(notes),
            "",
            head,
            rule,
            *rows,
            *class_rows,
            "",
        ]
    )


def evaluate_instances(
    trained: Any,
    dataset: Dataset,
    instances: Sequence[Instance],
    split: str,
    config: Any,
    options: Any,
    out: Path,
    *,
    n_samples: int = 100_000,
    bundles: bool = False,
    checkpoint: str | Path | None = None,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Reconstruct and score every instance, write ``out/metrics.json`` and ``out/metrics.md``
    (and, with ``bundles``, ``out/bundles/<class>/<instance>``); returns the metrics document.
    Checks (output folders, settings, inputs) run before the first reconstruction."""
    from core.bundle import json_safe
    from core.registry import config_to_dict
    from datagen.dataset import atomic_write_bytes
    from datagen.provenance import versions

    spec = trained.spec
    check_eval_out(out, dataset)
    targets = bundle_targets(out / "bundles", dataset, instances, False) if bundles else None
    prepare(trained, instances, config, options)
    per: dict[str, dict[str, Any]] = {}
    for k, inst in enumerate(instances):
        t0 = time.perf_counter()
        rec, metrics = reconstruct_one(trained, inst, config, options, n_samples=n_samples)
        metrics["seconds"] = time.perf_counter() - t0
        if rec.mesh is not None:
            metrics["faces"] = len(rec.mesh.faces)
        per[inst.id] = json_safe(
            {**metrics, **{f"reconstruction_{k2}": v for k2, v in rec.extras.items()}}
        )
        if targets is not None:
            bundle_for(trained, dataset, inst, rec, metrics, config, options, targets[k])
        if progress:
            note = "".join(f" {k2} {metrics[k2]:.3f}" for k2 in ("iou", "psnr") if k2 in metrics)
            progress(k + 1, len(instances), f"evaluated {inst.id}{note}")
    doc = json_safe(
        {
            "kind": EVAL_KIND,
            "method": spec.name,
            "produces": list(spec.produces),
            "checkpoint": (
                None
                if (checkpoint or trained.path) is None
                else str(Path(checkpoint or trained.path).resolve())
            ),
            "checkpoint_iteration": int(trained.checkpoint["iteration"]),
            "dataset": str(dataset.root.resolve()),
            "split": split,
            "config": {"method": config_to_dict(config), "options": config_to_dict(options)},
            "n_samples": n_samples,
            "instances": per,
            **summarise(per),
            "versions": versions(),
        }
    )
    atomic_write_bytes(out / "metrics.md", metrics_markdown(doc).encode())
    atomic_write_bytes(
        out / "metrics.json", (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode()
    )
    return doc
