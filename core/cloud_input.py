"""Point clouds from files, for methods that reconstruct from a bare cloud (``reconstruct --method
sap --input cloud.ply``): read the file, check it, and hold it as a one-instance dataset that the
rest of ``core`` reads like any other (:func:`datagen.writers.point_cloud_instance`).

Formats: ``.ply`` (ASCII or binary, vertices with optional ``nx ny nz``; faces are ignored, only
the vertices are the cloud), ``.npz`` (``points`` (N, 3), optional ``normals``, and when it has
``loc``/``scale``, as our pointcloud.npz and the Occupancy Networks files do, the points are taken
as canonical and placed at ``points * scale + loc``), ``.xyz`` / ``.txt`` (whitespace columns
``x y z`` or ``x y z nx ny nz``). Units are the file's; the result comes back in the same frame.
"""

from __future__ import annotations

import contextlib
import hashlib
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from datagen.dataset import Dataset, DatasetError
from datagen.surface import flat_extent

FORMATS = (".ply", ".npz", ".xyz", ".txt")
#: The id of the one instance of a cloud's dataset.
INSTANCE_ID = "input/cloud"
MIN_POINTS = 16


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import trimesh

    try:
        geom = trimesh.load(path, process=False)
    except Exception as e:
        raise DatasetError(path, f"not a readable PLY file ({e})") from None
    points = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    raw = (getattr(geom, "metadata", {}) or {}).get("_ply_raw", {}).get("vertex", {})
    data = raw.get("data", {}) if isinstance(raw, dict) else {}
    normals = None
    if isinstance(data, dict) and all(k in data for k in ("nx", "ny", "nz")):
        normals = np.stack(
            [np.asarray(data[k], np.float64).reshape(-1) for k in ("nx", "ny", "nz")], 1
        )
    return points, normals


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:
        raise DatasetError(path, f"not a readable .npz file ({e})") from None
    if "points" not in arrays:
        raise DatasetError(path, f"has no 'points' array (has {sorted(arrays)})")
    points = np.asarray(arrays["points"], dtype=np.float64)
    normals = arrays.get("normals")
    if "loc" in arrays or "scale" in arrays:  # canonical points with their frame: to the world
        from datagen.conventions import canonical_to_world
        from datagen.dataset import loc_scale_of

        if points.ndim == 2 and points.shape[1] == 3:
            points = canonical_to_world(points, *loc_scale_of(path, arrays))
    return points, None if normals is None else np.asarray(normals, dtype=np.float64)


def _read_xyz(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    if path.stat().st_size == 0 or not path.read_bytes().strip():
        raise DatasetError(path, "holds no points (the file is empty)")
    try:
        table = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except Exception as e:
        raise DatasetError(path, f"not a table of numbers ({e})") from None
    if table.shape[1] not in (3, 6):
        raise DatasetError(
            path, f"needs 3 columns (x y z) or 6 (x y z nx ny nz), has {table.shape[1]}"
        )
    return table[:, :3], (table[:, 3:] if table.shape[1] == 6 else None)


def read_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(points (N, 3) float64, normals (N, 3) or None)`` of a cloud file; :class:`DatasetError`
    naming the file when it is missing, unreadable, not (N, 3), not finite, has fewer than
    :data:`MIN_POINTS` points, or all its points in one place, on a line or on a plane. Normals
    of zero length are kept as "no normal" (zero) rows; a cloud anywhere and of any size is
    normalised into its own canonical frame (bounding box centred, longest side 1) and the
    result goes back to the file's frame."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise DatasetError(path, f"unknown point-cloud format {suffix!r} (known: {FORMATS})")
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    reader = {".ply": _read_ply, ".npz": _read_npz}.get(suffix, _read_xyz)
    points, normals = reader(path)
    if points.ndim != 2 or points.shape[1] != 3:
        raise DatasetError(path, f"points must have shape (N, 3), got {points.shape}")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise DatasetError(path, f"{int(bad.sum())} of {len(points)} points are NaN or infinite")
    if len(points) < MIN_POINTS:
        raise DatasetError(path, f"has {len(points)} points; at least {MIN_POINTS} are needed")
    if not np.ptp(points, axis=0).max() > 0:
        raise DatasetError(path, "every point lies in one place (nothing to surface)")
    flat = flat_extent(points)
    if flat is not None:
        raise DatasetError(path, f"every point lies on one {flat}: no volume to surface")
    if normals is not None:
        if normals.shape != points.shape:
            raise DatasetError(path, f"normals {normals.shape} do not match points {points.shape}")
        if not np.isfinite(normals).all():
            raise DatasetError(path, "normals contain NaN or infinite values")
    return points, normals


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def source_record(path: str | Path) -> dict[str, Any]:
    """What a bundle's ``source`` says about a cloud file (no dataset)."""
    path = Path(path).resolve()
    return {
        "dataset": None,
        "dataset_seed": None,
        "input": str(path),
        "input_sha256": _sha256(path),
    }


@contextlib.contextmanager
def cloud_dataset(path: str | Path) -> Iterator[Dataset]:
    """The cloud file as a temporary one-instance dataset (:data:`INSTANCE_ID`), removed on exit."""
    from datagen.writers import add_to_manifest, point_cloud_instance

    path = Path(path)
    points, normals = read_cloud(path)
    with tempfile.TemporaryDirectory(prefix="ns-cloud-") as tmp:
        root = Path(tmp)
        record = point_cloud_instance(
            root / INSTANCE_ID,
            points,
            normals,
            params={"input": str(path.resolve()), "input_sha256": _sha256(path)},
        )
        add_to_manifest(
            root,
            INSTANCE_ID,
            record,
            seed=0,
            settings={},
            source=f"point cloud {path.name}",
            blender_version=None,
        )
        yield Dataset(root)
