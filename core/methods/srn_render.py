"""Pictures of a trained SRN: any camera rendered to RGB and depth, the ray marcher's per-step
depth maps as one strip (the paper's interpretability figure), a turntable, and the training
snapshots (held-out views beside their renders).

Cameras are the dataset's: K (3, 3) pixels, c2w (4, 4) OpenCV camera-to-world in metres, and the
instance's frame (loc, scale) maps them into the canonical frame SRN works in (:mod:`core.rays`).
Depth maps are planar depth in metres, as in the dataset's depth/*.exr.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.methods.srn import SRN
from core.rays import view_rays
from datagen import conventions as cv


@torch.no_grad()
def render_camera(
    model: SRN,
    z: torch.Tensor | None,
    K: np.ndarray,
    c2w: np.ndarray,
    width: int,
    height: int,
    loc: Any,
    scale: float,
    chunk: int = 8192,
    steps: bool = False,
) -> dict[str, Any]:
    """``{"rgb": (H, W, 3) in [0, 1], "depth": (H, W) planar metres}``, and with ``steps`` the
    planar depth after every marcher step, ``"steps"``: (S + 1, H, W)."""
    from core.nn import eval_mode

    device = next(model.parameters()).device
    o, d, to_t = view_rays(K, c2w, width, height, loc, scale)
    rgb, t, per_step = [], [], []
    with eval_mode(model):
        for s in range(0, len(o), chunk):
            out = model.render(
                z,
                torch.as_tensor(o[s : s + chunk], dtype=torch.float32, device=device)[None],
                torch.as_tensor(d[s : s + chunk], dtype=torch.float32, device=device)[None],
            )
            rgb.append(((out["rgb"][0] + 1) / 2).clamp(0, 1).cpu().numpy())
            t.append(out["t"][0].cpu().numpy())
            if steps:
                per_step.append(torch.stack(out["steps"])[:, 0].cpu().numpy())
    to_t = to_t.astype(np.float32)
    result: dict[str, Any] = {
        "rgb": np.concatenate(rgb).reshape(height, width, 3),
        "depth": (np.concatenate(t) / to_t).reshape(height, width),
    }
    if steps:
        result["steps"] = (np.concatenate(per_step, axis=1) / to_t).reshape(-1, height, width)
    return result


def depth_image(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) planar depth -> (H, W, 3) uint8, near white to far black (clipped)."""
    x = 1.0 - np.clip((depth - near) / max(far - near, 1e-9), 0.0, 1.0)
    return np.repeat((x * 255).round().astype(np.uint8)[..., None], 3, axis=-1)


def strip(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Images (H, W, 3) uint8 side by side on white."""
    h = max(i.shape[0] for i in images)
    out = np.full((h, sum(i.shape[1] for i in images) + gap * (len(images) - 1), 3), 255, np.uint8)
    x = 0
    for img in images:
        out[: img.shape[0], x : x + img.shape[1]] = img
        x += img.shape[1] + gap
    return out


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)


def step_strip(steps: np.ndarray, near: float, far: float) -> np.ndarray:
    """The marcher's depth after each step (S + 1, H, W) as one strip, left to right."""
    return strip([depth_image(s, near, far) for s in steps])


def turntable_poses(
    centre: np.ndarray, radius: float, elevation_deg: float, n: int
) -> list[np.ndarray]:
    """n camera-to-world poses circling ``centre`` (+Z up) at ``radius`` and the elevation."""
    el = np.radians(elevation_deg)
    poses = []
    for k in range(n):
        az = 2 * np.pi * k / n
        eye = centre + radius * np.array(
            [np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]
        )
        poses.append(cv.look_at(eye, centre))
    return poses


def write_png(path: Path, image: np.ndarray) -> None:
    from datagen.dataset import write_png as _write

    path.parent.mkdir(parents=True, exist_ok=True)
    _write(path, image)
