"""Table: a top (rectangular, round or oval) on legs, a pedestal or trestles.

Built in metres (frame: see :mod:`.primitives`); the long side runs along X, so its front (a long
side) faces -Y.

Parameter space (all keys always present):

=================  ===========================================  =================================
key                range / choices                              used when
=================  ===========================================  =================================
top_shape          "rect" 0.5 | "round" 0.3 | "oval" 0.2        always
length             0.80 - 1.80 m (X extent)                     rect, oval
width              0.60 - 1.00 m (Y extent)                     rect
oval_ratio         0.55 - 0.80 (width / length)                 oval
diameter           0.60 - 1.20 m                                round
height             0.70 - 0.78 m (top surface)                  always
top_thickness      0.02 - 0.06 m                                always
top_corner         0.0 - 0.12 m plan corner radius              rect
base_type          "legs" 0.6 | "pedestal" 0.25 |               always ("trestle" on a round
                   "trestle" 0.15                               top becomes "pedestal")
n_legs             3 | 4                                        legs on a round top (else 4)
leg_profile        "round" | "square"                           legs
leg_thickness      0.03 - 0.07 m                                legs
leg_taper          0.6 - 1.0 (bottom / top width)               legs
leg_inset          0.03 - 0.12 m from the top's edge            legs
leg_splay_deg      0 - 6 degrees                                legs
apron              bool (0.5)                                   legs
apron_height       0.06 - 0.12 m                                legs and apron
shelf              bool (0.25)                                  legs, 4 legs, not round
shelf_height       0.12 - 0.28 m                                shelf
column_radius      0.035 - 0.07 m                               pedestal
foot               "disc" | "cross"                             pedestal
foot_ratio         0.30 - 0.45 (foot radius / smaller top side) pedestal
=================  ===========================================  =================================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "table"


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one table's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "top_shape": s.choice(["rect", "round", "oval"], p=[0.5, 0.3, 0.2]),
        "length": s.uniform(0.80, 1.80),
        "width": s.uniform(0.60, 1.00),
        "oval_ratio": s.uniform(0.55, 0.80),
        "diameter": s.uniform(0.60, 1.20),
        "height": s.uniform(0.70, 0.78),
        "top_thickness": s.uniform(0.02, 0.06),
        "top_corner": s.uniform(0.0, 0.12),
        "base_type": s.choice(["legs", "pedestal", "trestle"], p=[0.6, 0.25, 0.15]),
        "n_legs": s.choice([3, 4]),
        "leg_profile": s.choice(["round", "square"]),
        "leg_thickness": s.uniform(0.03, 0.07),
        "leg_taper": s.uniform(0.6, 1.0),
        "leg_inset": s.uniform(0.03, 0.12),
        "leg_splay_deg": s.uniform(0.0, 6.0),
        "apron": s.flag(0.5),
        "apron_height": s.uniform(0.06, 0.12),
        "shelf": s.flag(0.25),
        "shelf_height": s.uniform(0.12, 0.28),
        "column_radius": s.uniform(0.035, 0.07),
        "foot": s.choice(["disc", "cross"]),
        "foot_ratio": s.uniform(0.30, 0.45),
    }


def _extent(p: dict[str, Any]) -> tuple[float, float]:
    """Top size (X, Y) in metres."""
    if p["top_shape"] == "round":
        return p["diameter"], p["diameter"]
    if p["top_shape"] == "oval":
        return p["length"], p["length"] * p["oval_ratio"]
    return p["length"], p["width"]


def _top(p: dict[str, Any], ref: float) -> g.Manifold:
    lx, ly = _extent(p)
    t, h = p["top_thickness"], p["height"]
    if p["top_shape"] == "rect":
        return g.plan_rounded_box((0, 0, h - t / 2), (lx, ly, t), p["top_corner"], 24)
    n = g.segments(lx / 2, ref, lo=32, hi=96)
    disc = g.cylinder((0, 0, h - t), (0, 0, h), lx / 2, lx / 2, n)
    return g.scaled(disc, (1.0, ly / lx, 1.0))


def _leg_sites(p: dict[str, Any]) -> list[tuple[float, float]]:
    lx, ly = _extent(p)
    inset = p["leg_inset"] + p["leg_thickness"] / 2
    if p["top_shape"] == "rect":
        inset = max(inset, 0.35 * p["top_corner"] + p["leg_thickness"] / 2)
        ax, ay = lx / 2 - inset, ly / 2 - inset
        return [(-ax, -ay), (ax, -ay), (ax, ay), (-ax, ay)]
    ax, ay = lx / 2 - inset, ly / 2 - inset
    n = p["n_legs"] if p["top_shape"] == "round" else 4
    start = -90.0 if n == 3 else -135.0  # 3 legs: one at the front; 4 legs: at the diagonals
    out = []
    for k in range(n):
        a = math.radians(start + 360.0 * k / n)
        out.append((ax * math.cos(a), ay * math.sin(a)))
    return out


def _legs(p: dict[str, Any], ref: float) -> list[g.Manifold]:
    lt, h, t = p["leg_thickness"], p["height"], p["top_thickness"]
    top_z = h - t / 2
    sites = _leg_sites(p)
    spread = (h - t) * math.tan(math.radians(p["leg_splay_deg"]))
    parts: list[g.Manifold] = []
    axes = []
    for x, y in sites:
        rad = np.array([x, y]) / max(math.hypot(x, y), 1e-9)
        b = np.array([x + spread * rad[0], y + spread * rad[1], 0.0])
        top = np.array([x, y, top_z])
        axes.append((b, top))
        wb = lt * p["leg_taper"]
        if p["leg_profile"] == "round":
            parts.append(g.cylinder(b, top, wb / 2, lt / 2, g.segments(lt / 2, ref, lo=12, hi=24)))
        else:
            half = np.array([0.0, 0.0, 0.5e-3])
            parts.append(
                g.hull([g.box(b + half, (wb, wb, 1e-3)), g.box(top - half, (lt, lt, 1e-3))])
            )

    def at(i: int, z: float) -> np.ndarray:
        b, top = axes[i]
        return b + (top - b) * (z / top[2])

    n = len(sites)
    if p["apron"]:
        ah = p["apron_height"]
        zc = h - t - ah / 2 + 0.005
        at_ = 0.6 * lt  # apron board thickness
        if p["top_shape"] == "rect":
            for i in range(n):
                a, b = at(i, zc), at((i + 1) % n, zc)
                c = (a + b) / 2
                length = float(np.linalg.norm(b - a))
                along_x = abs(b[0] - a[0]) > abs(b[1] - a[1])
                size = (length, at_, ah) if along_x else (at_, length, ah)
                parts.append(g.box(c, size))
        else:
            # A ring through the leg sites: an ellipse with the sites' semi-axes, like the top.
            lx, ly = _extent(p)
            ax = lx / 2 - p["leg_inset"] - lt / 2
            ay = ly / 2 - p["leg_inset"] - lt / 2
            ring = g.revolve(
                [
                    (ax - at_ / 2, zc - ah / 2),
                    (ax + at_ / 2, zc - ah / 2),
                    (ax + at_ / 2, zc + ah / 2),
                    (ax - at_ / 2, zc + ah / 2),
                ],
                g.segments(ax, ref, lo=32, hi=96),
            )
            parts.append(g.scaled(ring, (1.0, ay / ax, 1.0)))
    if p["shelf"] and n == 4 and p["top_shape"] != "round":
        zc = p["shelf_height"]
        corners = np.array([at(i, zc) for i in range(4)])
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        cx, cy = (lo[:2] + hi[:2]) / 2
        parts.append(g.box((cx, cy, zc), (hi[0] - lo[0], hi[1] - lo[1], 0.02)))
    return parts


def _pedestal(p: dict[str, Any], ref: float) -> list[g.Manifold]:
    lx, ly = _extent(p)
    h, t, cr = p["height"], p["top_thickness"], p["column_radius"]
    fr = p["foot_ratio"] * min(lx, ly) + cr
    n = g.segments(cr, ref, lo=16, hi=32)
    parts = [
        g.cylinder((0, 0, 0.02), (0, 0, h - t / 2), cr, cr, n),
        g.cylinder((0, 0, h - t - 0.03), (0, 0, h - t / 2), cr * 2.2, cr * 2.2, n),  # top plate
    ]
    if p["foot"] == "disc":
        nf = g.segments(fr, ref, lo=32, hi=64)
        parts.append(g.cylinder((0, 0, 0), (0, 0, 0.025), fr, fr, nf))
        parts.append(g.cylinder((0, 0, 0.024), (0, 0, 0.09), fr * 0.8, cr * 1.2, nf))
    else:
        # Four feet along the diagonals, each a bar that slopes down to a pad on the floor.
        for k in range(4):
            a = math.radians(45.0 + 90.0 * k)
            tip = np.array([fr * math.cos(a) * (lx / max(lx, ly)) ** 0.5, fr * math.sin(a), 0.0])
            parts.append(
                g.hull(
                    [
                        g.box((0, 0, 0.06), (cr * 1.6, cr * 1.6, 0.12)),
                        g.box((tip[0], tip[1], 0.015), (0.06, 0.06, 0.03)),
                    ]
                )
            )
    return parts


def _trestle(p: dict[str, Any]) -> list[g.Manifold]:
    lx, ly = _extent(p)
    h, t = p["height"], p["top_thickness"]
    x_end = lx / 2 - max(p["leg_inset"], 0.08) - 0.04
    depth = 0.8 * ly
    parts = []
    for sx in (-1.0, 1.0):
        x = sx * x_end
        parts.append(g.box((x, 0, 0.03), (0.08, depth, 0.06)))  # foot
        parts.append(
            g.box((x, 0, h - t - 0.02 + 0.005), (0.07, depth, 0.04))
        )  # cleat under the top
        parts.append(g.box((x, 0, (h - t) / 2), (0.05, 0.45 * ly, h - t)))  # upright board
    parts.append(g.box((0, 0, 0.28), (2 * x_end, 0.05, 0.07)))  # stretcher between the uprights
    return parts


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The table as one manifold3d solid, in metres, standing on z = 0."""
    lx, ly = _extent(p)
    ref = max(lx, ly, p["height"])
    parts = [_top(p, ref)]
    base = p["base_type"]
    if base == "trestle" and p["top_shape"] == "round":
        base = "pedestal"
    if base == "legs":
        parts += _legs(p, ref)
    elif base == "pedestal":
        parts += _pedestal(p, ref)
    else:
        parts += _trestle(p)
    return g.on_floor(g.union(parts))
