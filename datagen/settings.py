"""Render and supervision settings: one dataclass, recorded in the manifest (bpy-free)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

CAMERA_SAMPLERS = ("sphere", "hemisphere", "fibonacci", "spiral")
TEXTURES = ("random", "none", "noise", "checker", "wave")


@dataclass
class RenderSettings:
    """Everything that determines a rendered instance besides its class and seed.

    Lengths in the canonical object frame (unit cube) for objects; rooms scale camera distances by
    the room size. Angles in degrees.
    """

    views: int = 24
    resolution: int = 128  # square images, pixels
    samples: int = 16  # Cycles samples per pixel
    denoise: bool = False
    fov: float = 40.0  # horizontal field of view, degrees
    sampler: str = "sphere"  # one of CAMERA_SAMPLERS
    distance: tuple[float, float] = (1.6, 2.0)  # camera distance range from the look-at point
    elevation: tuple[float, float] = (-30.0, 80.0)  # degrees above the XY plane
    jitter: float = 0.0  # look-at point jitter (uniform in a cube of this half-size)
    spiral_turns: float = 3.0  # Archimedean spiral: number of turns from pole to pole
    background: tuple[float, float, float] | None = None  # None = transparent film (RGBA PNG)
    randomize_lights: bool = True
    texture: str = "random"  # one of TEXTURES; "random" lets each instance's params decide
    n_points: int = 100_000  # points.npz
    n_surface: int = 100_000  # pointcloud.npz
    padding: float = 0.1  # points.npz sample box is 1 + padding wide
    near_surface_fraction: float = 0.0  # share of points.npz sampled near the surface
    near_surface_sigma: float = 0.01

    def __post_init__(self) -> None:
        if self.sampler not in CAMERA_SAMPLERS:
            raise ValueError(f"sampler must be one of {CAMERA_SAMPLERS}, got {self.sampler!r}")
        if self.texture not in TEXTURES:
            raise ValueError(f"texture must be one of {TEXTURES}, got {self.texture!r}")
        if self.views < 1 or self.resolution < 8 or self.samples < 1:
            raise ValueError("views >= 1, resolution >= 8 and samples >= 1 are required")
        self.distance = tuple(float(x) for x in self.distance)  # JSON gives lists
        self.elevation = tuple(float(x) for x in self.elevation)
        if self.background is not None:
            self.background = tuple(float(x) for x in self.background)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RenderSettings:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown render settings {sorted(unknown)}")
        return cls(**d)


@dataclass
class JobSpec:
    """What ``python -m datagen render`` renders: classes x instances (+ rooms), from a root seed."""

    classes: list[str] = field(default_factory=lambda: ["chair", "table", "mug", "lamp"])
    instances: int = 2  # per class
    rooms: int = 0
    seed: int = 0
    settings: RenderSettings = field(default_factory=RenderSettings)
