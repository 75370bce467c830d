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
        both point files are missing."""
        missing = [n for n in (ds.PARAMS, ds.MESH) if n not in self.written]
        if not self.frames:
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


__all__ = ["InstanceWriter", "instance_sha256", "new_instance", "view_files"]
