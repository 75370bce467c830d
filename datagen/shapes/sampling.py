"""Parameter sampling that yields plain, JSON-stable Python values, and the material sampler.

Every draw goes through :class:`ParamSampler` so that ``params.json`` holds only ``float``,
``int``, ``bool`` and ``str`` (never numpy scalars, which ``json`` refuses), and floats are
rounded to 6 decimals: the stored value is the value the build used, and the file stays readable.
Rounding happens before the build, so rebuilding from the JSON gives the identical mesh.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Decimal places kept for every sampled float (1 micrometre for metric lengths).
DECIMALS = 6

TEXTURES = ("none", "noise", "checker", "wave")


class ParamSampler:
    """Thin wrapper over a ``numpy.random.Generator`` that returns rounded plain values."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def uniform(self, lo: float, hi: float) -> float:
        """Float uniform in [lo, hi)."""
        return round(float(self.rng.uniform(lo, hi)), DECIMALS)

    def integer(self, lo: int, hi: int) -> int:
        """Integer uniform in [lo, hi] (both inclusive)."""
        return int(self.rng.integers(lo, hi + 1))

    def choice(self, options: Sequence[Any], p: Sequence[float] | None = None) -> Any:
        """One of ``options`` (plain Python value), with probabilities ``p`` if given."""
        i = int(self.rng.choice(len(options), p=None if p is None else np.asarray(p, float)))
        return options[i]

    def flag(self, p_true: float) -> bool:
        """True with probability ``p_true``."""
        return bool(self.rng.random() < p_true)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] values to linear RGB (IEC 61966-2-1 transfer function)."""
    c = np.asarray(c, dtype=float)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def sample_material(rng: np.random.Generator) -> dict[str, Any]:
    """A material description for the Blender renderer (which alone interprets it).

    Returns ``base_color`` and ``secondary_color`` (linear RGB, each in [0, 1]^3; the second colour
    is used by the patterned textures), ``roughness`` in [0.2, 0.9], ``texture`` one of
    :data:`TEXTURES` and ``texture_scale`` (the Blender texture node's Scale, applied to the
    object's canonical coordinates, in [2, 20]). Colours are drawn in HSV on the sRGB scale, where
    equal steps look equal, then linearised, because Blender's Base Color input is linear.
    """
    s = ParamSampler(rng)
    h = s.uniform(0.0, 1.0)
    sat = s.uniform(0.05, 0.85)
    val = s.uniform(0.25, 0.95)
    base = srgb_to_linear(np.array(colorsys.hsv_to_rgb(h, sat, val)))
    # The second colour keeps the hue family and changes the brightness, so patterns stay legible.
    val2 = s.uniform(0.1, 0.95)
    second = srgb_to_linear(
        np.array(colorsys.hsv_to_rgb((h + s.uniform(-0.08, 0.08)) % 1.0, sat, val2))
    )
    return {
        "base_color": [round(float(c), DECIMALS) for c in base],
        "secondary_color": [round(float(c), DECIMALS) for c in second],
        "roughness": s.uniform(0.2, 0.9),
        "texture": s.choice(TEXTURES),
        "texture_scale": s.uniform(2.0, 20.0),
    }
