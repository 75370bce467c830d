"""Airplane: a fuselage of revolution with an upswept tail cone, swept wings, a tail (one of four
layouts) and engines (under the wings, at the rear, or a nose propeller).

Built in metres (frame: see :mod:`.primitives`); the nose points to -Y (front), the wings span
X, +Z is up; the lowest point is moved to z = 0 (airplanes are modelled in flight, no gear).

Parameter space (all keys always present):

=================  ==============================================  ===============================
key                range / choices                                 used when
=================  ==============================================  ===============================
length             18 - 45 m                                       always
fuselage_radius    0.045 - 0.065 (fraction of the length)          always
nose_fraction      0.08 - 0.15 (of the length)                     always
tail_fraction      0.22 - 0.32 (of the length)                     always
upsweep            0.4 - 0.9 (how far the tail cone's bottom       always
                   rises towards a straight top line)
wing_position      "low" | "mid" | "high"                          always
wing_x             0.32 - 0.45 (root leading edge, fraction of     always
                   the length from the nose)
span_ratio         0.8 - 1.2 (wing span / length)                  always
root_chord         0.12 - 0.20 (fraction of the length)            always
taper              0.25 - 0.6 (tip / root chord)                   always
sweep_deg          0 - 38 (quarter-chord sweep; x 0.3 when the     always
                   engines are "prop")
dihedral_deg       -3 - 7                                          always
thickness          0.08 - 0.14 (wing thickness / chord)            always
winglets           bool (0.35)                                     always
engines            "wing2" 0.4 | "wing4" 0.2 | "rear2" 0.2 |       always
                   "prop" 0.2 (nose propeller, no nacelles)
engine_ratio       0.35 - 0.6 (nacelle radius / fuselage radius)   wing2, wing4, rear2
n_blades           2 - 4                                           prop
tail_type          "conventional" 0.45 | "t_tail" 0.25 |           always
                   "v_tail" 0.15 | "twin_fin" 0.15
fin_height         0.10 - 0.17 (fraction of the length)            always
fin_sweep_deg      25 - 50                                         always
hstab_ratio        0.30 - 0.45 (tail span / wing span)             all but v_tail
v_angle_deg        30 - 50 (V-tail surfaces from the vertical)     v_tail
=================  ==============================================  ===============================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import primitives as g
from .sampling import ParamSampler

NAME = "airplane"


def sample_params(rng: np.random.Generator) -> dict[str, Any]:
    """Draw one airplane's parameters (see the module docstring for the space)."""
    s = ParamSampler(rng)
    return {
        "length": s.uniform(18.0, 45.0),
        "fuselage_radius": s.uniform(0.045, 0.065),
        "nose_fraction": s.uniform(0.08, 0.15),
        "tail_fraction": s.uniform(0.22, 0.32),
        "upsweep": s.uniform(0.4, 0.9),
        "wing_position": s.choice(["low", "mid", "high"]),
        "wing_x": s.uniform(0.32, 0.45),
        "span_ratio": s.uniform(0.8, 1.2),
        "root_chord": s.uniform(0.12, 0.20),
        "taper": s.uniform(0.25, 0.6),
        "sweep_deg": s.uniform(0.0, 38.0),
        "dihedral_deg": s.uniform(-3.0, 7.0),
        "thickness": s.uniform(0.08, 0.14),
        "winglets": s.flag(0.35),
        "engines": s.choice(["wing2", "wing4", "rear2", "prop"], p=[0.4, 0.2, 0.2, 0.2]),
        "engine_ratio": s.uniform(0.35, 0.6),
        "n_blades": s.integer(2, 4),
        "tail_type": s.choice(
            ["conventional", "t_tail", "v_tail", "twin_fin"], p=[0.45, 0.25, 0.15, 0.15]
        ),
        "fin_height": s.uniform(0.10, 0.17),
        "fin_sweep_deg": s.uniform(25.0, 50.0),
        "hstab_ratio": s.uniform(0.30, 0.45),
        "v_angle_deg": s.uniform(30.0, 50.0),
    }


class _Fuselage:
    """Fuselage geometry: radius r(s) and centreline height zc(s) along s (0 = nose, L = tail)."""

    def __init__(self, p: dict[str, Any]) -> None:
        self.L = p["length"]
        self.R = p["fuselage_radius"] * self.L
        self.ln = p["nose_fraction"] * self.L
        self.lt = p["tail_fraction"] * self.L
        self.up = p["upsweep"]
        self.r_end = 0.12 * self.R

    def radius(self, s: np.ndarray | float) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        nose = self.R * np.sqrt(np.clip(1.0 - (1.0 - s / self.ln) ** 2, 0.0, 1.0))
        u = np.clip((s - (self.L - self.lt)) / self.lt, 0.0, 1.0)
        tail = self.R - (self.R - self.r_end) * u**1.5
        return np.where(s < self.ln, nose, tail)

    def centre_z(self, s: np.ndarray | float) -> np.ndarray:
        """Height of the cross-section centre: the tail cone's bottom rises, its top stays level."""
        return self.up * (self.R - self.radius(s)) * (np.asarray(s, dtype=float) > self.ln)

    def y(self, s: float) -> float:
        return s - self.L / 2

    def solid(self, n: int) -> g.Manifold:
        k = 14
        s_nose = self.ln * (1.0 - np.cos(np.linspace(0.0, math.pi / 2, k)))
        s_tail = np.linspace(self.L - self.lt, self.L, k)
        s_all = np.concatenate([s_nose, s_tail])
        r_all = self.radius(s_all)
        prof = [(0.0, 0.0)] + [
            (float(r), float(s)) for r, s in zip(r_all[1:], s_all[1:], strict=True)
        ]
        prof.append((0.0, self.L))
        body = g.transform(g.revolve(prof, n), g.rot_x(-90.0), (0.0, -self.L / 2, 0.0))

        def sweep_up(v: np.ndarray) -> np.ndarray:
            out = np.array(v, dtype=float, copy=True)
            out[:, 2] += self.centre_z(out[:, 1] + self.L / 2)
            return out

        return body.warp_batch(sweep_up)


def _section_x(
    x: float, y_le: float, z: float, chord: float, thick: float, eps: float
) -> g.Manifold:
    """A thin slab of airfoil section in the y-z plane at span station x (chord along +Y)."""
    poly = [(y_le + u, z + v) for u, v in g.airfoil(chord, thick)]
    return g.extrude(poly, "x", x, x + eps)


def _section_z(
    z: float, y_le: float, x: float, chord: float, thick: float, eps: float
) -> g.Manifold:
    """A thin slab of airfoil section in the x-y plane at height z (chord along +Y)."""
    poly = [(x + v, y_le + u) for u, v in g.airfoil(chord, thick)]
    return g.extrude(poly, "z", z, z + eps)


def _half_surface(root: g.Manifold, tip: g.Manifold) -> g.Manifold:
    return g.hull([root, tip])


def build_manifold(p: dict[str, Any]) -> g.Manifold:
    """The airplane as one manifold3d solid, in metres, lowest point at z = 0."""
    f = _Fuselage(p)
    L, R = f.L, f.R
    eps = 0.002 * L
    n_fus = 48
    parts = [f.solid(n_fus)]
    right: list[g.Manifold] = []  # surfaces on the +X side, mirrored at the end

    # Main wing.
    sweep = p["sweep_deg"] * (0.3 if p["engines"] == "prop" else 1.0)
    span = p["span_ratio"] * L
    half = span / 2
    c_root = p["root_chord"] * L
    c_tip = c_root * p["taper"]
    zw = {"low": -0.55 * R, "mid": 0.0, "high": 0.6 * R}[p["wing_position"]]
    y_root = f.y(p["wing_x"] * L)
    tan_sw, tan_di = math.tan(math.radians(sweep)), math.tan(math.radians(p["dihedral_deg"]))

    def wing_at(x: float) -> tuple[float, float, float]:
        """(leading-edge y, mid-plane z, chord) of the main wing at span station x >= 0."""
        c = c_root + (c_tip - c_root) * x / half
        return y_root + 0.25 * c_root + x * tan_sw - 0.25 * c, zw + x * tan_di, c

    th = p["thickness"]
    y_tip, z_tip, _ = wing_at(half)
    right.append(
        _half_surface(
            _section_x(0.0, y_root, zw, c_root, th * c_root, eps),
            _section_x(half - eps, y_tip, z_tip, c_tip, th * c_tip, eps),
        )
    )
    if p["winglets"]:
        h_wl = 0.07 * half
        right.append(
            _half_surface(
                _section_x(half - 2 * eps, y_tip, z_tip, c_tip, th * c_tip, eps),
                _section_x(
                    half + 0.25 * h_wl,
                    y_tip + 0.6 * c_tip,
                    z_tip + h_wl,
                    0.4 * c_tip,
                    0.5 * th * c_tip,
                    eps,
                ),
            )
        )

    # Engines.
    er = p["engine_ratio"] * R
    ln = 3.4 * er
    n_eng = 32

    def nacelle(y_front: float, x: float, z: float) -> g.Manifold:
        prof = [
            (0.0, 0.0),
            (0.9 * er, 0.0),
            (er, 0.12 * ln),
            (er, 0.6 * ln),
            (0.65 * er, ln),
            (0.0, ln),
        ]
        body = g.revolve(prof, n_eng)
        intake = g.cylinder((0, 0, -0.01), (0, 0, 0.25 * ln), 0.72 * er, 0.72 * er, n_eng)
        spinner = g.cylinder((0, 0, 0.05 * ln), (0, 0, 0.26 * ln), 0.05 * er, 0.3 * er, 16)
        nac = g.union([g.difference(body, [intake]), spinner])
        return g.transform(nac, g.rot_x(-90.0), (x, y_front, z))

    if p["engines"] in ("wing2", "wing4"):
        stations = [0.34] if p["engines"] == "wing2" else [0.3, 0.62]
        for fr in stations:
            x = fr * half
            y_le, z_mid, c = wing_at(x)
            zc = z_mid - 0.5 * th * c - 1.35 * er  # clear of the wing: only the pylon may touch it
            y_front = y_le - 0.45 * ln
            right.append(nacelle(y_front, x, zc))
            right.append(
                g.hull(
                    [
                        g.box((x, y_front + 0.55 * ln, zc + 0.6 * er), (0.18 * er, 0.5 * ln, eps)),
                        g.box((x, y_le + 0.45 * c, z_mid), (0.18 * er, 0.6 * c, eps)),
                    ]
                )
            )
    elif p["engines"] == "rear2":
        s_e = 0.68 * L
        z_e = float(f.centre_z(s_e)) + 0.3 * R
        x_e = float(f.radius(s_e + 0.5 * ln)) + 1.25 * er
        right.append(nacelle(f.y(s_e), x_e, z_e))
        right.append(g.box((x_e / 2, f.y(s_e) + 0.55 * ln, z_e), (x_e, 0.4 * ln, 0.25 * er)))
    else:
        # Nose propeller: a spinner cone and pitched blades.
        hub_y = f.y(-0.02 * L)
        sp_r = 0.3 * R
        spinner = g.revolve(
            [(0.0, 0.0), (sp_r, 0.0), (0.6 * sp_r, 0.6 * 0.06 * L), (0.0, 0.06 * L)], 32
        )
        parts.append(g.transform(spinner, g.rot_x(90.0), (0.0, f.y(0.03 * L), 0.0)))
        blade = g.rounded_box((0.0, 0.0, 0.0), (0.3 * R, 0.04 * R, 1.6 * R), 0.015 * R, 8)
        blade = g.transform(blade, g.rot_z(30.0), (0.0, 0.0, 0.8 * R))
        for k in range(p["n_blades"]):
            parts.append(g.transform(blade, g.rot_y(360.0 * k / p["n_blades"]), (0.0, hub_y, 0.0)))

    # Tail.
    fin_h = p["fin_height"] * L
    c_fin = 0.55 * f.lt
    s_fin = L - c_fin - 0.01 * L
    z_fin0 = float(f.centre_z(s_fin + 0.5 * c_fin))
    top_line = float(f.centre_z(s_fin) + f.radius(s_fin))
    fin_sw = math.tan(math.radians(p["fin_sweep_deg"]))
    c_fin_tip = 0.55 * c_fin
    fin_tip_y = f.y(s_fin) + fin_h * fin_sw + 0.25 * (c_fin - c_fin_tip)
    z_fin_tip = top_line + fin_h

    def fin(
        x: float, z0: float, z1: float, c0: float, c1: float, y0: float, y1: float
    ) -> g.Manifold:
        return g.hull(
            [
                _section_z(z0, y0, x, c0, 0.1 * c0, eps),
                _section_z(z1 - eps, y1, x, c1, 0.1 * c1, eps),
            ]
        )

    hspan = p["hstab_ratio"] * span / 2
    c_h = 0.6 * c_fin
    c_h_tip = 0.5 * c_h
    h_sw = math.tan(math.radians(min(45.0, sweep + 5.0)))

    def hstab(y_le: float, z: float, c0: float) -> g.Manifold:
        c1 = 0.5 * c0
        y_t = y_le + 0.25 * c0 + hspan * h_sw - 0.25 * c1
        return g.hull(
            [
                _section_x(0.0, y_le, z, c0, 0.1 * c0, eps),
                _section_x(hspan - eps, y_t, z + 0.03 * hspan, c1, 0.1 * c1, eps),
            ]
        )

    tail = p["tail_type"]
    y_h = f.y(L - c_h - 0.015 * L)
    if tail in ("conventional", "twin_fin"):
        z_h = float(f.centre_z(L - 0.5 * c_h))
        right.append(hstab(y_h, z_h, c_h))
    if tail in ("conventional", "t_tail"):
        parts.append(fin(0.0, z_fin0, z_fin_tip, c_fin, c_fin_tip, f.y(s_fin), fin_tip_y))
    if tail == "t_tail":
        right.append(
            hstab(fin_tip_y - 0.1 * c_fin_tip, z_fin_tip - 0.06 * c_fin_tip, 1.1 * c_fin_tip)
        )
    if tail == "twin_fin":
        y_t = y_h + 0.25 * c_h + hspan * h_sw - 0.25 * c_h_tip
        z_t = float(f.centre_z(L - 0.5 * c_h)) + 0.03 * hspan
        tf_h = 0.7 * fin_h
        c0 = 1.3 * c_h_tip
        right.append(
            fin(
                hspan - 0.5 * eps,
                z_t - 0.2 * tf_h,
                z_t + tf_h,
                c0,
                0.6 * c0,
                y_t - 0.15 * c0,
                y_t - 0.15 * c0 + 1.2 * tf_h * fin_sw * 0.5,
            )
        )
    if tail == "v_tail":
        v_h = 1.15 * fin_h
        surf = fin(0.0, 0.0, v_h + (top_line - z_fin0), c_fin, c_fin_tip, f.y(s_fin), fin_tip_y)
        pivot = np.array([0.0, 0.0, z_fin0])
        right.append(g.transform(surf, g.rot_y(p["v_angle_deg"]), pivot))

    right_all = g.union(right)
    parts += [right_all, g.mirror_x(right_all)]
    return g.on_floor(g.union(parts))
