"""Exporters: read the project's dataset (only through :mod:`..dataset`), write another method's
layout. Documented in ``docs/EXPORTERS.md``.

Usage::

    from datagen.exporters import export
    export("out/chairs", "nerf", "out/chairs-nerf")                   # every complete instance
    export("out/chairs", "onet", "out/chairs-onet", up_axis="y", float16=True)
    export("out/chairs", "srn", "out/chairs-srn", split="test")

Formats (:data:`FORMATS`): ``nerf`` (NeRF synthetic + nerfstudio), ``srn`` (Scene Representation
Networks), ``onet`` (Occupancy Networks / ConvONet), ``idr`` (IDR / NeuS ``cameras.npz``).

Every export is atomic: it is built in a temporary sibling of ``out`` and renamed into place only
once complete, so a failure (a dataset file that fails validation raises
:class:`~datagen.dataset.DatasetError` naming it; a dataset the format cannot express raises
:class:`ExportError`) leaves no output behind. An existing non-empty ``out`` is refused unless
``overwrite=True``, and then only when it is one of our exports (it holds the sidecar): a
user's folder is never replaced. The new export replaces the old one only once complete.
Each export also writes ``neural_scenes_export.json`` at its root: source, options, conversions.
"""

from __future__ import annotations

import inspect
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..dataset import (
    SPLITS,
    Dataset,
    DatasetError,
    OutputError,
    atomic_instance_dir,
    check_replaceable,
)
from . import idr, nerf, onet, srn
from ._common import UP_AXES, Z_UP_TO_Y_UP, ExportError, up_axis_rotation

#: Format name -> writer ``write(dataset, dest, *, split, rotation, **options) -> info``.
FORMATS: dict[str, Callable[..., dict[str, Any]]] = {
    "nerf": nerf.write,
    "srn": srn.write,
    "onet": onet.write,
    "idr": idr.write,
}

SIDECAR = "neural_scenes_export.json"


def is_export(path: Path) -> bool:
    """Whether ``path`` is an export this module wrote (it holds our :data:`SIDECAR`)."""
    try:
        doc = json.loads((path / SIDECAR).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") in FORMATS


def _check_out(out: Path, root: Path, overwrite: bool) -> None:
    """Refuse an ``out`` that is, holds or lies inside the dataset, is a file, or is a non-empty
    folder that is not one of our exports; an export of ours needs ``overwrite``."""
    check_replaceable(out, is_export, "dataset export", inputs=(root,))
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputError(
            out, "holds an earlier export (overwrite=True, or --overwrite, replaces it)"
        )


def export(
    dataset_root: str | os.PathLike[str],
    fmt: str,
    out: str | os.PathLike[str],
    *,
    split: str | None = None,
    up_axis: str = "z",
    overwrite: bool = False,
    **options: Any,
) -> Path:
    """Export the dataset at ``dataset_root`` to ``out`` in format ``fmt``; returns ``out``.

    split: None for every complete instance, or ``"train"``/``"val"``/``"test"`` for the instances
        the dataset's ``splits/<split>.lst`` lists.
    up_axis: ``"z"`` keeps the project's +Z-up world; ``"y"`` rotates the world (cameras, points,
        normals, meshes) by :data:`Z_UP_TO_Y_UP`, (x, y, z) -> (x, z, -y), e.g. for ONet-family code
        written for ShapeNet's +Y up.
    overwrite: replace a non-empty ``out`` (only once the new export is complete).
    options: per format, see the writer's docstring (``nerf.write``, ``srn.write``, ...); an
        unknown option raises TypeError before anything is written.

    Raises DatasetError (a dataset file is missing or invalid; the message starts with its path),
    ExportError (the format cannot express this dataset), OutputError (``out`` is a file, is or
    holds or lies inside the dataset, or is a non-empty folder that is not one of our exports; an
    export of ours is replaced only with ``overwrite``), ValueError.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; known: {sorted(FORMATS)}")
    if split is not None and split not in SPLITS:
        raise ValueError(f"split must be None or one of {SPLITS}, got {split!r}")
    rotation = up_axis_rotation(up_axis)
    writer = FORMATS[fmt]
    _check_options(writer, options)
    out = Path(out)
    ds = Dataset(dataset_root)
    _check_out(out, ds.root, overwrite)
    with atomic_instance_dir(out, is_export, "dataset export") as tmp:
        info = writer(ds, tmp, split=split, rotation=rotation, **options)
        sidecar = {
            "format": fmt,
            "source": {
                "dataset": str(ds.root.resolve()),
                "generator": ds.manifest.get("generator"),
                "seed": ds.seed,
                "conventions": ds.manifest["conventions"],
            },
            "split": split,
            "up_axis": up_axis,
            "options": dict(options),
            **info,
        }
        (tmp / SIDECAR).write_text(json.dumps(sidecar, indent=2, default=str) + "\n")
    return out


class UnknownOptionError(TypeError):
    """An option the format's writer does not take (raised before anything is read or written)."""


def _check_options(writer: Callable[..., Any], options: dict[str, Any]) -> None:
    params = inspect.signature(writer).parameters
    unknown = sorted(set(options) - (set(params) - {"ds", "dest", "split", "rotation"}))
    if unknown:
        allowed = sorted(set(params) - {"ds", "dest", "split", "rotation"})
        raise UnknownOptionError(f"unknown option(s) {unknown} for this format; it takes {allowed}")


__all__ = [
    "FORMATS",
    "SIDECAR",
    "UP_AXES",
    "Z_UP_TO_Y_UP",
    "DatasetError",
    "ExportError",
    "OutputError",
    "UnknownOptionError",
    "export",
    "is_export",
]
