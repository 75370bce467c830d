"""The reconstruction bundle: written by ``core``, imported by the Blender add-on.

Layout (``docs/DATASET_FORMAT.md``)::

    <bundle>/
      bundle.json    format_version, kind, method, source (dataset, instance), config, metrics,
                     files, conventions, frame, versions, seed
      mesh.ply       the reconstruction in the WORLD frame (metres), the frame of cameras.json
      mesh.glb       optional textured mesh (with texture.png / mesh.obj + mesh.mtl)
      cameras.json   the source views, the dataset's schema (:func:`datagen.dataset.write_cameras`)
      views/         optional rendered novel views
      preview.png

One implementation, bpy-free and torch-free, for both sides.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import conventions as cv
from .dataset import (
    DatasetError,
    View,
    _require,
    atomic_write_json,
    check_conventions,
    read_cameras,
    read_json,
    resolve_inside,
)

BUNDLE = "bundle.json"
BUNDLE_FORMAT_VERSION = 1
SUPPORTED_BUNDLE_VERSIONS = (1,)
KIND = "neural-scenes-reconstruction"


@dataclass
class Bundle:
    """A parsed, validated bundle. Paths in ``files`` are relative to ``root``."""

    root: Path
    method: str
    files: dict[str, str]
    source: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    doc: dict[str, Any] = field(default_factory=dict)
    _views: list[View] | None = field(default=None, repr=False, compare=False)

    def file(self, key: str) -> Path | None:
        rel = self.files.get(key)
        return (
            None
            if rel is None
            else resolve_inside(self.root, rel, self.root / BUNDLE, f"files[{key!r}]")
        )

    @property
    def mesh_path(self) -> Path | None:
        """The reconstruction's mesh, or None for a bundle of a method that renders images only."""
        return self.file("mesh")

    def view_images(self) -> dict[str, Path]:
        """Rendered views, name -> file (``files`` keys ``view_<name>``)."""
        return {
            k[len("view_") :]: self.root / rel
            for k, rel in self.files.items()
            if k.startswith("view_")
        }

    def views(self) -> list[View]:
        """The source views (cameras.json), read once: reading validates every pose."""
        if self._views is None:
            path = self.file("cameras")
            self._views = [] if path is None else read_cameras(path)
        return list(self._views)


def bundle_json(
    *,
    method: str,
    files: dict[str, str],
    source: dict[str, Any],
    config: dict[str, Any],
    metrics: dict[str, Any],
    versions: dict[str, Any],
    seed: int | None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    doc = {
        "format_version": BUNDLE_FORMAT_VERSION,
        "kind": KIND,
        "method": method,
        "source": source,
        "config": config,
        "metrics": metrics,
        "files": files,
        "frame": "world",
        "conventions": dict(cv.CONVENTIONS),
        "versions": versions,
        "seed": seed,
    }
    if extra:
        doc.update(extra)
    return doc


def write_bundle_json(root: str | os.PathLike[str], doc: dict[str, Any]) -> None:
    """Write ``bundle.json`` last (atomically), after every file it lists exists."""
    root = Path(root)
    for key, rel in doc["files"].items():
        if not (root / rel).is_file():
            raise FileNotFoundError(f"{root / rel}: bundle file {key!r} was not written")
    atomic_write_json(root / BUNDLE, doc)


def is_bundle_dir(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a folder holding a ``bundle.json`` of ours (kind
    :data:`KIND`): the only kind of folder ``core reconstruct``/``export`` may replace."""
    try:
        doc = read_json(Path(path) / BUNDLE)
    except DatasetError:
        return False
    return isinstance(doc, dict) and doc.get("kind") == KIND


def read_bundle(root: str | os.PathLike[str]) -> Bundle:
    """Read and validate a bundle directory (or a path to its ``bundle.json``)."""
    root = Path(root)
    if root.name == BUNDLE:
        root = root.parent
    path = root / BUNDLE
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise DatasetError(path, "top level must be a JSON object")
    if doc.get("kind") != KIND:
        raise DatasetError(path, f"kind must be {KIND!r}, got {doc.get('kind')!r}")
    version = _require(doc, "format_version", int, path)
    if version not in SUPPORTED_BUNDLE_VERSIONS:
        raise DatasetError(
            path,
            f"format_version {version} is not supported (this reader knows {SUPPORTED_BUNDLE_VERSIONS})",
        )
    method = _require(doc, "method", str, path)
    files = _require(doc, "files", dict, path)
    if "mesh" not in files and not any(k.startswith("view_") for k in files):
        raise DatasetError(path, "files must name a 'mesh' or rendered views ('view_<name>')")
    for key, rel in files.items():
        if not isinstance(rel, str):
            raise DatasetError(path, f"files[{key!r}] must be a relative path inside the bundle")
        resolve_inside(root, rel, path, f"files[{key!r}]")
        if not (root / rel).is_file():
            raise DatasetError(
                root / rel, f"file is missing (listed as files[{key!r}] in {BUNDLE})"
            )
    if doc.get("frame", "world") != "world":
        raise DatasetError(path, f"frame {doc.get('frame')!r} is not supported (expected 'world')")
    check_conventions(doc, path)
    bundle = Bundle(
        root=root,
        method=method,
        files=dict(files),
        source=doc.get("source", {}),
        config=doc.get("config", {}),
        metrics=doc.get("metrics", {}),
        doc=doc,
    )
    bundle.views()  # validate cameras.json now, so a bad bundle fails before anything is imported
    return bundle
