"""Renderer benchmark: throughput vs a plain per-view loop, instance overhead, memory, exactness.

    .venv/bin/python bench/bench_render.py [--views 24] [--rounds 2] [--instances 4]

(a) views/s at 128 x 128, 16 spp, RGB + depth + normals written to files, for
    - ``ours``: :class:`datagen.blender.render.Renderer` (persistent data, one multilayer EXR per
      render, image pass + exact 1-spp ground-truth pass, numpy split into PNG / EXR files);
    - ``plain-per-pass``: a render call per pass per view, no persistent data, one file per pass
      (Combined -> PNG written by Blender, Z -> EXR, Normal -> EXR);
    - ``plain-multilayer``: one render call per view, no persistent data, one multilayer EXR split
      by the same numpy code as ours (no ground-truth pass: its normals blend at silhouettes).
    The phases run one after another (rendering two scenes alternately would defeat persistent
    data), ``--rounds`` times, each after a warm-up render.
(b) whole-instance time (build, render, supervision at the default 100k + 100k points, writing)
    against the bare render time of its views.
(c) peak RSS (``resource.getrusage``) and the RSS after each of ``--instances`` instances rendered
    by one renderer (growth = leak).
(d) exactness of depth and normals: the image pass alone vs the ground-truth pass, 16 spp, on a
    chair (median / p99 / max distance of back-projected depth to the mesh; normal angle errors).

(e) with ``--device gpu`` (a machine with a GPU Cycles can use): whole instances (24 views 128^2,
    16 spp) rendered on the CPU and on the GPU in this one run, views/s of each and their ratio,
    and (d)'s exactness checks on the GPU's depth and normals.

    .venv/bin/python bench/bench_render.py --device gpu --only-device

The machine is shared: read the ratios, which hold better than the absolute numbers.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
from mathutils import Matrix  # noqa: E402

from datagen import conventions as cv  # noqa: E402
from datagen import dataset as ds  # noqa: E402
from datagen.blender import render as R  # noqa: E402
from datagen.blender import scene as S  # noqa: E402
from datagen.blender.camera import new_camera, set_camera_K_c2w  # noqa: E402
from datagen.blender.materials import material_from_params  # noqa: E402
from datagen.cameras import intrinsics, sample_cameras  # noqa: E402
from datagen.settings import RenderSettings  # noqa: E402

CLASS, SEED = "chair", 11
#: None = the chair above; otherwise (params, canonical mesh) of the shape every phase renders.
SHAPE_OVERRIDE: tuple | None = None


def bench_shape() -> R.Shape:
    if SHAPE_OVERRIDE is None:
        return R.build_shape(CLASS, SEED)
    params, mesh = SHAPE_OVERRIDE
    return R.build_shape("sphere", SEED, mesh, params)


def big_sphere() -> tuple:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=6, radius=0.5)  # 81,920 faces
    return {
        "class": "sphere",
        "material": {
            "base_color": [0.6, 0.5, 0.4],
            "roughness": 0.5,
            "texture": "noise",
            "texture_scale": 8.0,
        },
    }, mesh


_OUT = None


def say(*args: object) -> None:
    """Print to the real stdout (Blender's render log on fd 1 goes to /dev/null)."""
    print(*args, file=_OUT or sys.stdout, flush=True)


def silence_blender() -> None:
    global _OUT
    sys.stdout.flush()
    _OUT = os.fdopen(os.dup(1), "w")
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.close(devnull)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_view(out: Path, i: int, image: R.Passes, gt: R.Passes | None) -> None:
    src = gt if gt is not None else image
    depth = R.clean_depth(src.depth)
    ds.atomic_write_bytes(out / f"rgb_{i:06d}.png", R.png_bytes(R.rgba_to_srgb8(image.rgba)))
    ds.write_depth(out / f"depth_{i:06d}.exr", depth)
    ds.write_normal(out / f"normal_{i:06d}.exr", R.clean_normal(src.normal, depth > 0))


def bench_ours(settings: RenderSettings, poses: list[np.ndarray], out: Path) -> tuple[float, float]:
    r = R.Renderer()
    shape = bench_shape()
    r.load(shape, settings, SEED)
    r.set_intrinsics(intrinsics(settings), settings.resolution, settings.resolution)
    r.render_view(poses[0])  # warm-up: first sync, BVH build, kernel set-up
    t, c = time.perf_counter(), time.process_time()
    for i, c2w in enumerate(poses):
        image, gt, _ = r.render_view(c2w, i)
        write_view(out, i, image, gt)
    rates = len(poses) / (time.perf_counter() - t), len(poses) / (time.process_time() - c)
    r.close()
    return rates


def _plain_scene(settings: RenderSettings) -> tuple[object, object]:
    """The same object, material, lights and Cycles settings as ours, in a fresh scene without
    persistent data."""
    S.reset_blender()
    scene = bpy.data.scenes.new("plain")
    S.configure_cycles(scene, settings)
    scene.render.use_persistent_data = False
    scene.render.use_compositing = False
    scene.render.use_sequencer = False
    shape = bench_shape()
    obj = S.add_mesh_object(
        "shape", shape.world_mesh.vertices, shape.world_mesh.faces, scene.collection
    )
    obj.data.materials.append(
        material_from_params(shape.params["material"], texture=settings.texture)
    )
    lighting = S.sample_lighting(R._rng(SEED, R.STREAM_LIGHTS))
    S.add_lights(lighting, scene.collection)
    S.setup_world(scene, lighting, settings.background)
    cam = new_camera("cam", scene.collection)
    scene.camera = cam
    set_camera_K_c2w(
        cam, scene, intrinsics(settings), np.eye(4), settings.resolution, settings.resolution
    )
    return scene, cam


def _render(scene: object, path: Path) -> None:
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True, scene=scene.name)


def _set_format(scene: object, multilayer: bool) -> None:
    im = scene.render.image_settings
    if multilayer:
        S.configure_exr_output(scene)
    else:
        if S.BLENDER_5:
            im.media_type = "IMAGE"
        im.file_format = "PNG"
        im.color_mode = "RGBA"
        im.color_depth = "8"


def bench_plain_per_pass(
    settings: RenderSettings, poses: list[np.ndarray], out: Path
) -> tuple[float, float]:
    scene, cam = _plain_scene(settings)
    vl = scene.view_layers[0]

    def one(i: int, c2w: np.ndarray) -> None:
        cam.matrix_world = Matrix(cv.c2w_to_matrix_world(c2w).tolist())
        vl.use_pass_combined, vl.use_pass_z, vl.use_pass_normal = True, False, False
        _set_format(scene, multilayer=False)
        _render(scene, out / f"plain_rgb_{i:06d}.png")
        _set_format(scene, multilayer=True)
        for z, n, name in ((True, False, "depth"), (False, True, "normal")):
            vl.use_pass_combined, vl.use_pass_z, vl.use_pass_normal = False, z, n
            _render(scene, out / f"plain_{name}_{i:06d}.exr")

    one(0, poses[0])
    t, c = time.perf_counter(), time.process_time()
    for i, c2w in enumerate(poses):
        one(i, c2w)
    return len(poses) / (time.perf_counter() - t), len(poses) / (time.process_time() - c)


def bench_plain_multilayer(
    settings: RenderSettings, poses: list[np.ndarray], out: Path
) -> tuple[float, float]:
    scene, cam = _plain_scene(settings)

    def one(i: int, c2w: np.ndarray) -> None:
        cam.matrix_world = Matrix(cv.c2w_to_matrix_world(c2w).tolist())
        path = out / "plain.exr"
        _render(scene, path)
        write_view(out, i, R.split_passes(R.read_multilayer_exr(path)), None)

    one(0, poses[0])
    t, c = time.perf_counter(), time.process_time()
    for i, c2w in enumerate(poses):
        one(i, c2w)
    return len(poses) / (time.perf_counter() - t), len(poses) / (time.process_time() - c)


def run_throughput(
    label: str, settings: RenderSettings, poses: list[np.ndarray], rounds: int, tmp: Path
) -> None:
    results: dict[str, list[tuple[float, float]]] = {
        "ours": [],
        "plain-per-pass": [],
        "plain-multilayer": [],
    }
    for rnd in range(rounds):
        for name, fn in (
            ("ours", bench_ours),
            ("plain-per-pass", bench_plain_per_pass),
            ("plain-multilayer", bench_plain_multilayer),
        ):
            out = tmp / f"{name}{rnd}"
            out.mkdir(parents=True)
            results[name].append(fn(settings, poses, out))
    say(
        f"{label} views/s (RGB + depth + normals to files) per round, by wall clock and by process CPU time"
    )
    say(
        "    (CPU-time rates are views per CPU-second of all render threads: less sensitive to other load)"
    )
    for name, vals in results.items():
        wall = "  ".join(f"{w:6.2f}" for w, _ in vals)
        cpu = "  ".join(f"{c:6.2f}" for _, c in vals)
        say(f"    {name:17s} wall {wall}   cpu {cpu}")
    for kind, k in (("wall", 0), ("cpu", 1)):
        best = {name: max(v[k] for v in vals) for name, vals in results.items()}
        say(
            f"    {kind:4s} ratio (best of rounds): ours / plain-per-pass = {best['ours'] / best['plain-per-pass']:.2f}x, "
            f"ours / plain-multilayer = {best['ours'] / best['plain-multilayer']:.2f}x"
        )


def bench_instances(settings: RenderSettings, n: int, tmp: Path) -> None:
    r = R.Renderer()
    say(
        f"(b) whole instance, {settings.views} views {settings.resolution}^2 {settings.samples} spp, "
        f"{settings.n_points} + {settings.n_surface} points:"
    )
    rss = []
    for k in range(n):
        out = tmp / f"inst{k}"
        t = time.perf_counter()
        rec = r.render_instance(CLASS, SEED + k, settings, out)
        wall = time.perf_counter() - t
        tm = rec["timings"]
        say(
            f"    seed {SEED + k}: wall {wall:.2f} s = build {tm['build']:.2f} + render {tm['render']:.2f} + "
            f"supervision {tm['supervision']:.2f} + write {tm['write']:.2f}; "
            f"wall / render = {wall / tm['render']:.2f}x"
        )
        rss.append(rss_mb())
    r.close()
    say(
        f"(c) RSS after each instance (MB): {', '.join(f'{x:.0f}' for x in rss)}; peak RSS {peak_rss_mb():.0f} MB"
    )


def bench_exactness(tmp: Path, device: str = "cpu") -> None:
    import igl

    settings = RenderSettings(views=6, resolution=96, samples=16, n_points=1000, n_surface=1000)
    say(
        f"(d) exactness, chair seed 3, 6 views 96^2 16 spp, device {device} "
        "(distances in canonical units):"
    )
    for exact in (False, True):
        r = R.Renderer(exact_gt=exact, device=device)
        out = tmp / f"exact{exact}"
        r.render_instance("chair", 3, settings, out)
        r.close()
        inst = ds.Instance(out, "chair/x")
        mesh = inst.load_mesh()
        dists, angs, sil_angs = [], [], []
        for i, v in enumerate(inst.views()):
            depth, normal, alpha = (
                inst.load_depth(i),
                inst.load_normal(i),
                inst.load_rgba(i)[..., 3],
            )
            fg = depth > 0
            d2, face, _ = igl.point_mesh_squared_distance(
                cv.backproject(depth, v.K, v.c2w), mesh.vertices, mesh.faces
            )
            ang = np.degrees(
                np.arccos(np.clip((normal[fg] * mesh.face_normals[face]).sum(-1), -1, 1))
            )
            dists.append(np.sqrt(d2))
            angs.append(ang)
            sil_angs.append(ang[alpha[fg] < 255])
        d, a, s = (np.concatenate(x) for x in (dists, angs, sil_angs))
        label = "image pass + 1-spp GT pass" if exact else "image pass only (16 spp)  "
        say(
            f"    {label}: distance median {np.median(d):.1e} p99 {np.percentile(d, 99):.1e} max {d.max():.1e}; "
            f"normal angle mean {a.mean():.3f} p99 {np.percentile(a, 99):.2f} max {a.max():.2f} deg; "
            f"at silhouette pixels mean {s.mean():.2f} max {s.max():.2f} deg"
        )


def bench_devices(settings: RenderSettings, n: int, tmp: Path) -> None:
    """(e): the same instances on the CPU and on the GPU, views/s and the ratio."""
    say(f"(e) {n} instances x {settings.views} views {settings.resolution}^2, CPU against GPU:")
    rate = {}
    for device in ("gpu", "cpu"):  # the GPU first: a machine without one stops at once
        r = R.Renderer(device=device)
        views, t = 0, time.perf_counter()
        for k in range(n):
            rec = r.render_instance(CLASS, SEED + k, settings, tmp / f"{device}{k}")
            views += rec["views"]
        rate[device] = views / (time.perf_counter() - t)
        say(f"    {device} ({r.device}): {views} views, {rate[device]:.2f} views/s")
        r.close()
    say(f"    GPU / CPU: {rate['gpu'] / rate['cpu']:.2f}x")


def main() -> None:
    global SHAPE_OVERRIDE
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--instances", type=int, default=4)
    ap.add_argument(
        "--big-views", type=int, default=12, help="views for the 82k-face run (0: skip)"
    )
    ap.add_argument("--device", choices=("cpu", "gpu"), default="cpu", help="gpu: add (e)")
    ap.add_argument("--only-device", action="store_true", help="only (e) and (d) on the GPU")
    args = ap.parse_args()
    silence_blender()
    if args.only_device:
        with tempfile.TemporaryDirectory(prefix="ns-bench-render-") as tmp_s:
            bench_devices(
                RenderSettings(views=args.views, resolution=128, samples=16), 2, Path(tmp_s)
            )
            bench_exactness(Path(tmp_s), device="gpu")
        return

    settings = RenderSettings(views=args.views, resolution=128, samples=16)
    poses = sample_cameras(settings, R._rng(SEED, R.STREAM_CAMERAS))
    say(
        f"Blender {bpy.app.version_string}, Python {sys.version.split()[0]}, {CLASS} seed {SEED}, "
        f"{args.views} views at 128^2, 16 spp"
    )
    with tempfile.TemporaryDirectory(prefix="ns-bench-render-") as tmp_s:
        tmp = Path(tmp_s)
        run_throughput("(a)", settings, poses, args.rounds, tmp)
        if args.big_views:
            SHAPE_OVERRIDE = big_sphere()
            big = RenderSettings(views=args.big_views, resolution=128, samples=16)
            run_throughput(
                "(a2) the same with an 81,920-face icosphere,",
                big,
                poses[: args.big_views],
                1,
                tmp / "big",
            )
            SHAPE_OVERRIDE = None
        bench_instances(
            RenderSettings(views=args.views, resolution=128, samples=16), args.instances, tmp
        )
        bench_exactness(tmp)
        if args.device == "gpu":
            bench_devices(settings, 2, tmp)
            bench_exactness(tmp, device="gpu")
    say(f"peak RSS at exit {peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
