"""Readers for what the importers bring in: our dataset instances and bundles, NeRF
``transforms.json`` and SRN folders. bpy-free (numpy + stdlib) and validate-only: they return plain
:class:`ViewSpec` records or raise :class:`InputError`/:class:`DatasetError` naming the file and the
problem, before the importer creates anything in Blender.

Conventions are converted with :mod:`datagen.conventions` only:
- NeRF ``transform_matrix`` is Blender camera-to-world (``matrix_world``); ``cx``/``cy`` follow the
  pixel-centre-at-``i + 0.5`` convention (nerfstudio, instant-ngp, COLMAP) like ours;
- SRN ``pose/*.txt`` is OpenCV camera-to-world; ``intrinsics.txt`` uses integer pixel centres
  (``cx = (W - 1) / 2`` for a centred camera), converted with ``K_from_integer_centres``.
"""

from __future__ import annotations

import dataclasses
import math
import mmap
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..datagen import conventions as cv
from ..datagen import dataset as ds
from ..datagen.bundle import Bundle, read_bundle
from ..datagen.dataset import DatasetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff", ".bmp", ".webp")
MESH_SUFFIXES = (".ply", ".glb", ".gltf", ".obj")


class InputError(DatasetError):
    """Bad input for an importer; ``str(e)`` is ``"<path>: <problem>"`` like DatasetError."""


@dataclass
class ViewSpec:
    """One camera to create: exact K/c2w at width x height, an optional image to show."""

    name: str
    K: np.ndarray
    c2w: np.ndarray
    width: int
    height: int
    image: Path | None = None
    near: float = 0.0
    far: float = 0.0


@dataclass
class MeshSpec:
    """A mesh file and the matrix that takes its coordinates into the file's world frame."""

    path: Path
    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass
class SceneSpec:
    """Everything one import creates, validated: one collection named ``name``."""

    name: str
    source: Path
    views: list[ViewSpec] = field(default_factory=list)
    meshes: list[MeshSpec] = field(default_factory=list)
    groups: dict[str, list[ViewSpec]] = field(default_factory=dict)  # split name -> views (NeRF)
    warnings: list[str] = field(default_factory=list)

    def all_views(self) -> list[ViewSpec]:
        return self.views + [v for g in self.groups.values() for v in g]


# ----------------------------------------------------------------------------------------------
# Small file sniffers (no Pillow in Blender)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG from its header, without decoding it."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
                return int(w), int(h)
            if head[:2] == b"\xff\xd8":
                f.seek(2)
                while True:
                    marker = f.read(2)
                    if len(marker) < 2 or marker[0] != 0xFF:
                        break
                    (length,) = struct.unpack(">H", f.read(2))
                    if 0xC0 <= marker[1] <= 0xCF and marker[1] not in (0xC4, 0xC8, 0xCC):
                        h, w = struct.unpack(">xHH", f.read(5))
                        return int(w), int(h)
                    f.seek(length - 2, os.SEEK_CUR)
    except OSError as e:
        raise InputError(path, f"cannot read the image ({e})") from None
    except struct.error:
        pass
    raise InputError(
        path, "not a PNG or JPEG image (give w and h in the file to use other formats)"
    )


#: Blender's hard limits on what a view needs (RenderSettings.resolution_x/y, pixel_aspect_x/y;
#: Camera.lens in mm; sensor_height is clamped too but unused with the HORIZONTAL fit). Blender
#: clamps values outside them without a word (w = 1e8 became a 65536-pixel-wide scene), so such
#: a view could not be exact: it is refused.
MIN_RESOLUTION, MAX_RESOLUTION = 4, 65536
MAX_PIXEL_ASPECT = 200.0
MIN_LENS_MM = 1.0


def check_resolution(width: int, height: int, source: Path, where: str = "") -> None:
    """Refuse a view size Blender's render resolution cannot hold, naming ``source``."""
    if not (
        MIN_RESOLUTION <= width <= MAX_RESOLUTION and MIN_RESOLUTION <= height <= MAX_RESOLUTION
    ):
        raise InputError(
            source,
            f"{where}image size {width} x {height} is outside Blender's render resolution limits "
            f"({MIN_RESOLUTION} to {MAX_RESOLUTION} pixels per side)",
        )


def check_blender_camera(
    K: np.ndarray, width: int, height: int, source: Path, where: str = ""
) -> None:
    """Refuse a view whose exact Blender camera lies outside Blender's limits (see above)."""
    check_resolution(width, height, source, where)
    bc = cv.K_to_blender(K, width, height)
    if max(bc.pixel_aspect_x, bc.pixel_aspect_y) > MAX_PIXEL_ASPECT:
        raise InputError(
            source,
            f"{where}fx / fy = {K[0, 0] / K[1, 1]:g} needs a pixel aspect over Blender's limit {MAX_PIXEL_ASPECT:g}",
        )
    if bc.lens < MIN_LENS_MM:
        raise InputError(
            source,
            f"{where}fx = {K[0, 0]:g} at {width} x {height} needs a {bc.lens:g} mm lens on a "
            f"{bc.sensor_width:g} mm sensor (a field of view too wide), under Blender's {MIN_LENS_MM:g} mm minimum",
        )


def check_image(path: Path, what: str) -> Path:
    if not path.is_file():
        raise InputError(path, f"image is missing ({what})")
    return path


#: PLY scalar types and their sizes in bytes; the integer ones as numpy dtypes (list counts).
PLY_SIZES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip
PLY_INTS = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
}  # fmt: skip
PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
PLY_MAX_HEADER = 1 << 16
_PLY_PLURALS = {"vertex": "vertices", "face": "faces", "edge": "edges"}


@dataclass
class PlyElement:
    """One ``element`` of a PLY header: its declared row count and its properties in order,
    ``(type, None)`` for a scalar and ``(count type, item type)`` for a list."""

    name: str
    count: int
    props: list[tuple[str, str | None]] = field(default_factory=list)

    def describe(self) -> str:
        return f"{self.count} {_PLY_PLURALS.get(self.name, repr(self.name) + ' rows')}"


def read_ply_header(path: Path) -> tuple[str, list[PlyElement], int]:
    """(format, elements, header length in bytes) of a PLY file; InputError for a malformed one."""
    with open(path, "rb") as f:
        head = f.read(PLY_MAX_HEADER)
    end = head.find(b"end_header")
    newline = head.find(b"\n", end)
    if not head.startswith(b"ply") or end < 0 or newline < 0:
        raise InputError(
            path, "not a PLY file (no 'ply' magic or no 'end_header' line in its first 64 KiB)"
        )
    try:
        lines = head[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise InputError(path, "PLY header is not ASCII text") from None
    fmt = ""
    elements: list[PlyElement] = []
    for n, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        bad = f"PLY header line {n} {line.strip()!r}"
        if words[0] == "format" and len(words) == 3 and words[1] in PLY_FORMATS:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(PlyElement(words[1], int(words[2])))
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in PLY_SIZES:
            elements[-1].props.append((words[1], None))
        elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
            if words[2] not in PLY_INTS or words[3] not in PLY_SIZES:
                raise InputError(path, f"{bad}: unknown list types")
            elements[-1].props.append((words[2], words[3]))
        else:
            raise InputError(path, f"{bad} is not a valid format, element or property line")
    if not fmt:
        raise InputError(
            path, "PLY header has no 'format ascii|binary_little_endian|binary_big_endian 1.0' line"
        )
    return fmt, elements, newline + 1


def check_ply_body(path: Path, fmt: str, elements: list[PlyElement], header_len: int) -> None:
    """Refuse a body too short for what the header declares, before Blender's importer allocates
    for the header's counts (a header claiming 2e9 vertices, a truncated download): its own
    message for those is "unknown error". The declared sizes against the file size first (no
    reading), then the rows themselves: binary ones through a read-only memory map (see
    :func:`_ply_rows_end`), ASCII ones by counting the body's lines."""
    size = path.stat().st_size
    body = size - header_len
    declared = ", ".join(e.describe() for e in elements)
    if fmt == "ascii":
        need = sum(
            e.count * 2 * len(e.props) for e in elements
        )  # a digit and a separator per value
    else:  # every scalar, and the count field of every list (lists may be empty)
        need = sum(e.count * sum(PLY_SIZES[t] for t, _ in e.props) for e in elements)
    if body < need:
        raise InputError(
            path,
            f"truncated body: the header declares {declared} (at least {need} bytes) but the body holds {body} bytes",
        )
    if fmt == "ascii":
        rows = sum(e.count for e in elements)
        lines = 0
        with open(path, "rb") as f:
            f.seek(header_len)
            last = b"\n"
            while chunk := f.read(1 << 22):
                lines += chunk.count(b"\n")
                last = chunk[-1:]
        lines += last != b"\n"
        if lines < rows:
            raise InputError(
                path,
                f"truncated body: the header declares {declared} ({rows} lines) but the body has {lines}",
            )
        return
    endian = "<" if fmt == "binary_little_endian" else ">"
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as body_map:
        offset = header_len
        for e in elements:
            end = _ply_rows_end(body_map, offset, e, endian)
            if end is None:
                raise InputError(
                    path,
                    f"truncated body: the header declares {declared}, but the file ({size} bytes) ends within the {e.describe()}",
                )
            offset = end


_STRUCT_INTS = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}


def _ply_rows_end(buf: mmap.mmap, offset: int, e: PlyElement, endian: str) -> int | None:
    """Where the binary rows of ``e`` starting at ``offset`` end, or None when ``buf`` ends first.
    Lists of one constant length (every triangle mesh) are checked with one strided numpy view;
    rows of varying length (quads and triangles) are walked."""
    size = len(buf)
    layout = [
        (
            PLY_SIZES[t],
            None
            if item is None
            else (struct.Struct(endian + _STRUCT_INTS[PLY_INTS[t]]), PLY_SIZES[item]),
        )
        for t, item in e.props
    ]
    lists = [i for i, (_, lst) in enumerate(layout) if lst is not None]
    scalars = sum(n for n, lst in layout if lst is None)
    if not lists or e.count == 0:
        end = offset + e.count * scalars
        return end if end <= size else None
    if len(lists) == 1:
        i = lists[0]
        count_size, (unpack, item_size) = layout[i][0], layout[i][1]
        pre = sum(n for n, _ in layout[:i])
        if offset + pre + count_size > size:
            return None
        (first,) = unpack.unpack_from(buf, offset + pre)
        row = scalars + count_size + first * item_size
        end = offset + e.count * row
        if end <= size:
            dtype = np.dtype(endian + PLY_INTS[e.props[i][0]])
            counts = np.ndarray(
                (e.count,), dtype=dtype, buffer=buf, offset=offset + pre, strides=(row,)
            )
            constant = bool(np.all(counts == first))
            del counts  # the map cannot close while a view of it exists
            if constant:
                return end
    for _ in range(e.count):
        for n, lst in layout:
            if lst is not None:
                if offset + n > size:
                    return None
                (k,) = lst[0].unpack_from(buf, offset)
                offset += k * lst[1]
            offset += n
    return offset if offset <= size else None


def check_mesh_file(path: Path) -> int | None:
    """Cheap sanity check before Blender's importer runs: exists, known suffix, PLY header and
    body sizes consistent. Returns the PLY's vertex count (None for other formats)."""
    if not path.is_file():
        raise InputError(path, "mesh file is missing")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(
            path, f"unsupported mesh format {suffix!r} (supported: {', '.join(MESH_SUFFIXES)})"
        )
    if suffix == ".ply":
        fmt, elements, header_len = read_ply_header(path)
        vertex = next((e for e in elements if e.name == "vertex"), None)
        if vertex is None:
            raise InputError(path, "PLY header declares no vertices")
        check_ply_body(path, fmt, elements, header_len)
        return vertex.count
    if suffix == ".glb":
        with open(path, "rb") as f:
            if f.read(4) != b"glTF":
                raise InputError(path, "not a binary glTF file (no 'glTF' magic)")
    return None


def _view_near_far(v: ds.View) -> tuple[float, float]:
    return float(v.near), float(v.far)


# ----------------------------------------------------------------------------------------------
# Our formats


def _rgb_path(root: Path, rel: str | None) -> Path | None:
    return None if rel is None else root / rel


def views_from_dataset_views(
    views: list[ds.View],
    image_roots: list[Path],
    cameras_path: Path,
    want_images: bool,
    prefix: str,
) -> list[ViewSpec]:
    out = []
    for i, v in enumerate(views):
        check_blender_camera(v.K, v.width, v.height, cameras_path, f"views[{i}]: ")
        image = None
        if want_images and v.rgb is not None:
            # cameras.json is checked for '..' and absolute paths; symlinks may still lead out.
            candidates = [
                ds.resolve_inside(r, v.rgb, cameras_path, f"views[{i}].rgb") for r in image_roots
            ]
            image = next((c for c in candidates if c.is_file()), None)
            if image is None:
                raise InputError(
                    candidates[0],
                    f"image of views[{i}] in {cameras_path.name} is missing (import with images off to skip it)",
                )
        near, far = _view_near_far(v)
        out.append(ViewSpec(f"{prefix}{i:04d}", v.K, v.c2w, v.width, v.height, image, near, far))
    return out


def _bundle_mesh(bundle: Bundle, textured: bool) -> MeshSpec | None:
    """The bundle's mesh file: with ``textured``, core's textured export (mesh_obj, else mesh_glb)
    when the bundle has one, else ``mesh``; None for a bundle of a method without a mesh.

    Blender's glTF importer turns glTF's +Y up into +Z up, the inverse of
    ``conventions.Z_UP_TO_Y_UP``. core writes mesh.glb with trimesh straight from world (Z-up)
    coordinates, so that turn is undone by ``up_axis_rotation("y")`` after the import."""
    if textured:
        obj, glb = bundle.file("mesh_obj"), bundle.file("mesh_glb")
        if obj is not None:
            return MeshSpec(obj)
        if glb is not None:
            return MeshSpec(glb, cv.up_axis_rotation("y"))
    path = bundle.file("mesh")
    return None if path is None else MeshSpec(path)


def _source_instance_root(bundle: Bundle) -> Path | None:
    """The source instance folder that bundle.json's ``source.dataset``/``source.instance`` name
    (None when it names none). The id must be ``<class>/<instance>`` and stay inside the dataset,
    symlinks included: a bundle may point at its dataset's instance, not at any folder."""
    src = bundle.source or {}
    dataset, instance = src.get("dataset"), src.get("instance")
    if not (isinstance(dataset, str) and isinstance(instance, str)):
        return None
    source = bundle.root / "bundle.json"
    root = ds.resolve_inside(dataset, instance, source, "source.instance")
    ds.check_instance_id(instance, source)
    return root


def _source_instance_images(root: Path | None, n_views: int) -> list[str | None] | None:
    """core's bundles carry the source views without image paths: take them from the source
    dataset instance's cameras.json when it is still there and has the same views."""
    if root is None:
        return None
    try:
        views = ds.read_cameras(root / ds.CAMERAS)
    except DatasetError:
        return None
    if len(views) != n_views:
        return None
    return [v.rgb for v in views]


def read_bundle_spec(
    path: str | os.PathLike[str], want_images: bool = False, textured: bool = True
) -> SceneSpec:
    """A reconstruction bundle (directory or its bundle.json): mesh in the world frame + views."""
    bundle: Bundle = read_bundle(path)
    cams_path = bundle.file("cameras") or bundle.root / ds.CAMERAS
    views = bundle.views()
    src = bundle.source or {}
    mesh = _bundle_mesh(bundle, textured)
    name = f"{bundle.method} {src.get('instance', bundle.root.name)}".strip()
    spec = SceneSpec(
        name=name, source=bundle.root / "bundle.json", meshes=[] if mesh is None else [mesh]
    )
    if mesh is not None and check_mesh_file(mesh.path) == 0:
        # core writes an empty mesh when the occupancy never crosses the threshold: still a bundle
        spec.meshes = []
        spec.warnings.append(
            f"{mesh.path}: the reconstruction is empty (0 vertices); importing the cameras only"
        )
    if not views:
        return spec
    roots = [bundle.root]
    rendered = {
        int(name): path
        for name, path in bundle.view_images().items()
        if name.isdigit() and int(name) < len(views)
    }
    if want_images and rendered:
        # An image method's bundle (SRN): its rendered views go on their cameras; views it did
        # not render (a few-shot fit's inputs) keep no image.
        views = [
            dataclasses.replace(
                v, rgb=str(rendered[i].relative_to(bundle.root)) if i in rendered else None
            )
            for i, v in enumerate(views)
        ]
        spec.views = views_from_dataset_views(views, roots, cams_path, want_images, "view_")
        return spec
    source_root = _source_instance_root(bundle) if want_images else None
    if want_images and all(v.rgb is None for v in views):
        rels = _source_instance_images(source_root, len(views))
        if rels is None or source_root is None:
            spec.warnings.append(
                f"{bundle.root / 'bundle.json'}: its views list no images and the source instance "
                f"{src.get('dataset')}/{src.get('instance')} is not readable: cameras without images"
            )
        else:
            views = [dataclasses.replace(v, rgb=r) for v, r in zip(views, rels, strict=True)]
            roots = [source_root]
            cams_path = source_root / ds.CAMERAS
    elif source_root is not None:
        roots.append(source_root)
    spec.views = views_from_dataset_views(views, roots, cams_path, want_images, "view_")
    return spec


def read_instance_spec(path: str | os.PathLike[str], want_images: bool = False) -> SceneSpec:
    """A dataset instance folder ``<dataset>/<class>/<instance>`` (cameras.json + mesh.ply).

    The mesh is stored in the canonical frame and placed with the instance's ``loc``/``scale``
    (``datagen.dataset.read_frame``: pointcloud.npz, else points.npz; neither is an error);
    cameras are in the world frame.
    """
    root = Path(path)
    if root.name == ds.CAMERAS:
        root = root.parent
    if not root.is_dir():
        raise InputError(root, "instance folder does not exist")
    cams_path = root / ds.CAMERAS
    views = ds.read_cameras(cams_path)
    mesh = root / ds.MESH
    meshes = []
    warnings = []
    if mesh.exists() and check_mesh_file(mesh) == 0:
        warnings.append(f"{mesh}: the mesh is empty (0 vertices); importing the cameras only")
    elif mesh.exists():
        # The mesh is canonical; pointcloud.npz (else points.npz) says where it lies in the world.
        loc, scale = ds.read_frame(root)
        meshes.append(MeshSpec(mesh, cv.canonical_to_world_matrix(loc, scale)))
    else:
        warnings.append(f"{mesh}: no mesh, importing cameras only")
    name = f"{root.parent.name}/{root.name}" if root.parent.name else root.name
    spec = SceneSpec(name=name, source=cams_path, meshes=meshes, warnings=warnings)
    spec.views = views_from_dataset_views(views, [root], cams_path, want_images, "view_")
    return spec


# ----------------------------------------------------------------------------------------------
# NeRF / nerfstudio / instant-ngp transforms.json

NERF_SPLITS = ("train", "val", "test")


def _num(d: dict[str, Any], key: str, path: Path, where: str) -> float | None:
    if key not in d:
        return None
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(path, f"{where}{key!r} must be a finite number, got {v!r}")
    return float(v)


def resolve_reference(
    folder: Path, ref: str, source: Path, what: str, root: str | os.PathLike[str] | None = None
) -> Path:
    """The file that ``ref`` (read from ``source``, e.g. its ``frames[3].file_path``) names,
    relative to ``folder`` (the file's own folder), refused (InputError naming ``source`` and
    ``what``) unless it resolves, symlinks included, inside ``root``: by default ``folder``
    itself, so a transforms.json can never make Blender open ``../../etc/passwd``. A ``root``
    chosen by the user (``ImportOptions.file_root``) may sit above ``folder``, and then ``..``
    and absolute references that stay under it are allowed."""
    if root is None:
        return ds.resolve_inside(folder, ref, source, what)
    base = Path(os.path.abspath(root))
    joined = Path(os.path.normpath(os.path.join(os.path.abspath(folder), ref)))
    if not joined.is_relative_to(base):
        raise InputError(
            source, f"{what} {ref!r} names {joined}, outside the chosen file root {base}"
        )
    real, real_base = joined.resolve(), base.resolve()
    if real != real_base and not real.is_relative_to(real_base):
        raise InputError(
            source, f"{what} {ref!r} resolves to {real}, outside the chosen file root {base}"
        )
    return joined


def _resolve_nerf_image(
    folder: Path, file_path: str, source: Path, what: str, root: str | None
) -> Path:
    """The image ``file_path`` names (each candidate kept inside the root, see above)."""
    p = resolve_reference(folder, file_path, source, what, root)
    if p.suffix.lower() in IMAGE_SUFFIXES or p.is_file():
        return p
    # The original NeRF synthetic files omit the extension ("./train/r_0").
    for suffix in (".png", ".jpg", ".jpeg"):
        q = resolve_reference(folder, file_path + suffix, source, what, root)
        if q.is_file():
            return q
    return resolve_reference(folder, file_path + ".png", source, what, root)


def export_frame(doc: dict[str, Any], path: Path) -> np.ndarray | None:
    """The similarity that takes a transforms.json's world back to its dataset's, when the file is
    one of our NeRF exports (``neural_scenes`` block: export world = ``scene_scale`` *
    (``up_axis_rotation(up_axis)`` @ dataset world), ``datagen.exporters.nerf``), else None."""
    meta = doc.get("neural_scenes")
    if meta is None:
        return None
    if not isinstance(meta, dict):
        raise InputError(path, f"neural_scenes must be an object, got {type(meta).__name__}")
    scale = _num(meta, "scene_scale", path, "neural_scenes.")
    scale = 1.0 if scale is None else scale
    if not scale > 0:
        raise InputError(path, f"neural_scenes.scene_scale must be a positive number, got {scale}")
    up_axis = meta.get("up_axis", "z")
    if up_axis not in cv.UP_AXES:
        raise InputError(
            path, f"neural_scenes.up_axis must be one of {list(cv.UP_AXES)}, got {up_axis!r}"
        )
    return cv.similarity(1.0 / scale, cv.up_axis_rotation(up_axis)[:3, :3].T)


def _nerf_pose(T: np.ndarray, path: Path, where: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``(c2w, camera-object scale or None)`` of a ``transform_matrix`` (Blender ``matrix_world``).

    A matrix with a positive scale (uniform or not) on its axes is what BlenderNeRF writes for a
    scaled camera object; Blender renders that camera as the unscaled one, so the scale is removed
    (``conventions.pose_without_scale``). Shear and mirrors are refused: no camera renders them."""
    try:
        return cv.matrix_world_to_c2w(T), None
    except cv.ConventionError as rigid:
        try:
            pose, scale = cv.pose_without_scale(T)
        except cv.ConventionError as e:
            raise InputError(
                path, f"{where}transform_matrix: {rigid}; it is not a scaled camera either: {e}"
            ) from None
        return cv.matrix_world_to_c2w(pose), scale


def parse_nerf_doc(
    doc: Any, path: Path, want_images: bool, prefix: str = "", root: str | None = None
) -> tuple[list[ViewSpec], list[str]]:
    """Validate one parsed transforms.json; intrinsics may be global or per frame. Every
    ``file_path`` must stay inside ``root`` (default: the file's folder; see resolve_reference),
    with images off too: the path also names the camera and may give its size.

    Accepted with a warning, as Blender itself would render them (BlenderNeRF writes both):
    ``w``/``h`` that are not whole pixels (a resolution percentage) are truncated as Blender's
    renderer does and K rescaled to that size (``conventions.K_at_rendered_size``); a
    ``transform_matrix`` of a scaled camera object has its scale removed. One of our own exports
    (``neural_scenes.scene_scale`` / ``up_axis``) is brought back to its dataset's world."""
    if not isinstance(doc, dict):
        raise InputError(path, "top level must be a JSON object")
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise InputError(path, "needs a non-empty 'frames' list")
    warnings = []
    distortion = [k for k in ("k1", "k2", "k3", "k4", "p1", "p2") if _num(doc, k, path, "")]
    if distortion:
        warnings.append(f"{path}: lens distortion ({', '.join(distortion)}) is ignored")
    back = export_frame(doc, path)
    fractional: dict[tuple[float, float], list[int]] = {}
    scaled: list[tuple[int, np.ndarray]] = []
    views = []
    for i, fr in enumerate(frames):
        where = f"frames[{i}]."
        if not isinstance(fr, dict):
            raise InputError(path, f"frames[{i}] must be an object")
        if "transform_matrix" not in fr:
            raise InputError(path, f"{where}transform_matrix is missing")
        try:
            T = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InputError(
                path, f"{where}transform_matrix must be a 4x4 numeric matrix ({e})"
            ) from None
        c2w, obj_scale = _nerf_pose(T, path, where)
        if obj_scale is not None:
            scaled.append((i, obj_scale))
        if back is not None:
            c2w = cv.transform_pose(c2w, back)

        def get(key: str, fr: dict = fr, where: str = where) -> float | None:
            v = _num(fr, key, path, where)
            return _num(doc, key, path, "") if v is None else v

        file_path = fr.get("file_path")
        if file_path is not None and not isinstance(file_path, str):
            raise InputError(path, f"{where}file_path must be a string")
        image = (
            _resolve_nerf_image(path.parent, file_path, path, f"{where}file_path", root)
            if file_path
            else None
        )
        w, h = get("w"), get("h")
        if w is None or h is None:
            if image is None or not image.is_file():
                raise InputError(
                    image or path,
                    f"{where}: no w/h in {path.name} and the image to read the size from is missing",
                )
            w, h = image_size(image)
        if not (w >= 1 and h >= 1):
            raise InputError(path, f"{where}w and h must be at least 1 pixel, got {w}, {h}")
        fl_x, fl_y = get("fl_x"), get("fl_y")
        if fl_x is None and fl_y is None:
            ax, ay = get("camera_angle_x"), get("camera_angle_y")
            if ax is None and ay is None:
                raise InputError(path, f"{where}: no intrinsics (fl_x/fl_y or camera_angle_x)")
            if ax is not None:
                if not 0 < ax < math.pi:
                    raise InputError(path, f"camera_angle_x must be in (0, pi) radians, got {ax}")
                fl_x = 0.5 * w / math.tan(0.5 * ax)
            if ay is not None:
                if not 0 < ay < math.pi:
                    raise InputError(path, f"camera_angle_y must be in (0, pi) radians, got {ay}")
                fl_y = 0.5 * h / math.tan(0.5 * ay)
        fl_x = fl_x if fl_x is not None else fl_y
        fl_y = fl_y if fl_y is not None else fl_x
        cx, cy = get("cx"), get("cy")
        K = np.array(
            [
                [fl_x, 0.0, w / 2.0 if cx is None else cx],
                [0.0, fl_y, h / 2.0 if cy is None else cy],
                [0.0, 0.0, 1.0],
            ]
        )
        try:
            # Blender renders int(w) x int(h) pixels over the sensor: K follows (whole sizes: as is).
            K, W, H = cv.K_at_rendered_size(K, w, h)
        except cv.ConventionError as e:
            raise InputError(path, f"{where}: {e}") from None
        if (W, H) != (w, h):
            fractional.setdefault((w, h), []).append(i)
        check_resolution(W, H, path, f"frames[{i}]: ")
        check_blender_camera(K, W, H, path, f"frames[{i}]: ")
        if want_images:
            if image is None:
                raise InputError(
                    path, f"{where}file_path is missing (import with images off to skip images)"
                )
            check_image(image, f"{path.name} {where}file_path")
        name = Path(file_path).stem if file_path else f"frame_{i:04d}"
        views.append(ViewSpec(f"{prefix}{name}", K, c2w, W, H, image if want_images else None))
    for (w, h), idx in fractional.items():
        warnings.append(
            f"{path}: {_frames(idx, len(frames))} w x h = {w:g} x {h:g} is not a whole number of pixels "
            f"(a resolution percentage, as BlenderNeRF writes it); Blender renders {int(w)} x {int(h)} "
            "pixels, so the cameras were imported at that size with K rescaled to it"
        )
    if scaled:
        i, scale = scaled[0]
        warnings.append(
            f"{path}: {_frames([j for j, _ in scaled], len(frames))} transform_matrix carries a camera-object "
            f"scale (frames[{i}]: {', '.join(f'{x:.6g}' for x in scale)}; BlenderNeRF writes it for a scaled "
            "camera); Blender renders a scaled camera as the unscaled one, so the scale was removed"
        )
    return views, warnings


def _frames(indices: list[int], total: int) -> str:
    """'frames[3]:', 'all 12 frames:' or '5 of 12 frames (first frames[2]):' for a warning."""
    if len(indices) == 1:
        return f"frames[{indices[0]}]:"
    if len(indices) == total:
        return f"all {total} frames:"
    return f"{len(indices)} of {total} frames (first frames[{indices[0]}]):"


def read_nerf_spec(
    path: str | os.PathLike[str],
    want_images: bool = False,
    root: str | os.PathLike[str] | None = None,
) -> SceneSpec:
    """A transforms.json, or a folder with transforms.json or transforms_{train,val,test}.json
    (each split becomes its own sub-collection). The images and ``ply_file_path`` must lie
    inside ``root`` (default: each transforms.json's own folder)."""
    root = None if root is None or str(root) == "" else str(root)
    path = Path(path)
    if path.is_dir():
        files = [path / "transforms.json"] if (path / "transforms.json").is_file() else []
        files = files or [
            path / f"transforms_{s}.json"
            for s in NERF_SPLITS
            if (path / f"transforms_{s}.json").is_file()
        ]
        if not files:
            raise InputError(
                path, "no transforms.json or transforms_{train,val,test}.json in this folder"
            )
    else:
        files = [path]
    spec = SceneSpec(name=path.stem if path.is_file() else path.name, source=files[0])
    for f in files:
        doc = ds.read_json(f)
        split = f.stem.removeprefix("transforms_") if f.stem.startswith("transforms_") else ""
        views, warnings = parse_nerf_doc(
            doc, f, want_images, prefix=f"{split}_" if split else "", root=root
        )
        spec.warnings += warnings
        if split and len(files) > 1:
            spec.groups[split] = views
        else:
            spec.views += views
        ply = doc.get("ply_file_path") if isinstance(doc, dict) else None
        if ply is not None and not isinstance(ply, str):
            raise InputError(f, "ply_file_path must be a string")
        if ply:  # nerfstudio's optional point cloud, in the same world frame
            mesh = resolve_reference(f.parent, ply, f, "ply_file_path", root)
            check_mesh_file(mesh)
            back = export_frame(doc, f)
            spec.meshes.append(MeshSpec(mesh) if back is None else MeshSpec(mesh, back))
    return spec


# ----------------------------------------------------------------------------------------------
# SRN


def _read_numbers(path: Path) -> list[list[float]]:
    if not path.is_file():
        raise InputError(path, "file is missing")
    try:
        text = path.read_text(encoding="utf-8")
        return [[float(x) for x in line.split()] for line in text.splitlines() if line.strip()]
    except (UnicodeDecodeError, ValueError) as e:
        raise InputError(path, f"expected whitespace-separated numbers ({e})") from None


def parse_srn_intrinsics(path: Path) -> tuple[np.ndarray, int, int]:
    """``intrinsics.txt``: ``f cx cy 0`` / grid barycentre / scale / ``H W`` -> (K in OUR pixel
    convention, W, H)."""
    rows = _read_numbers(path)
    if len(rows) < 4 or len(rows[0]) < 3 or len(rows[3]) < 2:
        raise InputError(path, "expected 4 lines: 'f cx cy 0', 'x y z', 'scale', 'H W'")
    f, cx, cy = rows[0][:3]
    H, W = rows[3][:2]
    if f <= 0 or H <= 0 or W <= 0 or H != int(H) or W != int(W):
        raise InputError(path, f"needs f > 0 and positive integer H W, got f={f}, H={H}, W={W}")
    K_int = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return cv.K_from_integer_centres(K_int), int(W), int(H)


def read_srn_spec(path: str | os.PathLike[str], want_images: bool = False) -> SceneSpec:
    """An SRN instance folder: ``intrinsics.txt``, ``pose/*.txt`` (OpenCV c2w, 16 numbers),
    ``rgb/*.png``. When the images' size differs from intrinsics.txt's ``H W`` (SRN ships
    intrinsics for another resolution), K is rescaled to the images, as the SRN loaders do."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, "SRN folder does not exist")
    K, W, H = parse_srn_intrinsics(root / "intrinsics.txt")
    pose_dir = root / "pose"
    poses = sorted(pose_dir.glob("*.txt")) if pose_dir.is_dir() else []
    if not poses:
        raise InputError(pose_dir, "no pose/*.txt files")
    rgb_dir = root / "rgb"
    views = []
    first_image = next(
        (p for ext in (".png", ".jpg") for p in sorted(rgb_dir.glob(f"*{ext}"))), None
    )
    if first_image is not None:
        iw, ih = image_size(first_image)
        if (iw, ih) != (W, H):
            # Continuous pixel coordinates with the pixel-edge origin scale linearly.
            s = np.diag([iw / W, ih / H, 1.0])
            K, W, H = s @ K, iw, ih
    check_blender_camera(K, W, H, root / "intrinsics.txt" if first_image is None else first_image)
    for p in poses:
        nums = [x for row in _read_numbers(p) for x in row]
        if len(nums) != 16:
            raise InputError(
                p, f"expected 16 numbers (a 4x4 camera-to-world matrix), got {len(nums)}"
            )
        try:
            c2w = cv.check_c2w(np.array(nums).reshape(4, 4))
        except cv.ConventionError as e:
            raise InputError(p, str(e)) from None
        image = None
        if want_images:
            image = next(
                (
                    rgb_dir / f"{p.stem}{ext}"
                    for ext in (".png", ".jpg")
                    if (rgb_dir / f"{p.stem}{ext}").is_file()
                ),
                None,
            )
            if image is None:
                raise InputError(
                    rgb_dir / f"{p.stem}.png",
                    "image is missing (import with images off to skip images)",
                )
        views.append(ViewSpec(f"view_{p.stem}", K, c2w, W, H, image))
    return SceneSpec(name=root.name, source=root / "intrinsics.txt", views=views)


__all__ = [
    "DatasetError",
    "InputError",
    "MeshSpec",
    "SceneSpec",
    "ViewSpec",
    "check_blender_camera",
    "check_mesh_file",
    "check_ply_body",
    "check_resolution",
    "image_size",
    "parse_nerf_doc",
    "parse_srn_intrinsics",
    "read_bundle_spec",
    "read_instance_spec",
    "read_nerf_spec",
    "read_ply_header",
    "read_srn_spec",
    "resolve_reference",
]
