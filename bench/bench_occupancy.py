"""Occupancy labelling speed: the fast path (libigl fast winding number) vs the reference
(trimesh ``contains``, Embree ray parity), 100k points on ~20k-face watertight meshes.

Run from the repository root::

    .venv/bin/python bench/bench_occupancy.py [--points 100000] [--repeats 5]

Meshes: an icosphere (20,480 faces, the case quoted in the project's reference notes), a
generated car refined to about 20k faces, and a generated room normalised to the unit cube. Both
labellers run in this one process on the same float32 points; the best of ``--repeats`` runs is
reported (the machine is shared, so minima are the stable statistic). Target: fast path <= 0.2 s.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np
import trimesh

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from datagen import supervision as sup
from datagen.shapes import generate, generate_room, to_canonical
from datagen.shapes import primitives as g

TARGET_S = 0.2


def refined(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """``mesh`` with its edges split until it has at least ``faces`` faces (same surface)."""
    solid = g.Manifold(g.m3d.Mesh64(np.array(mesh.vertices), np.array(mesh.faces, dtype=np.uint64)))
    length = 0.08
    while solid.num_tri() < faces:
        length *= 0.9
        solid = solid.refine_to_length(length)
    return g.to_trimesh(solid)


def best_of(fn, repeats: int) -> tuple[float, np.ndarray]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    room_params, room_mesh, _ = generate_room(1)
    meshes = {
        "icosphere": trimesh.creation.icosphere(subdivisions=5, radius=0.45),
        "car seed 0": refined(generate("car", 0)[1], 19_000),
        "room seed 1": to_canonical(room_mesh, room_params["loc"], room_params["scale"]),
    }
    points = sup.sample_uniform_points(args.points, rng=0)
    print(f"{args.points} uniform points in the padded unit cube, best of {args.repeats} runs")
    print(f"trimesh ray backend: {'embree (embreex)' if trimesh.ray.has_embree else 'pure python'}")
    ok = True
    for name, mesh in meshes.items():
        assert mesh.is_watertight, name
        t_fast, fast = best_of(lambda m=mesh: sup.occupancy(m, points), args.repeats)
        t_ref, ref = best_of(lambda m=mesh: sup.occupancy_reference(m, points), args.repeats)
        agree = float((fast == ref).mean())
        hit = t_fast <= TARGET_S
        ok &= hit
        print(
            f"{name:12s} {len(mesh.faces):6d} faces  fast (igl winding number) {t_fast:.3f} s  "
            f"reference (trimesh contains) {t_ref:.3f} s  fast/reference {t_fast / t_ref:.2f}  "
            f"agree {agree:.5f}  fast <= {TARGET_S} s: {'yes' if hit else 'NO'}"
        )
    print(f"target fast path <= {TARGET_S} s on every mesh: {'holds' if ok else 'does NOT hold'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
