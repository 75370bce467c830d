"""Bench: textured export (decimate, xatlas unwrap, bake from views): seconds per object and
held-out PSNR on the dataset's real (Cycles) renders, against baselines in the same run.

Each instance's ground-truth mesh (moved to the world frame) is textured from its own views,
holding out every ``--holdout``-th view; the held-out views are re-rendered from the baked mesh
(4x4 supersampled, coverage filtered with the dataset's Cycles pixel filter, composited on white)
and compared with the dataset's images composited on white: PSNR (dB) over the whole image, as
NeRF-style evaluations report it, and over the foreground (pixels the object fully covers in the
dataset's image). Variants, all from the same views in the same run:

- ``texture``: this pipeline (``core.texture.texture_mesh``);
- ``aliased``: the same texture re-rendered with one sample per pixel (how it was measured before);
- ``no reweight``: the bake without its outlier re-weighting pass (one weighted mean);
- ``no depth``: the texture baked without the depth test (every view that faces a texel);
- ``vertex``: per-vertex colours, no UVs (same visibility and weights, colours at the vertices).

Prints a markdown table per object and variant, then means per variant with the difference to
``texture`` in dB and as an MSE ratio, and seconds per object with their ratio.

    .venv/bin/python bench/bench_texture.py [DATASET] [--max-faces 20000] [--split test|all]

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
from core.texture import (  # noqa: E402
    BakeOptions,
    bake_texture,
    bake_vertex_colours,
    load_view_images,
    over_background,
    render_textured_rgba,
    render_vertex_colours_rgba,
    texture_mesh,
    view_filter_width,
)
from datagen.dataset import Dataset, composite  # noqa: E402

DEFAULT_DATASET = ROOT / "out" / "demo" / "dataset"
VARIANTS = ("texture", "aliased", "no reweight", "no depth", "vertex")
SUPERSAMPLE = 4


def _scores(render, test) -> tuple[list[float], list[float]]:
    """Whole-image and foreground PSNR of ``render(view) -> (H, W, 4)`` on the test views."""
    whole, fg = [], []
    for v in test:
        img = over_background(render(v))
        gt = composite(np.round(v.rgba * 255).astype(np.uint8))
        whole.append(psnr(img, gt))
        mask = v.rgba[..., 3] > 0.99
        fg.append(psnr(img[mask], gt[mask]) if mask.any() else float("nan"))
    return whole, fg


def bench_one(
    vertices,
    faces,
    views,
    holdout: int,
    max_faces: int,
    size: int,
    filter_width: float | None,
    variants=VARIANTS,
) -> dict:
    """{variant: {"seconds", "whole", "fg" (lists per held-out view)}, "faces_in", "faces",
    stage seconds, "coverage", "views"} for one object."""
    train = [v for i, v in enumerate(views) if i % holdout != holdout - 1]
    test = [v for i, v in enumerate(views) if i % holdout == holdout - 1]
    t0 = time.perf_counter()
    tm = texture_mesh(vertices, faces, train, max_faces=max_faces, size=size)
    seconds = time.perf_counter() - t0
    m = tm.mesh

    def textured(texture, supersample=SUPERSAMPLE, fw=filter_width):
        return lambda v: render_textured_rgba(
            m.vertices, m.faces, m.uv, texture, v.K, v.c2w, v.width, v.height, supersample, fw
        )

    out: dict = {
        "faces_in": tm.faces_in,
        "faces": len(m.faces),
        **tm.seconds,
        "coverage": tm.bake.stats["coverage"],
        "views": len(train),
    }
    for name in variants:
        t = time.perf_counter()
        if name == "texture":
            render, sec = textured(tm.bake.texture), seconds
        elif name == "aliased":
            render, sec = textured(tm.bake.texture, 1, None), seconds
        elif name in ("no reweight", "no depth"):
            kw = {"reweight": 0} if name == "no reweight" else {"depth_tolerance_px": 1e9}
            tex = bake_texture(m, train, size=size, **kw).texture
            # Same decimation and unwrap as ``texture``: only the bake is timed again.
            sec = tm.seconds["decimate"] + tm.seconds["unwrap"] + time.perf_counter() - t
            render = textured(tex)
        elif name == "vertex":
            from core.texture import decimate

            v_, f_ = decimate(vertices, faces, max_faces)
            colours = bake_vertex_colours(v_, f_, train, BakeOptions())
            sec = time.perf_counter() - t

            def render(v, v_=v_, f_=f_, colours=colours):
                return render_vertex_colours_rgba(
                    v_, f_, colours, v.K, v.c2w, v.width, v.height, SUPERSAMPLE, filter_width
                )
        else:
            raise ValueError(name)
        whole, fg = _scores(render, test)
        out[name] = {"seconds": sec, "whole": whole, "fg": fg}
    return out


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
    print(
        f"\n### xatlas against face count (marching cubes at {resolution}^3: {len(mesh.faces)} faces)\n"
    )
    print("| faces | decimate s | unwrap s |")
    print("|---:|---:|---:|")
    for n in face_counts:
        t0 = time.perf_counter()
        v, f = decimate(mesh.vertices, mesh.faces, n)
        t1 = time.perf_counter()
        unwrap(v, f, 1024)
        print(f"| {len(f)} | {t1 - t0:.2f} | {time.perf_counter() - t1:.2f} |", flush=True)


def _fmt(xs: list[float]) -> str:
    return f"{np.mean(xs):.2f} ({np.min(xs):.2f})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("dataset", nargs="?", default=str(DEFAULT_DATASET))
    p.add_argument("--split", default="test", help="split to bench, or 'all' (default: test)")
    p.add_argument("--max-instances", type=int, default=4)
    p.add_argument("--max-faces", type=int, nargs="+", default=[20_000])
    p.add_argument("--texture-size", type=int, default=1024)
    p.add_argument("--holdout", type=int, default=4, help="hold out every N-th view (default 4)")
    p.add_argument(
        "--variants",
        nargs="+",
        choices=VARIANTS,
        default=list(VARIANTS),
        help="what to compare (default: all)",
    )
    p.add_argument("--bundles", nargs="+", help="texture these reconstruction bundles instead")
    p.add_argument(
        "--subdivide",
        type=int,
        default=0,
        help="subdivide each mesh K times first (4^K faces, same surface), to time "
        "decimation and unwrapping on meshes as dense as marching-cubes output",
    )
    p.add_argument(
        "--unwrap-scaling",
        type=int,
        nargs="*",
        metavar="FACES",
        help="also time xatlas on a marching-cubes mesh decimated to these face counts "
        "(default 5000 20000 80000 when given without values)",
    )
    args = p.parse_args(argv)
    if args.unwrap_scaling is not None:
        unwrap_scaling(args.unwrap_scaling or [5_000, 20_000, 80_000])
        if not Path(args.dataset).is_dir():
            return 0
    if not Path(args.dataset).is_dir():
        print(
            f"error: {args.dataset}: no dataset (render one: python -m datagen render {args.dataset})",
            file=sys.stderr,
        )
        return 1
    import trimesh

    from datagen.bundle import read_bundle

    dataset = Dataset(args.dataset)
    objects = []
    if args.bundles:
        for path in args.bundles:
            b = read_bundle(path)
            mesh = trimesh.load(b.mesh_path, process=False, force="mesh")
            objects.append(
                (f"{b.method}:{b.source['instance']}", mesh, dataset.instance(b.source["instance"]))
            )
    else:
        split = None if args.split == "all" else args.split
        for inst in dataset.instances(split)[: args.max_instances]:
            pts = inst.load_points()
            objects.append((inst.id, to_world(inst.load_mesh(), pts.loc, pts.scale), inst))
    variants = ["texture", *[v for v in args.variants if v != "texture"]]
    s = dataset.settings
    print(
        f"## Textured export on `{args.dataset}` ({'bundles' if args.bundles else 'ground-truth meshes'}, "
        f"{s.get('resolution')} px, {s.get('samples')} spp, lights "
        f"{'randomised' if s.get('randomize_lights') else 'default'}, texture {s.get('texture')}; "
        f"{args.texture_size}^2 atlas, every {args.holdout}th view held out"
        + (f", meshes subdivided {args.subdivide}x" if args.subdivide else "")
        + ")\n"
    )
    print(
        "PSNR in dB against the held-out images on white: mean over the held-out views (worst).\n"
    )
    print(
        "| object | faces in | max faces | faces | variant | seconds | coverage | whole-image PSNR | foreground PSNR |"
    )
    print("|---|---:|---:|---:|---|---:|---:|---:|---:|")
    results: dict[int, list[dict]] = {}
    for name, mesh, inst in objects:
        for _ in range(args.subdivide):
            mesh = mesh.subdivide()
        views = load_view_images(inst)
        fw = view_filter_width(inst)
        for mf in args.max_faces:
            r = bench_one(
                mesh.vertices, mesh.faces, views, args.holdout, mf, args.texture_size, fw, variants
            )
            results.setdefault(mf, []).append(r)
            for k, var in enumerate(variants):
                x = r[var]
                head = (
                    f"| {name} | {r['faces_in']} | {mf} | {r['faces']} " if k == 0 else "| | | | "
                )
                cov = f"{r['coverage']:.3f}" if k == 0 else ""
                print(
                    f"{head}| {var} | {x['seconds']:.2f} | {cov} | {_fmt(x['whole'])} | "
                    f"{_fmt(x['fg'])} |",
                    flush=True,
                )
            print(
                f"<!-- {name}: decimate {r['decimate']:.2f} s, unwrap {r['unwrap']:.2f} s, "
                f"bake {r['bake']:.2f} s, {r['views']} views -->",
                flush=True,
            )
    for mf, rs in results.items():
        n_views = sum(len(r["texture"]["whole"]) for r in rs)
        print(f"\n### Means over {len(rs)} objects, {n_views} held-out views (max faces {mf})\n")
        print(
            "| variant | s per object | s ratio | whole PSNR | Δ whole dB | MSE ratio | foreground PSNR | Δ fg dB | fg MSE ratio |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        base = {k: np.mean([x for r in rs for x in r["texture"][k]]) for k in ("whole", "fg")}
        base_s = np.mean([r["texture"]["seconds"] for r in rs])
        for var in variants:
            sec = np.mean([r[var]["seconds"] for r in rs])
            w = np.mean([x for r in rs for x in r[var]["whole"]])
            f = np.mean([x for r in rs for x in r[var]["fg"]])
            dw, df = w - base["whole"], f - base["fg"]
            print(
                f"| {var} | {sec:.2f} | {sec / base_s:.2f} | {w:.2f} | {dw:+.2f} | "
                f"{10 ** (-dw / 10):.2f} | {f:.2f} | {df:+.2f} | {10 ** (-df / 10):.2f} |"
            )
        print(
            "\nMSE ratio: the variant's mean squared error over the texture's (from the mean PSNRs); "
            "s ratio: its seconds over the texture's."
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
