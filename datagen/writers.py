"""The one writer of a dataset instance, used by the renderer (``datagen.blender.render``) and by
the Blender add-on's "render selection" (in Blender's own Python): numpy and the standard library
only, every file through :mod:`datagen.dataset` and the encoders of :mod:`datagen.encode`.

Usage::

    with new_instance(dataset_root / "chair" / "000007") as w:   # atomic_instance_dir
        w.write_params({...})
        w.write_mesh(canonical_vertices, faces)
        w.write_pointcloud(ds.PointCloud(points, normals, loc, scale))
        w.write_points(ds.Points(...))                          # optional (needs a watertight mesh)
        for i, view in enumerate(views):
            w.write_view(w.view(i, K, c2w, W, H, near, far), rgba=..., depth=..., normal=...)
        record = w.finish(seed=7)       # cameras.json last; the manifest record

or ``InstanceWriter(tmp)`` on a folder the caller renames into place itself (the render pipeline
hands the renderer its ``atomic_instance_dir`` temporary).

What an instance holds (``docs/DATASET_FORMAT.md``): ``params.json``, ``mesh.ply`` (canonical
frame), ``cameras.json`` and at least one of ``pointcloud.npz`` / ``points.npz`` (they carry
``loc``/``scale``; both present must agree); per view optionally ``rgb/``, ``depth/``,
``normal/``. :meth:`InstanceWriter.finish` refuses an instance without them, before the folder
can be renamed into place.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from . import dataset as ds
from .encode import png_header
from .manifest import directory_sha256


def instance_sha256(root: str | os.PathLike[str]) -> dict[str, str]:
    """sha256 of every file under ``root`` keyed by its relative path with forward slashes
    (``"params.json"``, ``"rgb/000000.png"``, ...): the manifest record's ``sha256`` block,
    :func:`datagen.manifest.directory_sha256` (what a render run also uses to rebuild a record)."""
    return directory_sha256(Path(root))


def view_files(
    i: int, *, rgb: bool = True, depth: bool = True, normal: bool = True
) -> dict[str, str | None]:
    """The relative file names of view ``i`` (``rgb/000007.png``, ...; None for those left out)."""
    name = f"{int(i):06d}"
    return {
        "rgb": f"rgb/{name}.png" if rgb else None,
        "depth": f"depth/{name}.exr" if depth else None,
        "normal": f"normal/{name}.exr" if normal else None,
    }


class InstanceWriter:
    """Writes one instance's files into ``root`` (an existing or new, normally temporary, folder).

    Each ``write_*`` writes one file (atomically); :meth:`finish` writes ``cameras.json`` from the
    views added, checks the instance is complete and returns its manifest record.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.views: list[ds.View] = []
        self.written: set[str] = set()
        self.frames: dict[str, tuple[np.ndarray, float]] = {}
        self.record: dict[str, Any] | None = None
        self.source: Any = None  # params.json "source"

    def path(self, relative: str) -> Path:
        """Where the instance's file ``relative`` goes (e.g. for a renderer that writes it)."""
        return ds.resolve_inside(self.root, relative, self.root, "file")

    # -- instance files ---------------------------------------------------------------------

    def write_params(self, params: dict[str, Any]) -> None:
        """``params.json``: everything that made the instance (settings, seed, versions, ...).
        Strict JSON: NaN or infinity is an error, not a non-standard token."""
        text = json.dumps(params, indent=2, sort_keys=True, allow_nan=False) + "\n"
        ds.atomic_write_bytes(self.path(ds.PARAMS), text.encode())
        self.written.add(ds.PARAMS)
        self.source = params.get("source")

    def write_mesh(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        """``mesh.ply``: the instance's triangles in its canonical frame."""
        ds.write_mesh(self.path(ds.MESH), vertices, faces)
        self.written.add(ds.MESH)

    def write_points(self, points: ds.Points) -> None:
        """``points.npz``: occupancy samples (only for a watertight mesh)."""
        self._frame(ds.POINTS, points.loc, points.scale)
        ds.write_points(self.path(ds.POINTS), points)
        self.written.add(ds.POINTS)

    def write_pointcloud(self, pointcloud: ds.PointCloud) -> None:
        """``pointcloud.npz``: surface samples with outward normals."""
        self._frame(ds.POINTCLOUD, pointcloud.loc, pointcloud.scale)
        ds.write_pointcloud(self.path(ds.POINTCLOUD), pointcloud)
        self.written.add(ds.POINTCLOUD)

    def _frame(self, name: str, loc: Any, scale: float) -> None:
        loc32 = np.asarray(loc, dtype=np.float32).reshape(3)
        frame = (loc32, float(np.float32(scale)))
        if not (np.all(np.isfinite(loc32)) and np.isfinite(frame[1]) and frame[1] > 0):
            raise ValueError(
                f"{name}: loc must be 3 finite numbers and scale one positive, got {loc}, {scale}"
            )
        for other, (loc2, scale2) in self.frames.items():
            if other != name and (not np.array_equal(loc2, loc32) or scale2 != frame[1]):
                raise ValueError(
                    f"{name}: loc/scale {loc32.tolist()}, {frame[1]} differ from {other}'s {loc2.tolist()}, {scale2}"
                )
        self.frames[name] = frame

    # -- views --------------------------------------------------------------------------------

    @staticmethod
    def view(
        i: int,
        K: np.ndarray,
        c2w: np.ndarray,
        width: int,
        height: int,
        near: float = 0.0,
        far: float = 0.0,
        *,
        rgb: bool = True,
        depth: bool = True,
        normal: bool = True,
    ) -> ds.View:
        """A :class:`datagen.dataset.View` for view ``i`` with the standard file names."""
        return ds.View(K=np.asarray(K, dtype=np.float64), c2w=np.asarray(c2w, dtype=np.float64), width=int(width),
                       height=int(height), near=float(near), far=float(far),
                       **view_files(i, rgb=rgb, depth=depth, normal=normal))  # fmt: skip

    def write_view(
        self,
        view: ds.View,
        *,
        rgba: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        normal: np.ndarray | None = None,
    ) -> ds.View:
        """Add ``view`` and write the images it names: ``rgba`` (H, W, 4) uint8 straight-alpha
        sRGB, ``depth`` (H, W) planar metres, ``normal`` (H, W, 3) world frame. A file the view
        names but that is not given must be there already (an RGB image Blender rendered into
        ``self.path(view.rgb)``); it is checked: an RGBA 8-bit PNG of the view's size."""
        shape = (view.height, view.width)
        for key, array, dims in (
            ("rgb", rgba, (4,)),
            ("depth", depth, ()),
            ("normal", normal, (3,)),
        ):
            rel = getattr(view, key)
            if array is not None and rel is None:
                raise ValueError(
                    f"view {len(self.views)}: a {key} image was given but the view names no {key} file"
                )
            if rel is None:
                continue
            path = self.path(rel)
            if array is not None:
                if np.shape(array) != shape + dims:
                    raise ValueError(
                        f"{path}: {key} image is {np.shape(array)}, the view is {shape + dims}"
                    )
                {"rgb": ds.write_rgba, "depth": ds.write_depth, "normal": ds.write_normal}[key](
                    path, array
                )
            elif key == "rgb":
                self._check_rgb_file(path, view)
            elif not path.is_file():
                raise ValueError(
                    f"{path}: the view names this file, but it was neither given nor written"
                )
        self.views.append(view)
        return view

    @staticmethod
    def _check_rgb_file(path: Path, view: ds.View) -> None:
        try:
            with open(path, "rb") as f:
                w, h, depth, colour = png_header(f.read(32))
        except FileNotFoundError:
            raise ValueError(
                f"{path}: the view names this image, but it was neither given nor written"
            ) from None
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        if (w, h, depth, colour) != (view.width, view.height, 8, 6):
            raise ValueError(
                f"{path}: the image is {w} x {h}, {depth}-bit colour type {colour}; the format needs an "
                f"8-bit RGBA PNG (colour type 6) of the view's {view.width} x {view.height}"
            )

    # -- the end --------------------------------------------------------------------------------

    def finish(self, *, seed: int, cameras_extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write ``cameras.json`` and return the manifest record ``{"seed", "status": "complete",
        "views", "sha256": {relative path: hex digest} of every file (images too,
        :func:`instance_sha256`)}``. ValueError (naming the folder) when params.json, mesh.ply or
        both point files are missing (a point-cloud instance needs pointcloud.npz, no mesh)."""
        cloud_only = self.source == ds.POINT_CLOUD_SOURCE
        required = (ds.PARAMS, ds.POINTCLOUD) if cloud_only else (ds.PARAMS, ds.MESH)
        missing = [n for n in required if n not in self.written]
        if not self.frames and not cloud_only:
            missing.append(f"{ds.POINTCLOUD} or {ds.POINTS}")
        if missing:
            raise ValueError(
                f"{self.root}: the instance is incomplete, it lacks {', '.join(missing)}"
            )
        ds.write_cameras(self.path(ds.CAMERAS), self.views, extra=cameras_extra)
        self.written.add(ds.CAMERAS)
        self.record = {
            "seed": int(seed),
            "status": "complete",
            "views": len(self.views),
            "sha256": instance_sha256(self.root),
        }
        return self.record


@contextlib.contextmanager
def new_instance(final: str | os.PathLike[str]) -> Iterator[InstanceWriter]:
    """An :class:`InstanceWriter` on a temporary sibling of ``final``
    (:func:`datagen.dataset.atomic_instance_dir`): renamed to ``final`` when the body returns,
    after :meth:`InstanceWriter.finish`; removed on any exception (and when ``finish`` was never
    called). An existing ``final`` is replaced only when it is a dataset instance (or empty)."""
    with ds.atomic_instance_dir(final, ds.is_instance_dir, "dataset instance") as tmp:
        writer = InstanceWriter(tmp)
        yield writer
        if writer.record is None:
            raise RuntimeError(f"{final}: the instance writer was closed before finish()")
    writer.root = Path(final)


def add_to_manifest(
    root: str | os.PathLike[str],
    instance_id: str,
    record: dict[str, Any],
    *,
    seed: int,
    settings: dict[str, Any],
    source: str,
    blender_version: str | None,
) -> None:
    """Add one instance's record to ``root/manifest.json`` (created when absent), read-modify-write
    under the dataset's manifest lock as the renderer's runs do, so a render run writing the same
    dataset at the same time loses neither's records. For instances written outside a render run
    (the add-on's render selection, point-cloud inputs); ``source`` goes into a new manifest."""
    from . import __version__
    from .manifest import ManifestStore

    root = Path(root)
    base = ds.new_manifest(
        seed=seed,
        settings=settings,
        classes=[],
        generator_version=__version__,
        blender_version=blender_version,
        extra={"source": source},
    )
    store = ManifestStore(root, base)
    store.classes.add(instance_id.split("/")[0])
    with store.locked() as doc:  # re-reads an existing manifest under the lock
        doc["instances"][instance_id] = record


def point_cloud_instance(
    final: str | os.PathLike[str],
    points: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    params: dict[str, Any],
    seed: int = 0,
) -> dict[str, Any]:
    """Write a point-cloud instance (:data:`datagen.dataset.POINT_CLOUD_SOURCE`) at ``final`` from
    world-frame ``points`` (N, 3) and optional ``normals`` (N, 3; normalised here, zero rows stay
    zero; all zero when None): pointcloud.npz in the points' canonical frame, params.json
    (``params`` plus source, oriented, n_points, loc, scale), cameras.json with no views. Returns
    the manifest record. ValueError on fewer than one finite point or mismatched normals."""
    from . import conventions as cv

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must be (N, 3) with N >= 1, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{int((~np.isfinite(pts)).any(1).sum())} points are NaN or infinite")
    if normals is None:
        nrm = np.zeros_like(pts)
    else:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape or not np.all(np.isfinite(nrm)):
            raise ValueError(f"normals must be finite and shaped like the points {pts.shape}")
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 1e-12)
    loc, scale = cv.canonical_frame(pts)
    canon = cv.world_to_canonical(pts, loc, scale)
    with new_instance(final) as w:
        w.write_params(
            {
                **params,
                "source": ds.POINT_CLOUD_SOURCE,
                "oriented": bool(normals is not None and np.any(nrm)),
                "n_points": len(pts),
                "loc": [float(x) for x in loc],
                "scale": float(scale),
            }
        )
        w.write_pointcloud(
            ds.PointCloud(canon.astype(np.float32), nrm.astype(np.float32), loc, scale)
        )
        record = w.finish(seed=seed, cameras_extra={"source": ds.POINT_CLOUD_SOURCE})
    return record


__all__ = [
    "InstanceWriter",
    "add_to_manifest",
    "instance_sha256",
    "new_instance",
    "point_cloud_instance",
    "view_files",
]
