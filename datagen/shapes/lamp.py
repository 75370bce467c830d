"""Lamp: floor, table or desk lamp: a base, a stem or an articulated arm, a bulb and a shade.

Built in metres (frame: see :mod:`.primitives`); desk lamps lean their head towards -Y (front).

Parameter space (all keys always present):

=================  =====================================================  =====================
key                range / choices                                        used when
=================  =====================================================  =====================
lamp_type          "floor" 0.35 | "table" 0.4 | "desk" 0.25               always
height_u           0 - 1, mapped to the type's height range:              always
                   floor 1.30 - 1.80 m, table 0.40 - 0.70 m, desk
                   0.35 - 0.60 m (the height of the stem top / joint)
base_shape         "disc" | "square" | "tripod"                           always
base_u             0 - 1, base radius 0.6 - 1.0 x the type's nominal      always
                   (floor 0.22 m, table 0.11 m, desk 0.10 m)
stem_radius        0.007 - 0.018 m (x 1.5 for floor lamps)                always
shade              "cone" | "drum" | "dome" | "globe"                     always
shade_u            0 - 1, shade radius 0.7 - 1.0 x the type's nominal     always
                   (floor 0.25 m, table 0.17 m, desk 0.10 m)
shade_aspect       0.6 - 1.2 (shade height / shade radius)                cone, drum
shade_top_ratio    0.45 - 0.85 (top / bottom radius)                      cone
shade_thickness    0.003 - 0.008 m                                        cone, drum, dome
arm_tilt_deg       15 - 45 degrees backwards (lower arm)                  desk
head_reach         0.6 - 1.0 x the lower arm length (upper arm)           desk
head_tilt_deg      20 - 60 degrees (shade axis from straight down)        desk
finial             bool (0.5)                                             floor and table
=================  =====================================================  =====================

Open shades (cone and drum on floor/table lamps) are bands open at both ends, held by three
spokes (genus 3 more than a globe lamp); desk shades are closed cups. All shade walls have real
thickness so the solid stays a volume.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "lamp"

_HEIGHT = {"floor": (1.30, 1.80), "table": (0.40, 0.70), "desk": (0.35, 0.60)}
_BASE_R = {"floor": 0.22, "table": 0.11, "desk": 0.10}
_SHADE_R = {"floor": 0.25, "table": 0.17, "desk": 0.10}


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one lamp's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "lamp_type": s.choice(["floor", "table", "desk"], p=[0.35, 0.4, 0.25]),
        "height_u": s.uniform(0.0, 1.0),
        "base_shape": s.choice(["disc", "square", "tripod"]),
        "base_u": s.uniform(0.0, 1.0),
        "stem_radius": s.uniform(0.007, 0.018),
        "shade": s.choice(["cone", "drum", "dome", "globe"]),
        "shade_u": s.uniform(0.0, 1.0),
        "shade_aspect": s.uniform(0.6, 1.2),
        "shade_top_ratio": s.uniform(0.45, 0.85),
        "shade_thickness": s.uniform(0.003, 0.008),
        "arm_tilt_deg": s.uniform(15.0, 45.0),
        "head_reach": s.uniform(0.6, 1.0),
        "head_tilt_deg": s.uniform(20.0, 60.0),
        "finial": s.flag(0.5),
    }


def _shade(p: dict[str, Any], r: float, ref: float, closed_top: bool) -> tuple[g.Manifold, float]:
    """Shade in a local frame: axis +Z, the open rim at z = 0. Returns (solid, height)."""
    t = p["shade_thickness"]
    n = g.segments(r, ref, lo=24, hi=64)
    kind = p["shade"]
    if kind == "dome":
        # A hemispherical shell open at the bottom (profile: quarter annulus from rim to apex).
        k = 12
        outer = [(r * math.cos(a), r * math.sin(a)) for a in np.linspace(0.0, math.pi / 2, k)]
        inner = [
            ((r - t) * math.cos(a), (r - t) * math.sin(a)) for a in np.linspace(math.pi / 2, 0.0, k)
        ]
        return g.revolve(outer + inner, n), r
    h = p["shade_aspect"] * r
    rt = r * (p["shade_top_ratio"] if kind == "cone" else 1.0)
    band = g.revolve([(r - t, 0.0), (r, 0.0), (rt, h), (rt - t, h)], n)
    if closed_top:
        band = g.union([band, g.cylinder((0, 0, h - t), (0, 0, h), rt - t / 2, rt - t / 2, n)])
    return band, h


def _base(p: dict[str, Any], br: float, ref: float, hub_z: float) -> list[g.Manifold]:
    n = g.segments(br, ref, lo=24, hi=64)
    if p["base_shape"] == "disc":
        return [
            g.cylinder((0, 0, 0), (0, 0, 0.02), br, br, n),
            g.cylinder((0, 0, 0.019), (0, 0, 0.035), br * 0.9, br * 0.4, n),
        ]
    if p["base_shape"] == "square":
        return [g.rounded_box((0, 0, 0.0125), (1.7 * br, 1.7 * br, 0.025), 0.006, 8)]
    # Tripod: three splayed legs meet the stem at hub_z.
    lr = max(0.008, 0.8 * p["stem_radius"])
    nl = g.segments(lr, ref, lo=8, hi=12)
    parts = []
    for k in range(3):
        a = math.radians(90.0 + 120.0 * k)
        parts.append(g.capsule((0, 0, hub_z), (br * math.cos(a), br * math.sin(a), lr), lr, nl))
    return parts


def _standing(
    p: dict[str, Any], height: float, br: float, sr: float, ref: float
) -> list[g.Manifold]:
    """Floor and table lamps: a straight stem with the shade centred over the bulb."""
    # Floor lamps are 2-3x taller: a thicker stem keeps them from vanishing in a 128 px render.
    stem_r = p["stem_radius"] * (1.5 if p["lamp_type"] == "floor" else 1.0)
    hub_z = 0.3 * height if p["base_shape"] == "tripod" else 0.0
    parts = _base(p, br, ref, hub_z)
    n_stem = g.segments(stem_r, ref, lo=12, hi=16)
    parts.append(
        g.cylinder((0, 0, max(0.0, hub_z - 0.02) + 0.01), (0, 0, height), stem_r, stem_r, n_stem)
    )
    sock_r = max(0.014, 1.4 * stem_r)
    parts.append(g.cylinder((0, 0, height - 0.01), (0, 0, height + 0.05), sock_r, sock_r, 16))
    bulb_r = 0.03 if p["lamp_type"] == "table" else 0.035
    bulb_c = height + 0.05 + bulb_r * 0.8
    parts.append(g.sphere((0, 0, bulb_c), bulb_r, 16))
    kind = p["shade"]
    if kind == "globe":
        parts.append(
            g.sphere((0, 0, bulb_c + 0.3 * sr), 0.8 * sr, g.segments(sr, ref, lo=24, hi=48))
        )
        return parts
    shade, sh = _shade(p, sr, ref, closed_top=False)
    if kind == "dome":
        z0 = bulb_c - 0.4 * sr
        parts.append(shade.translate((0, 0, z0)))
        # A rod from the socket up through the apex carries the dome.
        parts.append(g.cylinder((0, 0, height + 0.04), (0, 0, z0 + sh + 0.01), 0.006, 0.006, 12))
        top = z0 + sh
    else:
        z0 = bulb_c - 0.45 * sh
        parts.append(shade.translate((0, 0, z0)))
        top = z0 + sh
        rt = sr * (p["shade_top_ratio"] if kind == "cone" else 1.0)
        t = p["shade_thickness"]
        spoke_z = top - 0.008
        # Wall mid-radius at the spoke height, so the spokes end inside the wall, not through it.
        r_wall = rt + (sr - rt) * (0.008 / sh) - t / 2
        parts.append(g.cylinder((0, 0, height + 0.04), (0, 0, spoke_z + 0.005), 0.006, 0.006, 12))
        for k in range(3):
            a = math.radians(90.0 + 120.0 * k)
            end = (r_wall * math.cos(a), r_wall * math.sin(a), spoke_z)
            parts.append(g.cylinder((0, 0, spoke_z), end, 0.003, 0.003, 8))
    if p["finial"]:
        parts.append(g.sphere((0, 0, top + 0.012), 0.012, 12))
        parts.append(g.cylinder((0, 0, top - 0.01), (0, 0, top + 0.005), 0.004, 0.004, 8))
    return parts


def _desk(p: dict[str, Any], height: float, br: float, sr: float, ref: float) -> list[g.Manifold]:
    """Desk lamp: lower arm leaning back, upper arm reaching forward, a tilted closed shade."""
    stem_r = p["stem_radius"]
    parts = _base(p, br, ref, 0.12)
    nj = 16
    a = math.radians(p["arm_tilt_deg"])
    base_top = 0.12 if p["base_shape"] == "tripod" else 0.03
    j0 = np.array([0.0, 0.0, base_top])
    lower = (height - base_top) / math.cos(a)
    j1 = j0 + lower * np.array([0.0, math.sin(a), math.cos(a)])  # the elbow, behind the base
    reach = p["head_reach"] * lower
    j2 = j1 + np.array([0.0, -reach, 0.1 * reach])  # the head joint, in front
    n_arm = g.segments(stem_r, ref, lo=12, hi=16)
    parts += [
        g.sphere(j0, 2.2 * stem_r, nj),
        g.capsule(j0, j1, stem_r, n_arm),
        g.sphere(j1, 2.0 * stem_r, nj),
        g.capsule(j1, j2, stem_r, n_arm),
        g.sphere(j2, 2.0 * stem_r, nj),
    ]
    if p["shade"] == "globe":
        ahead = np.array([0.0, -0.4 * sr, -0.6 * sr])  # forward and down from the joint
        parts.append(g.sphere(j2 + ahead, 0.6 * sr, g.segments(sr, ref, lo=24, hi=48)))
        parts.append(g.capsule(j2, j2 + 0.5 * ahead, stem_r, n_arm))
        return parts
    shade, sh = _shade(p, sr, ref, closed_top=True)
    bulb = g.sphere((0, 0, 0.45 * sh), min(0.025, 0.5 * sr), 12)
    socket = g.cylinder((0, 0, 0.45 * sh), (0, 0, sh), 0.012, 0.012, 12)
    head = g.union([shade, bulb, socket])
    # Local +Z (towards the closed top) points back up towards the joint: the rim faces down and
    # forward by head_tilt from straight down.
    tilt = math.radians(p["head_tilt_deg"])
    up = np.array([0.0, math.sin(tilt), math.cos(tilt)])
    rot = g.z_to(up)
    origin = j2 - up * (sh - 0.004)
    parts.append(g.transform(head, rot, origin))
    return parts


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The lamp as one manifold3d solid, in metres, standing on z = 0."""
    kind = p["lamp_type"]
    lo, hi = _HEIGHT[kind]
    height = lo + p["height_u"] * (hi - lo)
    br = _BASE_R[kind] * (0.6 + 0.4 * p["base_u"])
    sr = _SHADE_R[kind] * (0.7 + 0.3 * p["shade_u"])
    ref = height + sr
    if kind == "desk":
        parts = _desk(p, height, br, sr, ref)
    else:
        parts = _standing(p, height, br, sr, ref)
    return g.on_floor(g.union(parts))
