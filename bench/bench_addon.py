"""Import speed of the Blender add-on: a bundle of 1,000 cameras and a 1M-face mesh, against
importing the same mesh alone with Blender's PLY importer, in the same run.

    .venv/bin/python bench/bench_addon.py [--faces 1000000] [--cameras 1000] [--repeat 3]
    .venv-bpy5/bin/python bench/bench_addon.py

Loads the add-on from this checkout (``blender_addon/cli.py``'s loader: the same code the zip
ships). Each measurement starts from an empty scene (``wm.read_homefile(use_empty=True)``); the
best of ``--repeat`` runs is reported (the machine is shared and noisy). Prints one table and the
ratio bundle / mesh-alone; the difference is what the add-on adds (parsing cameras.json,
validating, 1,000 camera objects, frustum sizing, the rollback snapshot).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def grid_mesh(faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A wavy height field with at least ``faces`` triangles, inside the unit cube."""
    n = int(np.ceil(np.sqrt(faces / 2))) + 1  # (n-1)^2 quads, two triangles each
    u = np.linspace(-0.5, 0.5, n)
    x, y = np.meshgrid(u, u)
    z = 0.05 * np.sin(12 * x) * np.cos(9 * y)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).reshape(-1)
    b, c, d = a + 1, a + n, a + n + 1
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return verts, tris


def write_ply(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    rec = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, faces
    path.write_bytes(header + verts.astype("<f4").tobytes() + rec.tobytes())


def make_bundle(root: Path, faces: int, cameras: int) -> tuple[Path, int]:
    from datagen import conventions as cv
    from datagen.bundle import bundle_json, write_bundle_json
    from datagen.dataset import View, write_cameras

    root.mkdir(parents=True, exist_ok=True)
    verts, tris = grid_mesh(faces)
    write_ply(root / "mesh.ply", verts, tris)
    rng = np.random.default_rng(0)
    K = cv.K_from_fov(40.0, 128, 128)
    views = []
    for _ in range(cameras):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        d[2] = abs(np.clip(d[2], -0.95, 0.95))
        eye = d / np.linalg.norm(d) * rng.uniform(1.6, 2.0)
        views.append(
            View(K=K, c2w=cv.look_at(eye, np.zeros(3)), width=128, height=128, near=0.5, far=3.0)
        )
    write_cameras(root / "cameras.json", views)
    doc = bundle_json(
        method="bench", files={"mesh": "mesh.ply", "cameras": "cameras.json"}, source={}, config={},
        metrics={}, versions={}, seed=0,
    )  # fmt: skip
    write_bundle_json(root, doc)
    return root, len(tris)


def load_addon():
    spec = importlib.util.spec_from_file_location("ns_cli", ROOT / "blender_addon" / "cli.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    return cli, cli.load_from_tree(ROOT)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--faces", type=int, default=1_000_000)
    ap.add_argument("--cameras", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="ns-bench-user-"))

    import bpy

    cli, addon = load_addon()
    importers = importlib.import_module(f"{addon.__name__}.importers")
    with tempfile.TemporaryDirectory(prefix="ns-bench-") as tmp:
        bundle, n_faces = make_bundle(Path(tmp) / "bundle", args.faces, args.cameras)
        mesh = bundle / "mesh.ply"

        def mesh_alone() -> None:
            bpy.ops.wm.ply_import(filepath=str(mesh), forward_axis="Y", up_axis="Z")

        def whole_bundle() -> None:
            res = importers.import_bundle(bundle, bpy.context, importers.ImportOptions())
            assert len(res.cameras) == args.cameras and len(res.meshes[0].data.polygons) == n_faces

        def cameras_only() -> None:
            res = importers.import_bundle(
                bundle, bpy.context, importers.ImportOptions(import_mesh=False)
            )
            assert len(res.cameras) == args.cameras

        cases = {"PLY importer, mesh alone": mesh_alone, "import_bundle, mesh + cameras": whole_bundle,
                 "import_bundle, cameras only": cameras_only}  # fmt: skip
        best = dict.fromkeys(cases, float("inf"))
        bpy.ops.wm.read_homefile(use_empty=True)
        mesh_alone()  # warm the file cache and the importer
        for _ in range(args.repeat):
            for name, fn in cases.items():
                bpy.ops.wm.read_homefile(use_empty=True)
                t = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t)
        bpy.ops.wm.read_homefile(use_empty=True)

    print(
        f"bpy {bpy.app.version_string}; {n_faces:,} faces, {args.cameras:,} cameras; best of {args.repeat}"
    )
    for name, t in best.items():
        print(f"  {name:32s} {t:8.3f} s")
    ratio = best["import_bundle, mesh + cameras"] / best["PLY importer, mesh alone"]
    print(f"  ratio bundle / mesh alone        {ratio:8.2f}x")
    cli.unload(addon)  # bpy 4.5 hangs at exit with classes still registered
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
