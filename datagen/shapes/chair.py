"""Chair: seat, backrest, base (legs, office pedestal or sled tubes), optional armrests.

Built in metres (frame: see :mod:`.primitives`); the sitter faces -Y, the backrest is at +Y.

Parameter space (every key is always present; keys that the chosen variant does not use are
still sampled so that the parameter vector has a fixed layout):

=====================  =====================================  ==========================
key                    range / choices                        used when
=====================  =====================================  ==========================
seat_width             0.40 - 0.56 m                          always
seat_depth             0.38 - 0.52 m                          always
seat_height            0.40 - 0.50 m (top of the seat)        always
seat_thickness         0.025 - 0.08 m                         always
seat_style             "flat" | "cushion" (rounded edges)     always
seat_corner            0.0 - 0.08 m plan corner radius        seat_style == "flat"
base_type              "legs" 0.55 | "pedestal" 0.25 |        always
                       "sled" 0.20
n_legs                 3 | 4 (0.25 / 0.75)                    base_type == "legs"
leg_profile            "round" | "square"                     legs
leg_thickness          0.022 - 0.05 m                         legs
leg_taper              0.55 - 1.0 (bottom / top width)        legs
leg_splay_deg          0 - 8 degrees outward                  legs
leg_inset              0.0 - 0.04 m from the seat edge        legs
stretchers             bool (0.4)                             legs
stretcher_height       0.10 - 0.25 m                          legs and stretchers
n_spokes               4 | 5                                  pedestal
spoke_length           0.24 - 0.33 m                          pedestal
column_radius          0.022 - 0.035 m                        pedestal
casters                bool (0.7)                             pedestal
tube_radius            0.010 - 0.018 m                        sled
back_style             "solid" | "vertical_slats" |           always
                       "horizontal_slats"
n_slats                2 - 5                                  slat backs
back_height            0.30 - 0.52 m above the seat           always
back_tilt_deg          0 - 16 degrees backwards               always
back_thickness         0.02 - 0.05 m                          always
back_width_ratio       0.80 - 1.0 of seat_width               always
back_gap               0.0 - 0.12 m (solid back raised on     back_style == "solid"
                       posts; below 0.03 m it is attached)
post_width             0.025 - 0.045 m                        always (back posts)
armrests               bool (0.35)                            always
arm_height             0.17 - 0.26 m above the seat           armrests
arm_width              0.035 - 0.07 m                         armrests
=====================  =====================================  ==========================

Topology varies with the choices: stretchers, slats, raised backs and armrests each add handles
(genus), a pedestal adds spokes and casters.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "chair"


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one chair's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "seat_width": s.uniform(0.40, 0.56),
        "seat_depth": s.uniform(0.38, 0.52),
        "seat_height": s.uniform(0.40, 0.50),
        "seat_thickness": s.uniform(0.025, 0.08),
        "seat_style": s.choice(["flat", "cushion"]),
        "seat_corner": s.uniform(0.0, 0.08),
        "base_type": s.choice(["legs", "pedestal", "sled"], p=[0.55, 0.25, 0.20]),
        "n_legs": s.choice([3, 4], p=[0.25, 0.75]),
        "leg_profile": s.choice(["round", "square"]),
        "leg_thickness": s.uniform(0.022, 0.05),
        "leg_taper": s.uniform(0.55, 1.0),
        "leg_splay_deg": s.uniform(0.0, 8.0),
        "leg_inset": s.uniform(0.0, 0.04),
        "stretchers": s.flag(0.4),
        "stretcher_height": s.uniform(0.10, 0.25),
        "n_spokes": s.choice([4, 5]),
        "spoke_length": s.uniform(0.24, 0.33),
        "column_radius": s.uniform(0.022, 0.035),
        "casters": s.flag(0.7),
        "tube_radius": s.uniform(0.010, 0.018),
        "back_style": s.choice(["solid", "vertical_slats", "horizontal_slats"]),
        "n_slats": s.integer(2, 5),
        "back_height": s.uniform(0.30, 0.52),
        "back_tilt_deg": s.uniform(0.0, 16.0),
        "back_thickness": s.uniform(0.02, 0.05),
        "back_width_ratio": s.uniform(0.80, 1.0),
        "back_gap": s.uniform(0.0, 0.12),
        "post_width": s.uniform(0.025, 0.045),
        "armrests": s.flag(0.35),
        "arm_height": s.uniform(0.17, 0.26),
        "arm_width": s.uniform(0.035, 0.07),
    }


REF = 1.0  # a chair is about 1 m tall: the reference size for tessellation


def _rod(p0: np.ndarray, p1: np.ndarray, w0: float, w1: float, profile: str) -> g.Manifold:
    """Leg-like rod from p0 (width w0) to p1 (width w1), round or square in section."""
    if profile == "round":
        return g.cylinder(p0, p1, w0 / 2, w1 / 2, g.segments(w1 / 2, REF, lo=12, hi=24))
    # Square section: the hull of two thin squares keeps the taper and stays convex.
    half = np.array([0.0, 0.0, 0.5e-3])
    return g.hull([g.box(p0 + half, (w0, w0, 1e-3)), g.box(p1 - half, (w1, w1, 1e-3))])


def _legs(p: dict[str, Any], seat_bottom: float) -> list[g.Manifold]:
    w, d, lt = p["seat_width"], p["seat_depth"], p["leg_thickness"]
    ix = w / 2 - p["leg_inset"] - lt / 2
    iy = d / 2 - p["leg_inset"] - lt / 2
    if p["n_legs"] == 4:
        tops = [(-ix, -iy), (ix, -iy), (ix, iy), (-ix, iy)]
    else:
        tops = [(-ix, -iy), (ix, -iy), (0.0, iy)]
    top_z = seat_bottom + 0.5 * p["seat_thickness"]  # sunk into the seat so the union fuses
    spread = seat_bottom * math.tan(math.radians(p["leg_splay_deg"]))
    parts, axes = [], []
    for x, y in tops:
        radial = np.array([x, y]) / max(math.hypot(x, y), 1e-9)
        bottom = np.array([x + spread * radial[0], y + spread * radial[1], 0.0])
        top = np.array([x, y, top_z])
        axes.append((bottom, top))
        parts.append(_rod(bottom, top, lt * p["leg_taper"], lt, p["leg_profile"]))
    if p["stretchers"]:
        h = p["stretcher_height"]
        r = 0.3 * lt
        n = g.segments(r, REF, lo=8, hi=12)

        def at(i: int) -> np.ndarray:
            b, t = axes[i]
            return b + (t - b) * (h / t[2])

        if p["n_legs"] == 4:
            # H-stretcher: side bars front-to-back, one cross bar between their midpoints.
            left = (at(0), at(3))
            right = (at(1), at(2))
            parts += [g.capsule(*left, r, n), g.capsule(*right, r, n)]
            parts.append(g.capsule((left[0] + left[1]) / 2, (right[0] + right[1]) / 2, r, n))
        else:
            parts += [g.capsule(at(i), at((i + 1) % 3), r, n) for i in range(3)]
    return parts


def _pedestal(p: dict[str, Any], seat_bottom: float) -> list[g.Manifold]:
    cr = p["column_radius"]
    caster_r = 0.025 if p["casters"] else 0.0
    spoke_r = 0.45 * cr
    hub_z = 2 * caster_r + 0.06
    n_col = g.segments(cr, REF, lo=16, hi=24)
    parts = [
        g.cylinder((0, 0, hub_z - 0.02), (0, 0, seat_bottom + 0.01), cr, cr * 0.8, n_col),
        g.cylinder((0, 0, hub_z - 0.025), (0, 0, hub_z + 0.03), cr * 1.6, cr * 1.4, n_col),
        # The tilt mechanism under the seat.
        g.rounded_box((0, 0, seat_bottom - 0.02), (0.18, 0.16, 0.05), 0.01, 8),
    ]
    n_sp = g.segments(spoke_r, REF, lo=8, hi=12)
    for k in range(p["n_spokes"]):
        a = 2 * math.pi * k / p["n_spokes"] - math.pi / 2
        end = np.array([p["spoke_length"] * math.cos(a), p["spoke_length"] * math.sin(a), 0.0])
        if p["casters"]:
            end[2] = 2 * caster_r + 0.01
            parts.append(g.capsule((0, 0, hub_z), end, spoke_r, n_sp))
            up = np.array([0.0, 0.0, 1.0])
            parts.append(g.cylinder(end - 0.03 * up, end, 0.008, 0.008, 8))
            parts.append(g.sphere(end - (0.01 + caster_r) * up, caster_r, 12))
        else:
            end[2] = spoke_r  # the spoke's rounded tip rests on the floor
            parts.append(g.capsule((0, 0, hub_z), end, spoke_r, n_sp))
    return parts


def _sled(p: dict[str, Any], seat_bottom: float) -> list[g.Manifold]:
    r = p["tube_radius"]
    n = g.segments(r, REF, lo=8, hi=12)
    w, d = p["seat_width"], p["seat_depth"]
    x = w / 2 - 2 * r
    z_top = seat_bottom + 0.5 * p["seat_thickness"]
    parts = []
    for sx in (-1.0, 1.0):
        pts = [
            (sx * x, -d / 2 + 0.06, z_top),
            (sx * x, -d / 2 - 0.02, r),
            (sx * x, d / 2 + 0.02, r),
            (sx * x, d / 2 - 0.06, z_top),
        ]
        parts.append(g.polyline_tube(pts, r, n))
    # A floor bar across the back ties the two runners together, as on real sled chairs.
    parts.append(g.capsule((-x, d / 2 + 0.02, r), (x, d / 2 + 0.02, r), r, n))
    return parts


def _back(p: dict[str, Any]) -> g.Manifold:
    """The backrest in its own upright frame: x across, y thickness, z up from the seat top."""
    bw = p["back_width_ratio"] * p["seat_width"]
    bt, bh, pw = p["back_thickness"], p["back_height"], p["post_width"]
    below = p["seat_thickness"] * 0.9  # reach into the seat so back and seat fuse
    round_r = min(0.01, 0.3 * bt)
    parts: list[g.Manifold] = []
    if p["back_style"] == "solid":
        gap = p["back_gap"] if p["back_gap"] >= 0.03 else 0.0
        if gap > 0.0:
            for sx in (-1.0, 1.0):
                xc = sx * (bw / 2 - pw * 0.75)
                parts.append(
                    g.box(
                        (xc, 0, (gap + 0.02 - below) / 2), (pw * 0.8, bt * 0.7, gap + 0.02 + below)
                    )
                )
            parts.append(
                g.rounded_box((0, 0, gap + (bh - gap) / 2), (bw, bt, bh - gap), round_r, 8)
            )
        else:
            parts.append(g.rounded_box((0, 0, (bh - below) / 2), (bw, bt, bh + below), round_r, 8))
        return g.union(parts)
    # Slatted backs: two posts and a top rail frame the slats.
    rail_h = max(0.04, 0.12 * bh)
    for sx in (-1.0, 1.0):
        parts.append(
            g.rounded_box(
                (sx * (bw / 2 - pw / 2), 0, (bh - below) / 2), (pw, bt, bh + below), round_r, 8
            )
        )
    parts.append(g.rounded_box((0, 0, bh - rail_h / 2), (bw, bt, rail_h), round_r, 8))
    n = p["n_slats"]
    inner = bw - 2 * pw
    if p["back_style"] == "vertical_slats":
        # Slat widths leave gaps of at least their own width: the back must read as slatted.
        sw = min(0.06, inner / (2 * n + 1))
        z0, z1 = 0.06, bh - rail_h + 0.005
        parts.append(g.box((0, 0, z0 - 0.02), (bw - pw, bt * 0.8, 0.04)))  # lower rail
        for k in range(n):
            xc = -inner / 2 + inner * (k + 0.5) / n
            parts.append(g.box((xc, 0, (z0 + z1) / 2), (sw, bt * 0.6, z1 - z0)))
    else:
        span = bh - rail_h
        sh = min(0.06, span / (2 * n + 1))
        for k in range(n):
            zc = span * (0.35 + 0.65 * (k + 0.5) / n)
            parts.append(g.box((0, 0, zc), (inner + pw, bt * 0.6, sh)))
    return g.union(parts)


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The chair as one manifold3d solid, in metres, standing on z = 0."""
    w, d, h, t = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    seat_bottom = h - t
    if p["seat_style"] == "cushion":
        seat = g.rounded_box((0, 0, h - t / 2), (w, d, t), min(0.4 * t, 0.03), 16)
    else:
        seat = g.plan_rounded_box((0, 0, h - t / 2), (w, d, t), p["seat_corner"], 24)
    parts = [seat]
    if p["base_type"] == "legs":
        parts += _legs(p, seat_bottom)
    elif p["base_type"] == "pedestal":
        parts += _pedestal(p, seat_bottom)
    else:
        parts += _sled(p, seat_bottom)

    tilt = p["back_tilt_deg"]
    bt = p["back_thickness"]
    back_y = d / 2 - bt / 2
    parts.append(g.transform(_back(p), g.rot_x(-tilt), (0.0, back_y, h)))

    if p["armrests"]:
        ah, aw = p["arm_height"], p["arm_width"]
        bw = p["back_width_ratio"] * w
        # The rear end reaches the tilted backrest at arm height so the two fuse.
        rear_y = back_y + ah * math.tan(math.radians(tilt))
        front_y = -d / 2 + 0.04
        for sx in (-1.0, 1.0):
            x = sx * (bw / 2 - aw / 2)
            parts.append(
                g.rounded_box(
                    (x, (rear_y + front_y) / 2, h + ah), (aw, rear_y - front_y, 0.03), 0.01, 8
                )
            )
            parts.append(
                g.cylinder(
                    (x, front_y + 0.03, h - t / 2), (x, front_y + 0.03, h + ah), 0.012, 0.012, 12
                )
            )
    return g.on_floor(g.union(parts))
