"""Occupancy Networks / Convolutional Occupancy Networks layout (autonomousvision
``im2mesh/data/core.py`` ``Shapes3dDataset`` and ``fields.py`` ``PointsField``/``PointCloudField``)::

    <out>/metadata.yaml                  {class: {id: class, name: class}}
    <out>/<class>/{train,val,test}.lst   instance names of that class, one per line
    <out>/<class>/<instance>/points.npz      points (N, 3), occupancies (np.packbits), loc, scale
    <out>/<class>/<instance>/pointcloud.npz  points (N, 3), normals (N, 3), loc, scale
    <out>/<class>/<instance>/mesh.ply        optional (``mesh=True``), canonical frame

What the loaders need and what this writes:

- ``Shapes3dDataset`` takes every sub-folder of the root as a class and reads
  ``<class>/<split>.lst`` with ``f.read().split('\\n')``: a trailing newline would add an empty
  model name, so the lists are written without one (an empty split gives an empty file, which the
  original code turns into one unloadable entry that ``no_except`` skips).
- ``PointsField`` reads ``occupancies`` through ``np.unpackbits(...)[:N]`` when the config sets
  ``points_unpackbits: true`` (as for the published ShapeNet files); ours are packed already and
  are copied bit for bit.
- ``float16=True`` casts the point and normal arrays to float16 as ``sample_mesh.py --float16``
  does for the published files (``PointsField`` then adds 1e-4 noise to break ties); ``loc`` and
  ``scale`` stay float32 so the world pose is not rounded.
- ``up_axis="y"`` (alias ``y_up=True``) rotates +Z-up to +Y-up with
  ``_common.Z_UP_TO_Y_UP`` ((x, y, z) -> (x, z, -y)), applied alike to points, normals, ``loc``
  and the mesh, so ``world = canonical * scale + loc`` still holds in the rotated world.
  Occupancies do not change: a rotation maps inside to inside.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..dataset import SPLITS, Dataset
from ..encode import ply_bytes
from ._common import selected_instances, split_lists, up_axis_rotation, write_file


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def metadata_yaml(classes: list[str]) -> str:
    """``metadata.yaml`` in block style; names are JSON-quoted, which every YAML parser reads as
    plain strings (so no YAML library is needed to write it)."""
    lines = []
    for c in classes:
        q = json.dumps(c)
        lines += [f"{q}:", f"  id: {q}", f"  name: {q}"]
    return "\n".join(lines) + "\n"


def write(
    ds: Dataset,
    dest: Path,
    *,
    split: str | None,
    rotation: np.ndarray,
    float16: bool = False,
    mesh: bool = False,
    y_up: bool = False,
) -> dict[str, Any]:
    """Write the ONet layout of the selected instances into ``dest``.

    ``float16``: store points/normals as float16 like the original files. ``mesh``: also write the
    ground-truth ``mesh.ply`` (canonical frame, rotated like the points). ``y_up``: the same as
    exporting with ``up_axis="y"`` (for callers that think in ONet's terms).
    """
    R = np.asarray(rotation, dtype=np.float64)[:3, :3]
    if y_up:
        R = up_axis_rotation("y")[:3, :3]
    dtype = np.float16 if float16 else np.float32
    instances = selected_instances(ds, split)
    for inst in instances:
        root = dest / inst.class_name / inst.name
        p = inst.load_points()
        write_file(
            root / "points.npz",
            _npz(
                points=(p.points.astype(np.float64) @ R.T).astype(dtype),
                occupancies=np.packbits(p.occupancies),
                loc=(R @ np.asarray(p.loc, np.float64)).astype(np.float32),
                scale=np.float32(p.scale),
            ),
        )
        pc = inst.load_pointcloud()
        write_file(
            root / "pointcloud.npz",
            _npz(
                points=(pc.points.astype(np.float64) @ R.T).astype(dtype),
                normals=(pc.normals.astype(np.float64) @ R.T).astype(dtype),
                loc=(R @ np.asarray(pc.loc, np.float64)).astype(np.float32),
                scale=np.float32(pc.scale),
            ),
        )
        if mesh:
            m = inst.load_mesh()
            # A proper rotation: the winding, hence the outward normals, is kept.
            verts = np.asarray(m.vertices, dtype=np.float64) @ R.T
            write_file(root / "mesh.ply", ply_bytes(verts, np.asarray(m.faces)))

    exported = {i.id for i in instances}
    classes = sorted({i.class_name for i in instances})
    lists = split_lists(ds)
    for c in classes:
        for s in SPLITS:
            names = [
                iid.split("/")[1] for iid in lists[s] if iid in exported and iid.split("/")[0] == c
            ]
            write_file(dest / c / f"{s}.lst", "\n".join(names).encode())
    write_file(dest / "metadata.yaml", metadata_yaml(classes).encode())
    return {
        "instances": sorted(exported),
        "layout": "metadata.yaml, <class>/{train,val,test}.lst, <class>/<instance>/{points,pointcloud}.npz",
        "notes": [
            "points.npz occupancies bit-packed (config: points_unpackbits: true)",
            f"points/normals dtype {np.dtype(dtype).name}; loc, scale float32",
            "up: +Y (rotation (x, y, z) -> (x, z, -y))"
            if not np.allclose(R, np.eye(3))
            else "up: +Z",
            ".lst files have no trailing newline (Shapes3dDataset splits on '\\n')",
        ],
    }
