"""Bottle: a body (round or square in section), a shoulder, a neck, an optional lip and cap.

Built in metres (frame: see :mod:`.primitives`); bottles are symmetric, so "front" is -Y only by
convention.

Parameter space (all keys always present):

==================  ===============================================  ==========================
key                 range / choices                                  used when
==================  ===============================================  ==========================
height              0.18 - 0.34 m                                    always
body_radius         0.028 - 0.05 m                                   always
section             "round" 0.7 | "square" 0.3                       always
body_fraction       0.45 - 0.68 (body height / height)               always
shoulder            "round" | "s_curve" | "conical"                  always
shoulder_fraction   0.35 - 0.65 (of the height above the body)       always
neck_radius         0.009 - 0.018 m (at most 0.6 x body_radius)      always
lip                 bool (0.6): a bead ring at the mouth             always
cap                 bool (0.5): a screw cap; capped bottles are      always
                    solid, uncapped ones hollow and open
cap_height          0.012 - 0.03 m                                   cap
wall                0.0025 - 0.004 m                                 not cap
n_grooves           0 - 3 rings pressed into the body                round section
==================  ===============================================  ==========================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "bottle"


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one bottle's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "height": s.uniform(0.18, 0.34),
        "body_radius": s.uniform(0.028, 0.05),
        "section": s.choice(["round", "square"], p=[0.7, 0.3]),
        "body_fraction": s.uniform(0.45, 0.68),
        "shoulder": s.choice(["round", "s_curve", "conical"]),
        "shoulder_fraction": s.uniform(0.35, 0.65),
        "neck_radius": s.uniform(0.009, 0.018),
        "lip": s.flag(0.6),
        "cap": s.flag(0.5),
        "cap_height": s.uniform(0.012, 0.03),
        "wall": s.uniform(0.0025, 0.004),
        "n_grooves": s.integer(0, 3),
    }


def _dims(p: dict[str, Any]) -> tuple[float, float, float, float, float, float]:
    h, r = p["height"], p["body_radius"]
    rn = min(p["neck_radius"], 0.6 * r)
    body_h = p["body_fraction"] * h
    shoulder_h = p["shoulder_fraction"] * (h - body_h)
    lip_h = 0.006 if p["lip"] else 0.0
    return h, r, rn, body_h, shoulder_h, lip_h


def profile(p: dict[str, Any], k: int = 16) -> list[tuple[float, float]]:
    """Closed (r, z) outline of the solid bottle (m), through the axis."""
    h, r, rn, body_h, shoulder_h, lip_h = _dims(p)
    c = 0.004
    pts = [(0.0, 0.0), (r - c, 0.0), (r, c), (r, body_h)]
    u = np.linspace(0.0, 1.0, k)[1:]
    if p["shoulder"] == "round":
        rs = rn + (r - rn) * np.sqrt(np.clip(1.0 - u**2, 0.0, 1.0))
    elif p["shoulder"] == "s_curve":
        rs = rn + (r - rn) * (1.0 + np.cos(math.pi * u)) / 2.0
    else:
        rs = r + (rn - r) * u
    pts += [(float(ri), float(body_h + ui * shoulder_h)) for ri, ui in zip(rs, u, strict=True)]
    if lip_h > 0.0:
        lw = 0.003
        pts += [(rn, h - lip_h), (rn + lw, h - lip_h), (rn + lw, h - 0.0015), (rn + lw - 0.0015, h)]
    else:
        pts.append((rn, h))
    pts.append((0.0, h))
    return pts


def _square_prism(p: dict[str, Any], shrink: float) -> g.Manifold:
    r = p["body_radius"]
    half = 0.82 * r - shrink
    sq = g.round_corners(g.CrossSection.square((2 * half, 2 * half), True), 0.3 * r - shrink, 24)
    return g.extrude(sq, "z", -0.01, p["height"] + 0.05)


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The bottle as one manifold3d solid, in metres, standing on z = 0."""
    h, r, rn, body_h, _, _ = _dims(p)
    n = g.segments(r, h, lo=32, hi=64)
    outline = g.polygon(profile(p))
    body = g.Manifold.revolve(outline, n, 360.0)
    if p["section"] == "square":
        body = g.intersection([body, _square_prism(p, 0.0)])
    parts = [body]
    cutters: list[g.Manifold] = []
    if p["cap"]:
        rc = rn + 0.0035
        ch = p["cap_height"]
        parts.append(
            g.cylinder((0, 0, h - ch), (0, 0, h + 0.003), rc, rc, g.segments(rc, h, lo=24, hi=32))
        )
    else:
        w = p["wall"]
        inner = outline.offset(-w, g.m3d.JoinType.Round, 2.0, 16)
        # Restore the strip along the axis the offset pulled away and open the mouth.
        mouth = g.polygon([(0.0, w), (rn - w, w), (rn - w, h + 0.01), (0.0, h + 0.01)])
        keep = g.polygon([(0.0, w), (1.0, w), (1.0, h + 0.02), (0.0, h + 0.02)])
        cav = g.Manifold.revolve((inner + mouth) ^ keep, n, 360.0)
        if p["section"] == "square":
            cav = g.intersection([cav, _square_prism(p, w)])
        cutters.append(cav)
    if p["section"] == "round":
        for k in range(p["n_grooves"]):
            z = body_h * (0.3 + 0.5 * (k + 0.5) / max(p["n_grooves"], 1))
            ring = g.revolve(
                [
                    (r + 0.0015 * math.cos(a), z + 0.0015 * math.sin(a))
                    for a in np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
                ],
                n,
            )
            cutters.append(ring)
    return g.on_floor(g.difference(g.union(parts), cutters))
