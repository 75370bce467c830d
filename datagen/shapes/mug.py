"""Mug: a hollow body of revolution (open at the top) with an optional handle.

Built in metres (frame: see :mod:`.primitives`); the handle, when present, is on the +X side.

Parameter space (all keys always present):

==================  ==============================================  ===========================
key                 range / choices                                 used when
==================  ==============================================  ===========================
body_shape          "cylinder" | "tapered" | "barrel"               always
height              0.08 - 0.12 m                                   always
radius              0.035 - 0.05 m (outer radius at the rim)        always
taper               0.72 - 0.95 (bottom / rim radius)               tapered
bulge               0.04 - 0.14 (barrel: extra radius at mid        barrel
                    height, fraction of the radius)
wall                0.004 - 0.008 m                                 always
bottom              0.006 - 0.012 m                                 always
foot_recess         bool (0.5): a shallow recess under the foot     always
handle              bool (0.75)                                     always
handle_shape        "round" | "square"                              handle
handle_span         0.45 - 0.75 (handle height / mug height)        handle
handle_reach        0.022 - 0.04 m (how far it sticks out)          handle
handle_thickness    0.005 - 0.010 m (tube radius)                   handle
==================  ==============================================  ===========================

A mug without a handle has genus 0 (Euler characteristic 2); a handle adds one handle in the
topological sense too (genus 1, Euler characteristic 0).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "mug"


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one mug's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "body_shape": s.choice(["cylinder", "tapered", "barrel"]),
        "height": s.uniform(0.08, 0.12),
        "radius": s.uniform(0.035, 0.05),
        "taper": s.uniform(0.72, 0.95),
        "bulge": s.uniform(0.04, 0.14),
        "wall": s.uniform(0.004, 0.008),
        "bottom": s.uniform(0.006, 0.012),
        "foot_recess": s.flag(0.5),
        "handle": s.flag(0.75),
        "handle_shape": s.choice(["round", "square"]),
        "handle_span": s.uniform(0.45, 0.75),
        "handle_reach": s.uniform(0.022, 0.04),
        "handle_thickness": s.uniform(0.005, 0.010),
    }


def outer_radius(p: dict[str, Any], z: np.ndarray) -> np.ndarray:
    """Outer radius (m) of the body at heights ``z`` (m, 0 = foot, ``height`` = rim)."""
    u = np.asarray(z, dtype=float) / p["height"]
    r = p["radius"]
    if p["body_shape"] == "tapered":
        return r * (p["taper"] + (1.0 - p["taper"]) * u)
    if p["body_shape"] == "barrel":
        return r * (1.0 + p["bulge"] * np.sin(math.pi * u))
    return np.full_like(u, r)


def body_profile(p: dict[str, Any], n: int = 24) -> list[tuple[float, float]]:
    """Closed (r, z) profile of the solid body (before the cavity), through the axis."""
    h = p["height"]
    chamfer = 0.003
    z = np.linspace(chamfer, h, n)
    r = outer_radius(p, z)
    r0 = float(outer_radius(p, np.array([0.0]))[0])
    pts = [(0.0, 0.0), (r0 - chamfer, 0.0)]
    pts += [(float(ri), float(zi)) for ri, zi in zip(r, z, strict=True)]
    pts.append((0.0, h))
    return pts


def cavity(p: dict[str, Any], body: g.CrossSection, n_seg: int) -> g.Manifold:
    """The inside: the body profile offset inwards by the wall, extended up through the rim."""
    h, wall = p["height"], p["wall"]
    bottom = max(p["bottom"], wall)
    inner = body.offset(-wall, g.m3d.JoinType.Round, 2.0, 16)
    # The offset also pulls the profile away from the axis and the rim down by the wall: restore
    # the axis strip and open the top, then keep the bottom thickness.
    strip = g.polygon(
        [(0.0, bottom), (wall * 2.0, bottom), (wall * 2.0, h + 0.01), (0.0, h + 0.01)]
    )
    rim_r = float(outer_radius(p, np.array([h]))[0]) - wall
    lo_r = float(outer_radius(p, np.array([h - 2 * wall]))[0]) - wall
    top = g.polygon([(0.0, h - 2 * wall), (lo_r, h - 2 * wall), (rim_r, h + 0.01), (0.0, h + 0.01)])
    keep = g.polygon([(0.0, bottom), (1.0, bottom), (1.0, h + 0.02), (0.0, h + 0.02)])
    section = (inner + strip + top) ^ keep
    return g.Manifold.revolve(section, n_seg, 360.0)


def _handle(p: dict[str, Any], ref: float) -> g.Manifold:
    h, wall = p["height"], p["wall"]
    span, reach, tr = p["handle_span"] * h, p["handle_reach"], p["handle_thickness"]
    zc = 0.52 * h
    z_top, z_bot = zc + span / 2 - tr, zc - span / 2 + tr
    r_top = float(outer_radius(p, np.array([z_top]))[0])
    r_bot = float(outer_radius(p, np.array([z_bot]))[0])
    # Both ends start inside the wall; whatever reaches the cavity is cut away with it.
    x_in_top, x_in_bot = r_top - wall / 2, r_bot - wall / 2
    x_out = max(r_top, r_bot) + reach
    n = g.segments(tr, ref, lo=12, hi=16)
    if p["handle_shape"] == "square":
        pts = [
            (x_in_top, 0.0, z_top),
            (x_out, 0.0, z_top),
            (x_out, 0.0, z_bot),
            (x_in_bot, 0.0, z_bot),
        ]
        return g.polyline_tube(pts, tr, n)
    # Round: a C-shaped half ellipse, swept as a chain of short capsules.
    x0 = (x_in_top + x_in_bot) / 2
    a = x_out - x0
    b = (z_top - z_bot) / 2
    k = 12
    ts = np.linspace(-math.pi / 2 - 0.25, math.pi / 2 + 0.25, k)
    pts = [(x0 + a * math.cos(t), 0.0, zc + b * math.sin(t)) for t in ts]
    return g.polyline_tube(pts, tr, n)


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The mug as one manifold3d solid, in metres, standing on z = 0."""
    h, r = p["height"], p["radius"]
    ref = max(h, 2 * r + (p["handle_reach"] if p["handle"] else 0.0))
    n_seg = g.segments(r, ref, lo=32, hi=64)
    profile = g.polygon(body_profile(p))
    parts = [g.Manifold.revolve(profile, n_seg, 360.0)]
    if p["handle"]:
        parts.append(_handle(p, ref))
    cutters = [cavity(p, profile, n_seg)]
    if p["foot_recess"]:
        r0 = float(outer_radius(p, np.array([0.0]))[0])
        cutters.append(g.cylinder((0, 0, -0.001), (0, 0, 0.0025), r0 - 0.008, r0 - 0.008, n_seg))
    return g.on_floor(g.difference(g.union(parts), cutters))
