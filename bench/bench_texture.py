"""Bench: textured export (decimate, xatlas unwrap, bake from views), seconds per object.

Each instance's ground-truth mesh (moved to the world frame) is textured from its own views,
holding out every ``--holdout``-th view; the held-out views are then re-rendered from the baked
mesh and compared with the dataset's images on the foreground (PSNR, dB). Prints a markdown
table: faces before/after decimation, seconds for each stage, texel coverage, held-out PSNR.

    .venv/bin/python bench/bench_texture.py [DATASET] [--max-faces 5000 20000] [--split test]

DATASET defaults to out/demo/dataset. With ``--bundles DIR ...`` it textures reconstruction
bundles instead (their meshes, their source instances' views).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.bundle import to_world  # noqa: E402
from core.metrics import psnr  # noqa: E402
from core.texture import load_view_images, render_textured, texture_mesh  # noqa: E402
from datagen.dataset import Dataset, composite  # noqa: E402

DEFAULT_DATASET = ROOT / "out" / "demo" / "dataset"


def bench_one(vertices, faces, views, holdout: int, max_faces: int, size: int) -> dict:
    train = [v for i, v in enumerate(views) if i % holdout != holdout - 1]
    test = [v for i, v in enumerate(views) if i % holdout == holdout - 1]
    t0 = time.perf_counter()
    tm = texture_mesh(vertices, faces, train, max_faces=max_faces, size=size)
    seconds = time.perf_counter() - t0
    scores = []
    for v in test:
        img, mask = render_textured(tm.mesh.vertices, tm.mesh.faces, tm.mesh.uv, tm.bake.texture,
                                    v.K, v.c2w, v.width, v.height)
        fg = mask & (v.rgba[..., 3] > 0.99)
        if fg.any():
            gt = composite(np.round(v.rgba * 255).astype(np.uint8))
            scores.append(psnr(img[fg], gt[fg]))
    return {"faces_in": tm.faces_in, "faces": len(tm.mesh.faces), **tm.seconds, "wall": seconds,
            "coverage": tm.bake.stats["coverage"],
            "psnr": float(np.mean(scores)) if scores else float("nan"), "views": len(train)}


def unwrap_scaling(face_counts: list[int], resolution: int = 257) -> None:
    """xatlas seconds against face count, on an analytic box-and-sphere union extracted by dense
    marching cubes (a mesh like a reconstruction's) and decimated to each count."""
    from core.extract import extract_mesh
    from core.texture import decimate, unwrap

    def occupancy(p: np.ndarray) -> np.ndarray:
        q = np.abs(p) - np.array([0.4, 0.25, 0.3])
        box = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        ball = np.linalg.norm(p - [0.2, 0.1, 0.2], axis=1) - 0.25
        return 1 / (1 + np.exp(100 * np.minimum(box, ball)))

    mesh = extract_mesh(occupancy, method="dense", resolution=resolution)
    print(f"\n### xatlas against face count (marching cubes at {resolution}^3: {len(mesh.faces)} faces)\n")
    print("| faces | decimate s | unwrap s |")
    print("|---:|---:|---:|")
    for n in face_counts:
        t0 = time.perf_counter()
        v, f = decimate(mesh.vertices, mesh.faces, n)
        t1 = time.perf_counter()
        unwrap(v, f, 1024)
        print(f"| {len(f)} | {t1 - t0:.2f} | {time.perf_counter() - t1:.2f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", nargs="?", default=str(DEFAULT_DATASET))
    p.add_argument("--split", default="test")
    p.add_argument("--max-instances", type=int, default=4)
    p.add_argument("--max-faces", type=int, nargs="+", default=[5_000, 20_000])
    p.add_argument("--texture-size", type=int, default=1024)
    p.add_argument("--holdout", type=int, default=4, help="hold out every N-th view (default 4)")
    p.add_argument("--bundles", nargs="+", help="texture these reconstruction bundles instead")
    p.add_argument("--subdivide", type=int, default=0,
                   help="subdivide each mesh K times first (4^K faces, same surface), to time "
                   "decimation and unwrapping on meshes as dense as marching-cubes output")
    p.add_argument("--unwrap-scaling", type=int, nargs="*", metavar="FACES",
                   help="also time xatlas on a marching-cubes mesh decimated to these face counts "
                   "(default 5000 20000 80000 when given without values)")
    args = p.parse_args(argv)
    if args.unwrap_scaling is not None:
        unwrap_scaling(args.unwrap_scaling or [5_000, 20_000, 80_000])
        if not Path(args.dataset).is_dir():
            return 0
    if not Path(args.dataset).is_dir():
        print(f"error: {args.dataset}: no dataset (render one: python -m datagen render {args.dataset})",
              file=sys.stderr)
        return 1
    import trimesh

    from datagen.bundle import read_bundle

    dataset = Dataset(args.dataset)
    objects = []
    if args.bundles:
        for path in args.bundles:
            b = read_bundle(path)
            mesh = trimesh.load(b.mesh_path, process=False, force="mesh")
            objects.append((f"{b.method}:{b.source['instance']}", mesh,
                            dataset.instance(b.source["instance"])))
    else:
        for inst in dataset.instances(args.split)[: args.max_instances]:
            pts = inst.load_points()
            objects.append((inst.id, to_world(inst.load_mesh(), pts.loc, pts.scale), inst))
    print(f"## Textured export on `{args.dataset}` ({'bundles' if args.bundles else 'ground-truth meshes'}, "
          f"{args.texture_size}^2 atlas, every {args.holdout}th view held out"
          + (f", meshes subdivided {args.subdivide}x" if args.subdivide else "") + ")\n")
    print("| object | faces in | max faces | faces | decimate s | unwrap s | bake s | total s | coverage | held-out PSNR |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    totals: dict[int, list[float]] = {}
    for name, mesh, inst in objects:
        for _ in range(args.subdivide):
            mesh = mesh.subdivide()
        views = load_view_images(inst)
        for mf in args.max_faces:
            r = bench_one(mesh.vertices, mesh.faces, views, args.holdout, mf, args.texture_size)
            totals.setdefault(mf, []).append(r["total"])
            print(f"| {name} | {r['faces_in']} | {mf} | {r['faces']} | {r['decimate']:.2f} | "
                  f"{r['unwrap']:.2f} | {r['bake']:.2f} | {r['total']:.2f} | {r['coverage']:.3f} | "
                  f"{r['psnr']:.2f} |", flush=True)
    print()
    for mf, t in totals.items():
        print(f"max faces {mf}: {np.mean(t):.2f} s per object (mean of {len(t)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
