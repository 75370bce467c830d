"""Sofa: a base frame, one seat cushion per seat, a back (with optional back cushions), arms.

Built in metres (frame: see :mod:`.primitives`); the sitter faces -Y, the back is at +Y; "left"
is the sitter's left, which is +X.

Parameter space (all keys always present):

==================  =====================================================  ==================
key                 range / choices                                        used when
==================  =====================================================  ==================
n_seats             1 | 2 | 3 | 4 (0.2 / 0.35 / 0.35 / 0.1)                always
seat_width          0.50 - 0.68 m per seat                                 always
depth               0.78 - 1.00 m                                          always
seat_height         0.38 - 0.48 m (top of the seat cushions)               always
cushion_thickness   0.10 - 0.18 m                                          always
arms                "both" 0.7 | "none" 0.1 | "left" 0.1 | "right" 0.1     always
arm_style           "square" | "rolled"                                    arms
arm_width           0.10 - 0.25 m                                          arms
arm_height          0.12 - 0.28 m above the seat                           arms
back_height         0.30 - 0.55 m above the seat                           always
back_thickness      0.15 - 0.28 m                                          always
back_cushions       bool (0.5)                                             always
back_tilt_deg       0 - 12 degrees                                         back_cushions
base                "legs" 0.7 | "plinth" 0.3                              always
leg_height          0.04 - 0.16 m (plinth height when base is "plinth")    always
leg_radius          0.015 - 0.03 m                                         base == "legs"
roundness           0.015 - 0.06 m edge radius of frame and cushions       always
==================  =====================================================  ==================
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "sofa"


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one sofa's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "n_seats": s.choice([1, 2, 3, 4], p=[0.2, 0.35, 0.35, 0.1]),
        "seat_width": s.uniform(0.50, 0.68),
        "depth": s.uniform(0.78, 1.00),
        "seat_height": s.uniform(0.38, 0.48),
        "cushion_thickness": s.uniform(0.10, 0.18),
        "arms": s.choice(["both", "none", "left", "right"], p=[0.7, 0.1, 0.1, 0.1]),
        "arm_style": s.choice(["square", "rolled"]),
        "arm_width": s.uniform(0.10, 0.25),
        "arm_height": s.uniform(0.12, 0.28),
        "back_height": s.uniform(0.30, 0.55),
        "back_thickness": s.uniform(0.15, 0.28),
        "back_cushions": s.flag(0.5),
        "back_tilt_deg": s.uniform(0.0, 12.0),
        "base": s.choice(["legs", "plinth"], p=[0.7, 0.3]),
        "leg_height": s.uniform(0.04, 0.16),
        "leg_radius": s.uniform(0.015, 0.03),
        "roundness": s.uniform(0.015, 0.06),
    }


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The sofa as one manifold3d solid, in metres, standing on z = 0."""
    n, sw, d = p["n_seats"], p["seat_width"], p["depth"]
    sh, ct, rr = p["seat_height"], p["cushion_thickness"], p["roundness"]
    aw, bt = p["arm_width"], p["back_thickness"]
    arm_sides = {"both": (-1.0, 1.0), "none": (), "left": (1.0,), "right": (-1.0,)}[p["arms"]]
    inner = n * sw
    x_lo = -inner / 2 - (aw if -1.0 in arm_sides else 0.0)
    x_hi = inner / 2 + (aw if 1.0 in arm_sides else 0.0)
    # Re-centre along x so that one-armed sofas are centred too.
    shift = -(x_lo + x_hi) / 2
    x_lo, x_hi = x_lo + shift, x_hi + shift
    c_lo = -inner / 2 + shift  # where the seating span between the arms starts
    ref = max(x_hi - x_lo, d)
    nr = 12

    base_z0 = p["leg_height"]
    frame_top = sh - ct + 0.01  # cushions sink 1 cm into the frame so the union fuses
    parts = [
        g.rounded_box(
            ((x_lo + x_hi) / 2, 0, (base_z0 + frame_top) / 2),
            (x_hi - x_lo, d, frame_top - base_z0),
            rr,
            nr,
        )
    ]
    back_top = sh + p["back_height"]
    parts.append(
        g.rounded_box(
            ((x_lo + x_hi) / 2, d / 2 - bt / 2, (base_z0 + back_top) / 2),
            (x_hi - x_lo, bt, back_top - base_z0),
            rr * 1.5,
            nr,
        )
    )
    # Seat cushions with a 1 cm seam between neighbours: the seams are what make it read as a sofa.
    seat_front, seat_back = -d / 2 - 0.015, d / 2 - bt + 0.03
    for i in range(n):
        xc = c_lo + sw * (i + 0.5)
        parts.append(
            g.rounded_box(
                (xc, (seat_front + seat_back) / 2, sh - ct / 2),
                (sw - 0.01, seat_back - seat_front, ct),
                min(rr * 1.5, ct / 3),
                nr,
            )
        )
    if p["back_cushions"]:
        cy = d / 2 - bt - 0.06
        cz0, cz1 = sh - 0.02, back_top - 0.04
        cush = []
        for i in range(n):
            xc = c_lo + sw * (i + 0.5)
            box = g.rounded_box((xc, 0.0, (cz1 - cz0) / 2), (sw - 0.01, 0.16, cz1 - cz0), 0.05, nr)
            cush.append(g.transform(box, g.rot_x(-p["back_tilt_deg"]), (0.0, cy + 0.02, cz0)))
        parts += cush
    arm_top = sh + p["arm_height"]
    for sx in arm_sides:
        xc = (x_hi - aw / 2) if sx > 0 else (x_lo + aw / 2)
        if p["arm_style"] == "rolled":
            rad = aw * 0.6
            parts.append(
                g.rounded_box(
                    (xc, 0, (base_z0 + arm_top - rad) / 2), (aw, d, arm_top - rad - base_z0), rr, nr
                )
            )
            roll_x = xc + sx * (rad - aw / 2) * 0.6
            parts.append(
                g.capsule(
                    (roll_x, -d / 2 + rad, arm_top - rad),
                    (roll_x, d / 2 - rad, arm_top - rad),
                    rad,
                    g.segments(rad, ref, lo=16, hi=32),
                )
            )
        else:
            parts.append(
                g.rounded_box((xc, 0, (base_z0 + arm_top) / 2), (aw, d, arm_top - base_z0), rr, nr)
            )
    if p["base"] == "plinth":
        parts.append(
            g.box(
                ((x_lo + x_hi) / 2, 0.0, (base_z0 + rr + 0.01) / 2),
                (x_hi - x_lo - 0.06, d - 0.06, base_z0 + rr + 0.01),
            )
        )
    else:
        lr = p["leg_radius"]
        xs = [x_lo + 0.06, x_hi - 0.06]
        if n >= 3:
            xs.append((x_lo + x_hi) / 2)  # long sofas get a middle pair of legs
        nl = g.segments(lr, ref, lo=12, hi=16)
        for x in xs:
            for y in (-d / 2 + 0.06, d / 2 - 0.06):
                parts.append(g.cylinder((x, y, 0.0), (x, y, base_z0 + rr + 0.01), lr * 0.7, lr, nl))
    return g.on_floor(g.union(parts))
