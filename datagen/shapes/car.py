"""Car: a lower body and a cabin (each the intersection of side, plan and front views), wheel
wells, four wheels on two axles, and optional mirrors, spoiler and roof rack.

Built in metres (frame: see :mod:`.primitives`); the car's length runs along Y with its nose at
-Y (front), width along X, wheels on the ground at z = 0.

Parameter space (all keys always present):

=================  =================================================  =========================
key                range / choices                                    used when
=================  =================================================  =========================
body_style         "sedan" | "hatchback" | "suv" | "pickup" | "van"   always
length             3.6 - 5.2 m                                        always
width              1.65 - 2.0 m                                       always
belt_u             0 - 1: belt-line height within the style's range   always
                   (sedan, hatchback 0.85 - 0.95 m; suv 0.98 - 1.10;
                   pickup 1.00 - 1.10; van 0.95 - 1.05)
roof_u             0 - 1: roof height within the style's range        always
                   (sedan 1.38 - 1.50 m; hatchback 1.42 - 1.55; suv
                   1.65 - 1.85; pickup 1.75 - 1.90; van 1.85 - 2.05)
cabin_shift        -0.03 - 0.03 (fraction of the length)              always
wheel_radius       0.28 - 0.40 m                                      always
wheel_width        0.18 - 0.28 m                                      always
ride_fraction      0.40 - 0.70 (body bottom height / wheel radius)    always
front_overhang     0.16 - 0.22 (fraction of the length)               always
wheelbase          0.56 - 0.66 (fraction of the length)               always
wheel_style        "solid" | "spoked"                                 always
n_wheel_holes      4 - 7 (through holes between hub and rim)          spoked
mirrors            bool (0.8)                                         always
spoiler            bool (0.25)                                        sedan, hatchback
roof_rack          bool (0.25)                                        suv, van, hatchback
=================  =================================================  =========================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "car"

# Per style: belt-line range, roof range, and stations along the length (0 = nose, 1 = tail):
# windshield base, roof front, roof rear, cabin rear.
_STYLES: dict[str, dict[str, tuple[float, ...]]] = {
    "sedan": {"belt": (0.85, 0.95), "roof": (1.38, 1.50), "st": (0.30, 0.44, 0.66, 0.82)},
    "hatchback": {"belt": (0.85, 0.95), "roof": (1.42, 1.55), "st": (0.28, 0.40, 0.84, 0.97)},
    "suv": {"belt": (0.98, 1.10), "roof": (1.65, 1.85), "st": (0.25, 0.36, 0.93, 0.985)},
    "pickup": {"belt": (1.00, 1.10), "roof": (1.75, 1.90), "st": (0.25, 0.35, 0.52, 0.56)},
    "van": {"belt": (0.95, 1.05), "roof": (1.85, 2.05), "st": (0.10, 0.22, 0.97, 0.99)},
}


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one car's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "body_style": s.choice(list(_STYLES)),
        "length": s.uniform(3.6, 5.2),
        "width": s.uniform(1.65, 2.0),
        "belt_u": s.uniform(0.0, 1.0),
        "roof_u": s.uniform(0.0, 1.0),
        "cabin_shift": s.uniform(-0.03, 0.03),
        "wheel_radius": s.uniform(0.28, 0.40),
        "wheel_width": s.uniform(0.18, 0.28),
        "ride_fraction": s.uniform(0.40, 0.70),
        "front_overhang": s.uniform(0.16, 0.22),
        "wheelbase": s.uniform(0.56, 0.66),
        "wheel_style": s.choice(["solid", "spoked"]),
        "n_wheel_holes": s.integer(4, 7),
        "mirrors": s.flag(0.8),
        "spoiler": s.flag(0.25),
        "roof_rack": s.flag(0.25),
    }


def _lerp(rng: tuple[float, ...], u: float) -> float:
    return rng[0] + u * (rng[1] - rng[0])


def _wheel(p: dict[str, Any], ref: float) -> g.Manifold:
    """One wheel in a local frame: axis +Z, centred at the origin."""
    wr, ww = p["wheel_radius"], p["wheel_width"]
    c = 0.04
    n = g.segments(wr, ref, lo=32, hi=48)
    tire = g.revolve(
        [
            (0.0, -ww / 2),
            (wr - c, -ww / 2),
            (wr, -ww / 2 + c),
            (wr, ww / 2 - c),
            (wr - c, ww / 2),
            (0.0, ww / 2),
        ],
        n,
    )
    rim_r, hub_r = 0.66 * wr, 0.2 * wr
    depth = 0.3 * ww
    cut = [
        g.cylinder((0, 0, ww / 2 - depth), (0, 0, ww / 2 + 0.01), rim_r, rim_r, n),
        g.cylinder((0, 0, -ww / 2 - 0.01), (0, 0, -ww / 2 + depth), rim_r, rim_r, n),
    ]
    wheel = g.difference(tire, cut)
    hub = g.cylinder((0, 0, -ww / 2 + 0.02), (0, 0, ww / 2 - 0.02), hub_r, hub_r, 24)
    wheel = g.union([wheel, hub])
    if p["wheel_style"] == "spoked":
        k = p["n_wheel_holes"]
        rh = 0.42 * (rim_r - hub_r) * min(1.0, 3.0 / k * 1.3)
        rc = (rim_r + hub_r) / 2
        holes = []
        for i in range(k):
            a = 2 * math.pi * i / k
            ctr = (rc * math.cos(a), rc * math.sin(a))
            holes.append(g.cylinder((*ctr, -ww), (*ctr, ww), rh, rh, 16))
        wheel = g.difference(wheel, holes)
    return wheel


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The car as one manifold3d solid, in metres, standing on its wheels at z = 0."""
    style = _STYLES[p["body_style"]]
    L, W = p["length"], p["width"]
    wr, ww = p["wheel_radius"], p["wheel_width"]
    zb = _lerp(style["belt"], p["belt_u"])
    zr = _lerp(style["roof"], p["roof_u"])
    ride = p["ride_fraction"] * wr
    ref = L
    st = [min(0.995, max(0.02, t + p["cabin_shift"])) for t in style["st"]]

    def y(t: float) -> float:
        return -L / 2 + t * L

    # Lower body: side profile (y, z) intersected with a rounded plan and a rounded front view.
    nose_z = zb - 0.14 if p["body_style"] != "van" else zb - 0.06
    deck = zb + 0.03
    side = g.polygon(
        [
            (y(0.03), ride),
            (y(0.0), ride + 0.28 * (zb - ride)),
            (y(0.01), nose_z),
            (y(st[0]), zb),
            (y(0.99), deck),
            (y(1.0), ride + 0.35 * (zb - ride)),
            (y(0.97), ride),
        ]
    )
    side = g.round_corners(side, 0.1, 16)
    plan = g.round_corners(g.CrossSection.square((W, L), True), 0.3, 24)
    front = g.round_corners(
        g.polygon(
            [
                (-0.48 * W, ride),
                (0.48 * W, ride),
                (0.5 * W, ride + 0.45 * (zb - ride)),
                (0.47 * W, zb + 0.1),
                (-0.47 * W, zb + 0.1),
                (-0.5 * W, ride + 0.45 * (zb - ride)),
            ]
        ),
        0.08,
        16,
    )
    body = g.intersection(
        [
            g.extrude(side, "x", -W / 2, W / 2),
            g.extrude(plan, "z", 0.0, zb + 0.2),
            g.extrude(front, "y", -L / 2, L / 2),
        ]
    )

    # Cabin (greenhouse), sunk 8 cm into the body so the two fuse.
    cab_side = g.round_corners(
        g.polygon(
            [
                (y(st[0]) - 0.05, zb - 0.08),
                (y(st[1]), zr),
                (y(st[2]), zr),
                (y(st[3]), zb - 0.08),
            ]
        ),
        0.08,
        16,
    )
    cab_front = g.round_corners(
        g.polygon(
            [
                (-0.47 * W, zb - 0.08),
                (0.47 * W, zb - 0.08),
                (0.37 * W, zr),
                (-0.37 * W, zr),
            ]
        ),
        0.1,
        16,
    )
    cabin = g.intersection(
        [
            g.extrude(cab_side, "x", -W / 2, W / 2),
            g.extrude(cab_front, "y", -L / 2, L / 2),
        ]
    )
    parts = [body, cabin]

    # Axles and wheel wells.
    y_f = -L / 2 + p["front_overhang"] * L
    y_r = min(y_f + p["wheelbase"] * L, L / 2 - wr - 0.25)
    gap = 0.05
    well_d = ww + 0.08
    x_w = W / 2 - 0.03 - ww / 2
    cutters = []
    for ya in (y_f, y_r):
        for sx in (-1.0, 1.0):
            x0 = sx * (W / 2 - well_d)
            x1 = sx * (W / 2 + 0.2)
            cutters.append(g.cylinder((x0, ya, wr), (x1, ya, wr), wr + gap, wr + gap, 32))
    if p["body_style"] == "pickup":
        floor = max(zb - 0.45, 2 * wr + gap + 0.05)
        floor = min(floor, zb - 0.1)
        cutters.append(
            g.box_minmax((-W / 2 + 0.07, y(0.60), floor), (W / 2 - 0.07, y(0.985), zr + 1.0))
        )
    solid = g.difference(g.union(parts), cutters)

    extras: list[g.Manifold] = [solid]
    wheel = _wheel(p, ref)
    for ya in (y_f, y_r):
        extras.append(g.cylinder((-x_w, ya, wr), (x_w, ya, wr), 0.05, 0.05, 16))  # axle
        for sx in (-1.0, 1.0):
            # The wheel is symmetric about its mid-plane: one rotation (axis +Z -> +X) fits both.
            extras.append(g.transform(wheel, g.rot_y(90.0), (sx * x_w, ya, wr)))
    if p["mirrors"]:
        ym = y(st[0]) + 0.18
        for sx in (-1.0, 1.0):
            extras.append(
                g.capsule(
                    (sx * (W / 2 - 0.1), ym, zb + 0.02),
                    (sx * (W / 2 + 0.06), ym + 0.02, zb + 0.08),
                    0.025,
                    12,
                )
            )
            extras.append(
                g.rounded_box(
                    (sx * (W / 2 + 0.09), ym + 0.03, zb + 0.1), (0.1, 0.07, 0.12), 0.02, 8
                )
            )
    if p["spoiler"] and p["body_style"] in ("sedan", "hatchback"):
        if p["body_style"] == "sedan":
            yc, z0 = y(0.955), deck - 0.06
            for sx in (-1.0, 1.0):
                extras.append(g.box((sx * 0.3 * W, yc, z0 + 0.1), (0.05, 0.08, 0.2)))
            extras.append(g.rounded_box((0, yc + 0.02, z0 + 0.2), (0.85 * W, 0.22, 0.04), 0.015, 8))
        else:
            extras.append(
                g.rounded_box((0, y(st[2]) + 0.05, zr - 0.03), (0.7 * W, 0.3, 0.05), 0.02, 8)
            )
    if p["roof_rack"] and p["body_style"] in ("suv", "van", "hatchback"):
        y0, y1 = y(st[1]) + 0.1, y(st[2]) - 0.08
        for sx in (-1.0, 1.0):
            xr = sx * 0.3 * W
            extras.append(
                g.polyline_tube(
                    [
                        (xr, y0, zr - 0.06),
                        (xr, y0, zr + 0.06),
                        (xr, y1, zr + 0.06),
                        (xr, y1, zr - 0.06),
                    ],
                    0.02,
                    8,
                )
            )
    return g.on_floor(g.union(extras))
