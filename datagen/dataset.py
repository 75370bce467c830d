"""The dataset format: one reader and writer, shared by datagen, core and the Blender add-on.

Layout (documented in ``docs/DATASET_FORMAT.md``)::

    <dataset>/
      manifest.json              format_version, generator, Blender version, seed, settings,
                                 conventions, classes, instances (seed, status, sha256s)
      splits/{train,val,test}.lst
      <class>/<instance>/
        params.json  mesh.ply  cameras.json  points.npz  pointcloud.npz
        rgb/000000.png  depth/000000.exr  normal/000000.exr

Readers validate and reject what they do not understand with :class:`DatasetError`, whose message
starts with the offending file. Writers never leave a half-written instance: an instance is built in
a temporary sibling directory and renamed into place (:func:`atomic_instance_dir`), and every
single file is written to a temporary name and renamed (:func:`atomic_write_bytes`).

Imports numpy and the standard library only, so the Blender add-on can use it: every writer encodes
with :mod:`datagen.encode` (numpy + zlib), and the readers that need trimesh, OpenEXR or Pillow
import them when called. The optional files and where ``loc``/``scale`` come from
(:meth:`Instance.frame`): ``docs/DATASET_FORMAT.md``. The one writer of whole instances is
:class:`datagen.writers.InstanceWriter`.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import conventions as cv
from .encode import exr_bytes, ply_bytes, png_bytes

FORMAT_VERSION = 1
SUPPORTED_FORMAT_VERSIONS = (1,)
SPLITS = ("train", "val", "test")
#: Manifest record statuses: rendered and hashed, or tried and failed (with its error).
STATUSES = ("complete", "failed")
TMP_PREFIX = ".tmp-"

MANIFEST = "manifest.json"
#: params.json "source" of an instance made from a bare point cloud (a scan, a vertices-only
#: object in Blender; ``datagen.writers.point_cloud_instance``): pointcloud.npz is its only
#: geometry (normals zero where the cloud had none), there is no mesh.ply and no ground truth.
POINT_CLOUD_SOURCE = "point cloud"
CAMERAS = "cameras.json"
PARAMS = "params.json"
MESH = "mesh.ply"
POINTS = "points.npz"
POINTCLOUD = "pointcloud.npz"


class DatasetError(ValueError):
    """A dataset file that is missing, malformed or of a version this reader does not know.

    ``str(err)`` is ``"<path>: <what is wrong>"``.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class OutputError(DatasetError):
    """An output path that a command refuses to write: it exists and is not that command's own
    output, it is a file where a folder belongs, or it lies inside the input it was made from."""


# ----------------------------------------------------------------------------------------------
# Names and paths that stay inside their root

#: One part of an instance id: a class or instance name. Letters, digits, ``_``, ``-`` and ``.``,
#: not starting with ``.`` (so never ``..``, a hidden name or one of our ``.tmp-`` temporaries).
SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,127}")


def check_instance_id(instance_id: Any, path: str | os.PathLike[str]) -> str:
    """``instance_id`` if it is ``<class>/<instance>`` with two :data:`SAFE_NAME` parts, else
    :class:`DatasetError` naming ``path`` (the file the id came from)."""
    parts = instance_id.split("/") if isinstance(instance_id, str) else []
    if len(parts) != 2 or not all(SAFE_NAME.fullmatch(p) for p in parts):
        raise DatasetError(
            path,
            f"instance id {instance_id!r} must be '<class>/<instance>', each part letters, digits, "
            "'_', '-' or '.' and not starting with '.'",
        )
    return instance_id


def resolve_inside(
    root: str | os.PathLike[str],
    relative: str | os.PathLike[str],
    source: str | os.PathLike[str],
    what: str = "path",
) -> Path:
    """``root / relative`` after symlinks, refusing anything that resolves outside ``root``.

    relative: a path read from ``source`` (a file); absolute paths, ``..`` and symlinks that leave
    ``root`` raise :class:`DatasetError` naming ``source``. Returns the unresolved joined path (so
    messages show the dataset's own spelling); the check uses the resolved one.
    """
    root = Path(root)
    rel = Path(relative)
    if rel.is_absolute() or ".." in rel.parts:
        raise DatasetError(
            source, f"{what} {str(relative)!r} must be a relative path inside {root}"
        )
    joined = root / rel
    real_root = root.resolve()
    real = joined.resolve()
    if real != real_root and not real.is_relative_to(real_root):
        raise DatasetError(
            source, f"{what} {str(relative)!r} resolves to {real}, outside {real_root}"
        )
    return joined


# ----------------------------------------------------------------------------------------------
# Atomic writes that honour the umask


def _umask() -> int:
    """The process umask, read without changing it where Linux allows (thread-safe)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    old = os.umask(0o022)
    os.umask(old)
    return old


def make_temp_file(
    directory: str | os.PathLike[str], prefix: str = TMP_PREFIX, suffix: str = ""
) -> tuple[int, str]:
    """``tempfile.mkstemp`` whose file gets the mode a plain ``open`` would give (0666 & ~umask),
    not mkstemp's 0600: datasets on shared filesystems stay readable by the group."""
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=directory)
    os.fchmod(fd, 0o666 & ~_umask())
    return fd, name


def make_temp_dir(directory: str | os.PathLike[str] | None, prefix: str = TMP_PREFIX) -> Path:
    """``tempfile.mkdtemp`` with the mode ``mkdir`` would give (0777 & ~umask), not 0700."""
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=directory))
    os.chmod(path, 0o777 & ~_umask())
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory and a rename, so a
    reader (or a kill) never sees a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = make_temp_file(path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def check_replaceable(
    final: str | os.PathLike[str],
    owned: Callable[[Path], bool],
    what: str,
    inputs: tuple[str | os.PathLike[str], ...] = (),
) -> Path:
    """Refuse (:class:`OutputError`) an output folder a command may not write.

    final: the folder the command would create or replace. owned(path) -> True when an existing
    folder is this command's own output (a bundle with our bundle.json, an export with our
    sidecar, ...); what: that output's name for the message. inputs: folders the command reads
    (a dataset); ``final`` may be neither inside one of them nor contain one.
    Returns ``final`` as a Path. Nothing is created.
    """
    final = Path(final)
    real = final.resolve()
    for src in inputs:
        src_real = Path(src).resolve()
        if real == src_real or real.is_relative_to(src_real):
            raise OutputError(final, f"is inside the input {src}; write the {what} somewhere else")
        if src_real.is_relative_to(real):
            raise OutputError(final, f"contains the input {src}; write the {what} somewhere else")
    if final.is_symlink() or (final.exists() and not final.is_dir()):
        raise OutputError(
            final, f"exists and is not a folder; refusing to replace it with a {what}"
        )
    if final.is_dir() and any(final.iterdir()) and not owned(final):
        raise OutputError(
            final,
            f"exists and is not a {what} (nothing this command wrote); refusing to replace it: "
            "choose a new or empty folder",
        )
    return final


@contextlib.contextmanager
def atomic_instance_dir(
    final: str | os.PathLike[str], owned: Callable[[Path], bool], what: str = "output folder"
) -> Iterator[Path]:
    """Yield a temporary directory beside ``final``; on success rename it to ``final``.

    On any exception (including KeyboardInterrupt) the temporary directory is removed and
    ``final`` is untouched. A process killed with SIGKILL leaves only a ``.tmp-*`` sibling, which
    :func:`remove_stale_temporaries` deletes on the next run. An existing ``final`` is replaced
    only once the new one is complete, and only when ``owned(final)`` says it is this command's
    own output (or it is an empty folder): anything else raises :class:`OutputError` before the
    body runs, so a user's folder is never swapped away (:func:`check_replaceable`).
    """
    final = check_replaceable(final, owned, what)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_temp_dir(final.parent, prefix=f"{TMP_PREFIX}{final.name}-")
    try:
        yield tmp
        # Checked again: the folder may have changed while the body ran.
        check_replaceable(final, owned, what)
        if final.exists():
            old = final.with_name(f"{TMP_PREFIX}old-{final.name}")
            if old.exists():
                shutil.rmtree(old)
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def remove_stale_temporaries(root: str | os.PathLike[str]) -> list[Path]:
    """Delete ``.tmp-*`` leftovers of killed runs under ``root`` (two levels deep). Returns them."""
    root = Path(root)
    removed = []
    if not root.exists():
        return removed
    for pattern in (f"{TMP_PREFIX}*", f"*/{TMP_PREFIX}*"):
        for p in root.glob(pattern):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def is_instance_dir(path: Path) -> bool:
    """Whether ``path`` holds a dataset instance this project wrote (cameras.json and params.json)."""
    return (path / CAMERAS).is_file() and (path / PARAMS).is_file()


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# JSON helpers


def read_json(path: str | os.PathLike[str]) -> Any:
    """Parse a JSON file; a missing or malformed file raises :class:`DatasetError`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise DatasetError(path, f"not UTF-8 text ({e})") from None
    except json.JSONDecodeError as e:
        raise DatasetError(
            path, f"not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})"
        ) from None


def check_conventions(doc: dict[str, Any], path: Path) -> dict[str, Any]:
    """``doc["conventions"]``, refused (:class:`DatasetError` naming ``path``) when it is missing
    or any entry of :data:`datagen.conventions.CONVENTIONS` differs: a file that does not say it
    follows our frames, cameras, depth and normals cannot be read as if it did."""
    conv = doc.get("conventions")
    if conv is None:
        raise DatasetError(
            path,
            "missing key 'conventions' (the block every file of the format carries, docs/CONVENTIONS.md)",
        )
    if not isinstance(conv, dict):
        raise DatasetError(path, f"'conventions' must be dict, got {type(conv).__name__}")
    for key, value in cv.CONVENTIONS.items():
        if conv.get(key) != value:
            raise DatasetError(
                path, f"conventions[{key!r}] is {conv.get(key)!r}, this reader expects {value!r}"
            )
    return conv


def _require(obj: Any, key: str, kind: type | tuple[type, ...], path: Path, where: str = "") -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise DatasetError(path, f"missing key {where}{key!r}")
    value = obj[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise DatasetError(path, f"{where}{key!r} must be {names}, got {type(value).__name__}")
    return value


# ----------------------------------------------------------------------------------------------
# Cameras


@dataclass
class View:
    """One posed view.

    K: (3, 3) intrinsics in pixels; c2w: (4, 4) OpenCV camera-to-world (world frame, metres);
    width, height in pixels; near, far in metres (planar depth range of the scene);
    rgb, depth, normal: paths relative to the instance directory (None when absent).
    """

    K: np.ndarray
    c2w: np.ndarray
    width: int
    height: int
    near: float = 0.0
    far: float = 0.0
    rgb: str | None = None
    depth: str | None = None
    normal: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "K": np.asarray(self.K, dtype=float).tolist(),
            "c2w": np.asarray(self.c2w, dtype=float).tolist(),
            "width": int(self.width),
            "height": int(self.height),
            "near": float(self.near),
            "far": float(self.far),
            "rgb": self.rgb,
            "depth": self.depth,
            "normal": self.normal,
        }


def cameras_json(views: list[View], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    doc = {
        "format_version": FORMAT_VERSION,
        "conventions": dict(cv.CONVENTIONS),
        "views": [v.to_json() for v in views],
    }
    if extra:
        doc.update(extra)
    return doc


def write_cameras(
    path: str | os.PathLike[str], views: list[View], extra: dict[str, Any] | None = None
) -> None:
    """Write ``cameras.json`` (atomically)."""
    atomic_write_json(path, cameras_json(views, extra))


def parse_cameras(doc: Any, path: Path) -> list[View]:
    """Validate a parsed ``cameras.json`` document; errors name ``path`` and the view index."""
    if not isinstance(doc, dict):
        raise DatasetError(path, "top level must be a JSON object")
    version = _require(doc, "format_version", int, path)
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise DatasetError(
            path,
            f"format_version {version} is not supported (this reader knows {SUPPORTED_FORMAT_VERSIONS})",
        )
    check_conventions(doc, path)
    raw = _require(doc, "views", list, path)
    views = []
    for i, v in enumerate(raw):
        where = f"views[{i}]."
        try:
            K = cv.check_K(_require(v, "K", list, path, where))
            c2w = cv.check_c2w(_require(v, "c2w", list, path, where))
        except cv.ConventionError as e:
            raise DatasetError(path, f"views[{i}]: {e}") from None
        except (TypeError, ValueError) as e:
            if isinstance(e, DatasetError):
                raise
            raise DatasetError(
                path, f"views[{i}]: K and c2w must be numeric matrices ({e})"
            ) from None
        width = _require(v, "width", int, path, where)
        height = _require(v, "height", int, path, where)
        if width <= 0 or height <= 0:
            raise DatasetError(path, f"views[{i}]: width and height must be positive")
        near, far = (_finite_number(v, key, path, f"views[{i}].") for key in ("near", "far"))
        if near < 0 or far < 0 or (far > 0 and far < near):
            raise DatasetError(
                path, f"views[{i}]: near {near} and far {far} must be >= 0 with far >= near"
            )
        files = {}
        for key in ("rgb", "depth", "normal"):
            value = v.get(key)
            if value is not None and not isinstance(value, str):
                raise DatasetError(path, f"views[{i}].{key} must be a relative path or null")
            if value is not None and (Path(value).is_absolute() or ".." in Path(value).parts):
                raise DatasetError(
                    path, f"views[{i}].{key} must stay inside the instance: {value!r}"
                )
            files[key] = value
        views.append(View(K=K, c2w=c2w, width=width, height=height, near=near, far=far, **files))
    return views


def _finite_number(
    obj: dict[str, Any], key: str, path: Path, where: str, default: float = 0.0
) -> float:
    """``obj[key]`` as a finite float (``default`` when absent); anything else names the key."""
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise DatasetError(path, f"{where}{key} must be a finite number, got {value!r}")
    return float(value)


def read_cameras(path: str | os.PathLike[str]) -> list[View]:
    """Read and validate a ``cameras.json``."""
    path = Path(path)
    return parse_cameras(read_json(path), path)


# ----------------------------------------------------------------------------------------------
# Occupancy Networks arrays


@dataclass
class Points:
    """``points.npz``: query points (N, 3) float32 in the canonical frame, occupancies (N,) bool,
    and loc (3,), scale: world = canonical * scale + loc."""

    points: np.ndarray
    occupancies: np.ndarray
    loc: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    scale: float = 1.0


@dataclass
class PointCloud:
    """``pointcloud.npz``: surface points (N, 3) and outward unit normals (N, 3), float32,
    canonical frame; loc, scale as in :class:`Points`."""

    points: np.ndarray
    normals: np.ndarray
    loc: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    scale: float = 1.0


def _npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def write_points(path: str | os.PathLike[str], p: Points) -> None:
    """Write ``points.npz`` in the Occupancy Networks layout (occupancies bit-packed with
    ``np.packbits``)."""
    pts = np.asarray(p.points, dtype=np.float32)
    occ = np.asarray(p.occupancies, dtype=bool)
    if pts.ndim != 2 or pts.shape[1] != 3 or occ.shape != (pts.shape[0],):
        raise ValueError(
            f"points must be (N, 3) with occupancies (N,), got {pts.shape}, {occ.shape}"
        )
    atomic_write_bytes(
        path,
        _npz_bytes(
            points=pts,
            occupancies=np.packbits(occ),
            loc=np.asarray(p.loc, dtype=np.float32),
            scale=np.float32(p.scale),
        ),
    )


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise DatasetError(path, f"missing arrays {missing} (has {sorted(z.files)})")
            return {k: z[k] for k in z.files}
    except DatasetError:
        raise
    except Exception as e:  # zipfile.BadZipFile, ValueError (pickled objects), OSError, ...
        raise DatasetError(path, f"not a readable .npz file ({e})") from None


def _check_points_array(path: Path, name: str, a: np.ndarray) -> np.ndarray:
    if a.ndim != 2 or a.shape[1] != 3:
        raise DatasetError(path, f"{name} must have shape (N, 3), got {a.shape}")
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise DatasetError(path, f"{name} contains NaN or infinite values")
    return a


def loc_scale_of(path: Path, z: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """The canonical frame's (loc (3,), scale) from an npz; world = canonical * scale + loc.

    Absent arrays mean the identity (the original ONet files); present ones must be a finite
    (3,) loc and a finite positive scalar scale (scale 0 would collapse every mesh to a point).
    """
    loc = np.asarray(z.get("loc", np.zeros(3)), dtype=np.float64)
    scale = np.asarray(z.get("scale", 1.0), dtype=np.float64)
    if loc.shape != (3,) or not np.all(np.isfinite(loc)):
        raise DatasetError(path, f"loc must be 3 finite numbers, got shape {loc.shape}")
    if scale.size != 1 or not np.isfinite(scale).all() or float(scale.reshape(())) <= 0:
        raise DatasetError(
            path, f"scale must be one finite positive number, got {scale.tolist()!r}"
        )
    return loc.astype(np.float32), float(scale.reshape(()))


def read_points(path: str | os.PathLike[str]) -> Points:
    """Read ``points.npz`` (ours or the original Occupancy Networks files, float16 or float32)."""
    path = Path(path)
    z = _load_npz(path, ("points", "occupancies"))
    pts = _check_points_array(path, "points", z["points"])
    occ = np.unpackbits(z["occupancies"])[: len(pts)].astype(bool)
    if len(occ) != len(pts):
        raise DatasetError(path, f"occupancies hold {len(occ)} bits for {len(pts)} points")
    return Points(pts, occ, *loc_scale_of(path, z))


def write_pointcloud(path: str | os.PathLike[str], pc: PointCloud) -> None:
    """Write ``pointcloud.npz`` in the Occupancy Networks layout."""
    pts = np.asarray(pc.points, dtype=np.float32)
    nrm = np.asarray(pc.normals, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ValueError(f"points and normals must both be (N, 3), got {pts.shape}, {nrm.shape}")
    atomic_write_bytes(
        path,
        _npz_bytes(
            points=pts,
            normals=nrm,
            loc=np.asarray(pc.loc, dtype=np.float32),
            scale=np.float32(pc.scale),
        ),
    )


def read_pointcloud(path: str | os.PathLike[str]) -> PointCloud:
    path = Path(path)
    z = _load_npz(path, ("points", "normals"))
    pts = _check_points_array(path, "points", z["points"])
    nrm = _check_points_array(path, "normals", z["normals"])
    if nrm.shape != pts.shape:
        raise DatasetError(path, f"normals {nrm.shape} do not match points {pts.shape}")
    if len(pts) == 0:
        raise DatasetError(path, "the point cloud is empty")
    return PointCloud(pts, nrm, *loc_scale_of(path, z))


def _read_loc_scale(path: Path) -> tuple[np.ndarray, float]:
    """Just ``loc``/``scale`` of an npz (its other arrays are not decompressed)."""
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("loc", "scale") if k in z.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError (pickled objects), OSError, ...
        raise DatasetError(path, f"not a readable .npz file ({e})") from None
    return loc_scale_of(path, arrays)


#: Where an instance's canonical frame is stored, in the order readers look.
FRAME_FILES = (POINTCLOUD, POINTS)


def read_frame(root: str | os.PathLike[str]) -> tuple[np.ndarray, float]:
    """``(loc (3,) float64, scale)`` with ``world = canonical * scale + loc`` of the instance
    folder ``root``, from whichever of pointcloud.npz and points.npz exists, pointcloud.npz first
    (:data:`FRAME_FILES`). When both exist they must agree; neither is a :class:`DatasetError`
    naming the folder. (:meth:`Instance.frame`; the add-on's importer calls it on a folder.)"""
    root = Path(root)
    found = []
    for name in FRAME_FILES:
        path = resolve_inside(root, name, root / name, "file")
        if path.is_file():
            loc, scale = _read_loc_scale(path)
            found.append((path, np.asarray(loc, dtype=np.float64), float(scale)))
    if not found:
        raise DatasetError(
            root,
            f"neither {POINTCLOUD} nor {POINTS} is there: nothing says where the canonical frame "
            "(mesh.ply, the point files) lies in the world (loc/scale)",
        )
    (first, loc, scale), *others = found
    for other, loc2, scale2 in others:
        if not (
            np.allclose(loc, loc2, rtol=1e-6, atol=1e-6 * scale)
            and abs(scale - scale2) <= 1e-6 * scale
        ):
            raise DatasetError(
                other,
                f"loc {loc2.tolist()} / scale {scale2:.9g} disagree with {first.name}'s "
                f"loc {loc.tolist()} / scale {scale:.9g}",
            )
    return loc, scale


def write_mesh(path: str | os.PathLike[str], vertices: np.ndarray, faces: np.ndarray) -> None:
    """``mesh.ply``: a triangle mesh as binary PLY (float32 vertices; :func:`datagen.encode.ply_bytes`),
    atomically. An instance's mesh is in its canonical frame."""
    atomic_write_bytes(path, ply_bytes(vertices, faces))


# ----------------------------------------------------------------------------------------------
# Images (numpy encoders from datagen.encode; lazy imports for reading: Pillow, OpenEXR)


def read_rgba(path: str | os.PathLike[str]) -> np.ndarray:
    """(H, W, 4) uint8 sRGB with straight alpha."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGBA"))
    except Exception as e:
        raise DatasetError(path, f"not a readable image ({e})") from None


def composite(
    rgba: np.ndarray, background: tuple[float, float, float] = (1.0, 1.0, 1.0)
) -> np.ndarray:
    """(H, W, 4) uint8 straight-alpha sRGB -> (H, W, 3) float32 in [0, 1] over ``background``.

    Blends in sRGB space, as SRN/pixelNeRF loaders do with their white backgrounds.
    """
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    rgb = rgba[..., :3].astype(np.float32) / 255.0
    return rgb * a + np.asarray(background, np.float32) * (1.0 - a)


def write_exr(
    path: str | os.PathLike[str], channels: dict[str, np.ndarray], compression: str = "zip"
) -> None:
    """Write float32 channels (each (H, W)) to a single-part scanline EXR, ZIP-compressed by
    default, atomically (numpy encoder :func:`datagen.encode.exr_bytes`: Blender's Python writes
    it too)."""
    atomic_write_bytes(path, exr_bytes(channels, compression))


def write_png(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """Write an 8-bit (or 16-bit grey) PNG atomically (:func:`datagen.encode.png_bytes`)."""
    atomic_write_bytes(path, png_bytes(image))


def write_rgba(path: str | os.PathLike[str], rgba: np.ndarray) -> None:
    """A view's image: (H, W, 4) uint8 sRGB with straight alpha, as an RGBA PNG."""
    rgba = np.asarray(rgba)
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"an rgb view image is (H, W, 4) uint8, got {rgba.shape} {rgba.dtype}")
    write_png(path, rgba)


def read_exr(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """All channels of the first part of an EXR, as float32 arrays keyed by channel name."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            return {
                k: np.asarray(c.pixels, dtype=np.float32) for k, c in f.parts[0].channels.items()
            }
    except Exception as e:
        raise DatasetError(path, f"not a readable OpenEXR file ({e})") from None


def write_depth(path: str | os.PathLike[str], depth: np.ndarray) -> None:
    """Planar depth (H, W) float32 metres, 0 = background, as channel ``Z``."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth is (H, W), got {depth.shape}")
    write_exr(path, {"Z": depth})


def read_depth(path: str | os.PathLike[str]) -> np.ndarray:
    ch = read_exr(path)
    if "Z" not in ch:
        raise DatasetError(path, f"no 'Z' channel (has {sorted(ch)})")
    return ch["Z"]


def write_normal(path: str | os.PathLike[str], normal: np.ndarray) -> None:
    """World-frame unit normals (H, W, 3) float32, 0 = background, as channels X, Y, Z."""
    normal = np.asarray(normal)
    if normal.ndim != 3 or normal.shape[2] != 3:
        raise ValueError(f"normals are (H, W, 3), got {normal.shape}")
    write_exr(path, {"X": normal[..., 0], "Y": normal[..., 1], "Z": normal[..., 2]})


def read_normal(path: str | os.PathLike[str]) -> np.ndarray:
    ch = read_exr(path)
    if not {"X", "Y", "Z"} <= set(ch):
        raise DatasetError(path, f"needs channels X, Y, Z (has {sorted(ch)})")
    return np.stack([ch["X"], ch["Y"], ch["Z"]], axis=-1)


# ----------------------------------------------------------------------------------------------
# Manifest


def new_manifest(
    *,
    seed: int,
    settings: dict[str, Any],
    classes: list[str],
    generator_version: str,
    blender_version: str | None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A fresh manifest document (no instances yet)."""
    doc = {
        "format_version": FORMAT_VERSION,
        "generator": {"name": "neural-scenes-datagen", "version": generator_version},
        "blender_version": blender_version,
        "seed": int(seed),
        "settings": settings,
        "conventions": dict(cv.CONVENTIONS),
        "classes": list(classes),
        "instances": {},
    }
    if extra:
        doc.update(extra)
    return doc


def validate_manifest(doc: Any, path: Path) -> dict[str, Any]:
    """Check a parsed manifest; raise :class:`DatasetError` naming ``path`` and the problem."""
    if not isinstance(doc, dict):
        raise DatasetError(path, "top level must be a JSON object")
    version = _require(doc, "format_version", int, path)
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise DatasetError(
            path,
            f"format_version {version} is not supported (this reader knows {SUPPORTED_FORMAT_VERSIONS}); "
            "upgrade neural-scenes or re-render the dataset",
        )
    _require(doc, "generator", dict, path)
    _require(doc, "seed", int, path)
    _require(doc, "settings", dict, path)
    check_conventions(doc, path)
    _require(doc, "classes", list, path)
    instances = _require(doc, "instances", dict, path)
    for iid, rec in instances.items():
        check_instance_id(iid, path)
        if not isinstance(rec, dict) or "seed" not in rec or "status" not in rec:
            raise DatasetError(path, f"instances[{iid!r}] needs 'seed' and 'status'")
        if rec["status"] not in STATUSES:
            raise DatasetError(
                path, f"instances[{iid!r}].status is {rec['status']!r}; expected one of {STATUSES}"
            )
    return doc


# ----------------------------------------------------------------------------------------------
# Reader


class Instance:
    """One instance directory ``<dataset>/<class>/<name>``; files are read on demand."""

    def __init__(self, root: Path, instance_id: str, record: dict[str, Any] | None = None) -> None:
        self.root = Path(root)
        self.id = instance_id
        self.class_name, self.name = instance_id.split("/")
        self.record = record or {}
        self._views: list[View] | None = None

    def __repr__(self) -> str:
        return f"Instance({self.id!r} at {self.root})"

    def path(self, relative: str) -> Path:
        """``root / relative``, refusing a path that leaves the instance (symlinks included)."""
        return resolve_inside(self.root, relative, self.root / relative, "file")

    def params(self) -> dict[str, Any]:
        params = read_json(self.path(PARAMS))
        if not isinstance(params, dict):
            raise DatasetError(self.root / PARAMS, "top level must be a JSON object")
        return params

    def is_point_cloud(self) -> bool:
        """Whether this instance was made from a bare point cloud (:data:`POINT_CLOUD_SOURCE`):
        its pointcloud.npz is the input as given, not samples of a ground-truth mesh."""
        return self.params().get("source") == POINT_CLOUD_SOURCE

    @property
    def mesh_path(self) -> Path:
        return self.path(MESH)

    def load_mesh(self) -> Any:
        """The watertight ground-truth mesh (canonical frame) as a ``trimesh.Trimesh``."""
        import trimesh

        if not self.mesh_path.is_file():
            raise DatasetError(self.mesh_path, "file is missing")
        try:
            mesh = trimesh.load(self.mesh_path, process=False, force="mesh")
        except Exception as e:
            raise DatasetError(self.mesh_path, f"not a readable mesh ({e})") from None
        if len(getattr(mesh, "faces", ())) == 0:
            raise DatasetError(self.mesh_path, "the mesh has no faces")
        return mesh

    def views(self) -> list[View]:
        if self._views is None:
            self._views = read_cameras(self.path(CAMERAS))
        return self._views

    def load_points(self) -> Points:
        return read_points(self.path(POINTS))

    def load_pointcloud(self) -> PointCloud:
        return read_pointcloud(self.path(POINTCLOUD))

    def has(self, relative: str) -> bool:
        """Whether the instance has the (optional) file ``relative``, e.g. :data:`POINTS`."""
        return self.path(relative).is_file()

    def frame(self) -> tuple[np.ndarray, float]:
        """``(loc (3,) float64, scale)`` of the canonical frame, ``world = canonical * scale +
        loc``: from pointcloud.npz, else points.npz (a "render selection" instance has no
        points.npz); both present must agree. :class:`DatasetError` when neither exists."""
        return read_frame(self.root)

    def _view_file(self, i: int, key: str) -> Path:
        rel = getattr(self.views()[i], key)
        if rel is None:
            raise DatasetError(self.root / CAMERAS, f"views[{i}] has no {key} file")
        return resolve_inside(self.root, rel, self.root / CAMERAS, f"views[{i}].{key}")

    def load_rgba(self, i: int) -> np.ndarray:
        """View ``i``'s image, (H, W, 4) uint8."""
        return read_rgba(self._view_file(i, "rgb"))

    def load_depth(self, i: int) -> np.ndarray:
        """View ``i``'s planar depth, (H, W) float32 metres, 0 = background."""
        return read_depth(self._view_file(i, "depth"))

    def load_normal(self, i: int) -> np.ndarray:
        """View ``i``'s world-frame normals, (H, W, 3) float32, 0 = background."""
        return read_normal(self._view_file(i, "normal"))


class Dataset:
    """A validated dataset on disk. ``Dataset(root)`` reads and checks ``manifest.json``."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(self.root, "dataset directory does not exist")
        self.manifest_path = self.root / MANIFEST
        self.manifest = validate_manifest(read_json(self.manifest_path), self.manifest_path)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, {len(self.instance_ids())} instances)"

    @property
    def seed(self) -> int:
        return int(self.manifest["seed"])

    @property
    def settings(self) -> dict[str, Any]:
        return self.manifest["settings"]

    def instance_ids(self, status: str = "complete") -> list[str]:
        return sorted(i for i, r in self.manifest["instances"].items() if r["status"] == status)

    def split_path(self, name: str) -> Path:
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}; expected one of {SPLITS}")
        return self.root / "splits" / f"{name}.lst"

    def has_split(self, name: str) -> bool:
        return self.split_path(name).is_file()

    def split(self, name: str) -> list[str]:
        """Instance ids listed in ``splits/<name>.lst``; a missing list is an error (never
        "every instance", which would evaluate on the training set)."""
        path = self.split_path(name)
        if not path.is_file():
            raise DatasetError(path, f"file is missing: the dataset has no {name!r} split list")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise DatasetError(path, f"not a readable split list ({e})") from None
        ids = [line.strip() for line in text.splitlines() if line.strip()]
        known = self.manifest["instances"]
        for iid in ids:
            check_instance_id(iid, path)
            if iid not in known:
                raise DatasetError(path, f"lists {iid!r}, which the manifest does not know")
        return ids

    def instance(self, instance_id: str) -> Instance:
        check_instance_id(instance_id, self.manifest_path)
        rec = self.manifest["instances"].get(instance_id)
        if rec is None:
            raise DatasetError(self.manifest_path, f"no instance {instance_id!r}")
        root = resolve_inside(self.root, instance_id, self.manifest_path, "instance folder")
        if rec["status"] == "complete" and not root.is_dir():
            raise DatasetError(
                root, "instance directory is missing (the manifest says it is complete)"
            )
        return Instance(root, instance_id, rec)

    def instances(self, split: str | None = None) -> list[Instance]:
        ids = self.instance_ids() if split is None else self.split(split)
        return [self.instance(i) for i in ids]


def open_dataset(root: str | os.PathLike[str]) -> Dataset:
    return Dataset(root)


def write_splits(root: str | os.PathLike[str], splits: dict[str, list[str]]) -> None:
    for name, ids in splits.items():
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}")
        atomic_write_bytes(
            Path(root) / "splits" / f"{name}.lst", "".join(f"{i}\n" for i in ids).encode()
        )


def assign_splits(
    instance_ids: list[str], seed: int, fractions: tuple[float, float, float] = (0.7, 0.1, 0.2)
) -> dict[str, list[str]]:
    """Deterministic per-class split of instance ids (each class split with the given fractions;
    every non-empty split gets at least one instance when a class has three or more)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[str]] = {s: [] for s in SPLITS}
    by_class: dict[str, list[str]] = {}
    for iid in sorted(instance_ids):
        by_class.setdefault(iid.split("/")[0], []).append(iid)
    for ids in by_class.values():
        ids = [ids[i] for i in rng.permutation(len(ids))]
        n = len(ids)
        n_val = max(1, round(fractions[1] * n)) if n >= 3 else 0
        n_test = max(1, round(fractions[2] * n)) if n >= 3 else 0
        n_train = n - n_val - n_test
        out["train"] += ids[:n_train]
        out["val"] += ids[n_train : n_train + n_val]
        out["test"] += ids[n_train + n_val :]
    return {k: sorted(v) for k, v in out.items()}
