"""Convolutional Occupancy Networks (Peng et al., ECCV 2020), point-cloud-conditioned, plain PyTorch.

Encoder (the authors' ``LocalPoolPointnet``): a shallow PointNet (fc_pos: 3 -> 2h, five
``ResnetBlockFC`` 2h -> h) whose blocks after the first see each point's features concatenated
with the max over the points that share its plane pixel or grid cell (summed over the planes);
fc_c maps h -> c_dim; the per-point features are averaged ("scatter mean") onto one plane, three
planes or a volume, and each feature map goes through a U-Net (2D per plane, 3D for the volume).
Decoder (``LocalDecoder``): the features at a query point, bilinear per plane (summed over planes)
or trilinear in the volume, are added before each of five ``ResnetBlockFC`` of width 32; a last
linear map gives the occupancy logit. Scatter is ``Tensor.scatter_reduce_`` (no torch_scatter).

Frame: the canonical object frame (+Z up, longest side 1); inputs and queries lie in about
[-0.55, 0.55]^3. Feature maps cover the cube of side ``1 + padding`` centred at the origin, cut
into ``resolution`` cells per axis. The ShapeNet code's canonical single plane is xz, its ground
plane in +Y-up; ours is +Z up, so the single-plane variant uses the ground plane xy.

One coordinate normalisation serves scatter and sampling (:func:`normalize_coordinate`): cell
``i`` covers ``[i, i + 1) / resolution`` of the unit interval and ``grid_sample`` reads it with
``align_corners=False``, where that cell's centre is the pixel centre. (The authors' code scatters
by ``floor(x * r)`` but samples with ``align_corners=True``, which shifts reads by up to half a cell
against writes; a test here checks that a feature written at a point is read back there.)

Shapes: B shapes, T input points, N query points, C = c_dim, R = resolution.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from core.nn import ResnetBlockFC, eval_mode
from core.registry import RegistryError, bounded, check_config

#: Plane name -> the two coordinate axes it keeps (canonical frame, +Z up).
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
#: Feature layouts: one plane (the ground plane), three planes, or a volume.
FEATURES = {"plane": ("xy",), "triplane": ("xy", "xz", "yz"), "grid": ("grid",)}
#: The published variants, as ``--model.*`` settings (objects: the first three; rooms: grid64).
VARIANTS: dict[str, dict[str, object]] = {
    "plane64": {"features": "plane", "plane_resolution": 64},
    "triplane64": {"features": "triplane", "plane_resolution": 64},
    "grid32": {"features": "grid", "grid_resolution": 32},
    "grid64": {"features": "grid", "grid_resolution": 64},
}
#: Keeps normalised coordinates strictly below 1 so the last cell is index R - 1 (the authors' 10e-4).
_EPS = 1e-3


@dataclass
class ConvONetModelConfig:
    """The network; defaults are the paper's 3-plane 64^2 object model.

    features: "plane" (the ground plane xy), "triplane" (xy, xz, yz) or "grid" (a volume).
    padding: the feature maps cover the cube of side 1 + padding (0.1, as published).
    """

    features: str = "triplane"
    plane_resolution: int = bounded(64, ge=2)  # cells per axis of each plane
    grid_resolution: int = bounded(32, ge=2)  # cells per axis of the volume
    c_dim: int = bounded(32, ge=1)  # feature channels
    encoder_hidden: int = bounded(32, ge=1)  # PointNet block width h
    encoder_blocks: int = bounded(5, ge=2)
    unet_depth: int = bounded(4, ge=1)  # 2D U-Net levels (pools between them: depth - 1)
    unet_filters: int = bounded(32, ge=1)  # 2D U-Net channels at full resolution
    unet3d_levels: int = bounded(3, ge=1)  # 3D U-Net levels
    unet3d_filters: int = bounded(32, ge=8)  # 3D U-Net channels at full resolution
    # "group" (group norm / conv / ReLU, as published) or "none" (conv / ReLU): group norm's
    # statistics span the whole volume, so only "none" gives a scene model whose sliding-window
    # features equal the whole-scene ones (core.methods.convonet_scene).
    unet3d_norm: str = "group"
    decoder_hidden: int = bounded(32, ge=1)
    decoder_blocks: int = bounded(5, ge=1)
    padding: float = bounded(0.1, ge=0)

    def __post_init__(self) -> None:
        check_config(self)
        if self.features not in FEATURES:
            raise RegistryError(
                f"model.features must be one of {sorted(FEATURES)}, got {self.features!r}"
            )
        if self.unet3d_norm not in ("group", "none"):
            raise RegistryError(
                f"model.unet3d_norm must be 'group' or 'none', got {self.unet3d_norm!r}"
            )
        levels = self.unet3d_levels if self.features == "grid" else self.unet_depth
        reso = self.resolution
        if reso % (2 ** (levels - 1)):
            raise RegistryError(
                f"{self.features} resolution {reso} must be divisible by 2^{levels - 1} "
                f"(the U-Net halves it {levels - 1} times)"
            )

    @property
    def keys(self) -> tuple[str, ...]:
        """The feature maps: plane names or "grid"."""
        return FEATURES[self.features]

    @property
    def resolution(self) -> int:
        return self.grid_resolution if self.features == "grid" else self.plane_resolution


@dataclass
class ConvONetDataConfig:
    """What each training item holds (the paper's object setting)."""

    n_points: int = bounded(2048, ge=1)  # query points per shape
    n_inputs: int = bounded(3000, ge=1)  # noisy input surface points per shape
    input_noise: float = bounded(0.005, ge=0)  # std of the input noise, canonical-frame units

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class ConvONetExtractionConfig:
    """Occupancy threshold (validation IoU and meshes) and the MISE grid, as published."""

    threshold: float = bounded(0.2, gt=0, lt=1)
    padding: float = bounded(0.1, ge=0)  # extraction box side = 1 + padding
    resolution0: int = bounded(32, ge=2)
    upsampling_steps: int = bounded(2, ge=0)
    eval_batch: int = bounded(100_000, ge=1)

    def __post_init__(self) -> None:
        check_config(self)

    @property
    def box_size(self) -> float:
        return 1.0 + self.padding


@dataclass
class ConvONetConfig:
    """ConvONet's settings by concern. The optimiser (Adam 1e-4, batch 32) is the trainer's."""

    model: ConvONetModelConfig = field(default_factory=ConvONetModelConfig)
    data: ConvONetDataConfig = field(default_factory=ConvONetDataConfig)
    extraction: ConvONetExtractionConfig = field(default_factory=ConvONetExtractionConfig)


# --- coordinates, scatter and sampling (one normalisation for all three) ---------------------


def normalize_coordinate(p: torch.Tensor, padding: float, key: str) -> torch.Tensor:
    """(..., 3) canonical points -> (..., 2) for a plane or (..., 3) for "grid", in [0, 1).

    The cube of side 1 + padding maps onto [0, 1); points outside it are clamped to the border
    cells (as in the authors' code).
    """
    q = p if key == "grid" else p[..., list(PLANES[key])]
    q = q / (1.0 + padding) + 0.5
    return q.clamp(0.0, 1.0 - _EPS)


def coordinate_to_index(q: torch.Tensor, resolution: int) -> torch.Tensor:
    """(B, T, d) normalised coordinates -> (B, T) flat cell indices, first axis fastest.

    A plane's cell (a, b) is ``a + R * b``, so the map reshaped to (R, R) is (H = b, W = a); a grid
    cell (x, y, z) is ``x + R * (y + R * z)``, (D = z, H = y, W = x): the axis order
    ``grid_sample`` reads its last coordinate dimension in.
    """
    cells = (q * resolution).long()
    index = torch.zeros(cells.shape[:-1], dtype=torch.long, device=q.device)
    for axis in reversed(range(q.shape[-1])):
        index = index * resolution + cells[..., axis]
    return index


def scatter_mean(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """values (B, C, T), index (B, T) in [0, size) -> (B, C, size): the mean of the values of each
    cell's points, 0 where a cell has none.

    A sum divided by counts rather than ``scatter_reduce_(reduce="mean")``: the same numbers, but
    the backward pass is one gather instead of autograd's general scatter-reduce rule.
    """
    b, c, _ = values.shape
    idx = index[:, None, :].expand(-1, c, -1)
    total = values.new_zeros(b, c, size).scatter_add(2, idx, values)
    count = values.new_zeros(b, 1, size).scatter_add_(
        2, index[:, None, :], values.new_ones(b, 1, index.shape[1])
    )
    return total / count.clamp(min=1)


def scatter_max(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """values (B, C, T), index (B, T) -> (B, C, size): each cell's max, 0 where a cell has none."""
    b, c, _ = values.shape
    out = values.new_zeros(b, c, size)
    idx = index[:, None, :].expand(-1, c, -1)
    return out.scatter_reduce_(2, idx, values, reduce="amax", include_self=False)


def local_max(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """values (B, C, T), index (B, T) -> (B, C, T): at each point, the max of its cell's points.

    Equals ``scatter_max(values, index, size).gather(2, index)``; the gradient goes to one point
    that attains each max (torch_scatter's rule, not split between ties). The winners are found
    without autograd and read with one differentiable gather, which makes the backward pass a
    scatter-add: several times faster than autograd's rule for ``amax``, and this runs four times
    per forward pass.
    """
    b, c, t = values.shape
    idx = index[:, None, :].expand(-1, c, -1)
    with torch.no_grad():
        at = scatter_max(values, index, size).gather(2, idx)
        points = torch.arange(t, device=values.device).expand(b, c, t)
        winner = torch.where(values == at, points, -1)
        arg = torch.full((b, c, size), -1, dtype=torch.long, device=values.device)
        arg.scatter_reduce_(2, idx, winner, reduce="amax", include_self=True)
        source = arg.gather(2, idx)
    return values.gather(2, source)


def sample_features(
    features: torch.Tensor, p: torch.Tensor, padding: float, key: str
) -> torch.Tensor:
    """Bilinear (plane, features (B, C, R, R)) or trilinear (grid, (B, C, R, R, R)) features at
    query points p (B, N, 3) -> (B, C, N). Borders are replicated outside the cube."""
    q = normalize_coordinate(p, padding, key)
    vgrid = 2.0 * q - 1.0  # [-1, 1): align_corners=False puts cell i's centre at its pixel centre
    if key == "grid":
        vgrid = vgrid[:, :, None, None]  # (B, N, 1, 1, 3)
    else:
        vgrid = vgrid[:, :, None]  # (B, N, 1, 2)
    out = F.grid_sample(
        features, vgrid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out.reshape(out.shape[0], out.shape[1], -1)


# --- U-Nets -----------------------------------------------------------------------------------


class UNet2d(nn.Module):
    """The authors' 2D U-Net (Jackson Huang's, merge by concatenation, no normalisation):
    ``depth`` levels of two 3x3 conv + ReLU, channels ``filters * 2^level``, max-pool between
    levels, transposed-conv upsampling, a final 1x1 conv. (B, c_in, R, R) -> (B, c_out, R, R)."""

    def __init__(self, c_in: int, c_out: int, depth: int = 4, filters: int = 32):
        super().__init__()
        widths = [filters * 2**i for i in range(depth)]
        self.down = nn.ModuleList()
        prev = c_in
        for w in widths:
            self.down.append(_double_conv2d(prev, w))
            prev = w
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for w in reversed(widths[:-1]):
            self.up.append(nn.ConvTranspose2d(prev, w, kernel_size=2, stride=2))
            self.merge.append(_double_conv2d(2 * w, w))
            prev = w
        self.final = nn.Conv2d(prev, c_out, kernel_size=1)
        for m in self.modules():  # Xavier normal, zero bias (the authors' reset_params)
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.xavier_normal_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < len(self.down) - 1:
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for up, merge in zip(self.up, self.merge, strict=True):
            x = merge(torch.cat([up(x), skips.pop()], dim=1))
        return self.final(x)


def _double_conv2d(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(c_out, c_out, 3, padding=1),
        nn.ReLU(),
    )


class UNet3d(nn.Module):
    """The 3D U-Net of the authors' grid models (pytorch-3dunet's, layer order group norm, conv,
    ReLU, 8 groups): ``levels`` levels of two such 3x3x3 layers, channels ``filters * 2^level``,
    max-pool between levels, nearest-neighbour upsampling + concatenation, a final 1x1x1 conv.
    (B, c_in, R, R, R) -> (B, c_out, R, R, R)."""

    def __init__(
        self, c_in: int, c_out: int, levels: int = 3, filters: int = 32, norm: str = "group"
    ):
        super().__init__()
        self.levels = levels
        widths = [filters * 2**i for i in range(levels)]
        self.down = nn.ModuleList()
        prev = c_in
        for w in widths:
            # pytorch-3dunet's encoder DoubleConv: its first conv goes to w / 2, but never narrower
            # than its input
            self.down.append(_double_conv3d(prev, max(w // 2, prev), w, norm))
            prev = w
        self.merge = nn.ModuleList()
        for w in reversed(widths[:-1]):
            self.merge.append(_double_conv3d(prev + w, w, w, norm))
            prev = w
        self.final = nn.Conv3d(prev, c_out, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            if i > 0:
                x = F.max_pool3d(x, 2)
            x = block(x)
            skips.append(x)
        skips.pop()
        for merge in self.merge:
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[2:], mode="nearest")
            x = merge(torch.cat([skip, x], dim=1))
        return self.final(x)


def _gcr(c_in: int, c_out: int, norm: str) -> list[nn.Module]:
    if norm == "none":  # local: a conv with its bias, then ReLU
        return [nn.Conv3d(c_in, c_out, 3, padding=1), nn.ReLU()]
    groups = 8 if c_in % 8 == 0 else 1  # pytorch-3dunet falls back to 1 group when 8 do not divide
    return [nn.GroupNorm(groups, c_in), nn.Conv3d(c_in, c_out, 3, padding=1, bias=False), nn.ReLU()]


def _double_conv3d(c_in: int, c_mid: int, c_out: int, norm: str = "group") -> nn.Sequential:
    return nn.Sequential(*_gcr(c_in, c_mid, norm), *_gcr(c_mid, c_out, norm))


def unet3d_radius(levels: int) -> int:
    """An upper bound, in full-resolution voxels, on how far the output of :class:`UNet3d` at a
    voxel can depend on its input: two 3x3x3 convolutions per level on the way down (2 * 2^i),
    each 2x max-pool (2^i), and on the way up each nearest upsampling (2^(i+1)) and two
    convolutions (2 * 2^i). A sliding window needs at least this margin around the voxels it
    keeps (tests/core/test_convonet_scene.py checks the bound against a probe)."""
    down = sum(2 * 2**i for i in range(levels))
    pools = sum(2**i for i in range(1, levels))
    up = sum(2 * 2**i + 2 ** (i + 1) for i in range(levels - 1))
    return down + pools + up


# --- encoder and decoder ----------------------------------------------------------------------


class LocalPoolPointnet(nn.Module):
    """Points (B, T, 3) -> feature maps {key: (B, C, R, R) or (B, C, R, R, R)}."""

    def __init__(self, cfg: ConvONetModelConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.encoder_hidden
        self.fc_pos = nn.Linear(3, 2 * h)
        self.blocks = nn.ModuleList([ResnetBlockFC(2 * h, h) for _ in range(cfg.encoder_blocks)])
        self.fc_c = nn.Linear(h, cfg.c_dim)
        if cfg.features == "grid":
            self.unets = nn.ModuleDict(
                {
                    "grid": UNet3d(
                        cfg.c_dim,
                        cfg.c_dim,
                        cfg.unet3d_levels,
                        cfg.unet3d_filters,
                        cfg.unet3d_norm,
                    )
                }
            )
        else:
            # One U-Net shared by the planes, as in the authors' code.
            self.unets = nn.ModuleDict(
                {"plane": UNet2d(cfg.c_dim, cfg.c_dim, cfg.unet_depth, cfg.unet_filters)}
            )

    def cell_indices(self, p: torch.Tensor) -> dict[str, torch.Tensor]:
        """Each input point's cell in every feature map: {key: (B, T)}."""
        cfg = self.cfg
        return {
            k: coordinate_to_index(normalize_coordinate(p, cfg.padding, k), cfg.resolution)
            for k in cfg.keys
        }

    def pool_local(
        self, index: dict[str, torch.Tensor], net: torch.Tensor, size: int | None = None
    ) -> torch.Tensor:
        """net (B, T, F) -> (B, T, F): each point gets the max over its cell's points, summed over
        the feature maps (``size``: cells per map; default the model's own)."""
        if size is None:
            size = self.cfg.resolution ** (3 if self.cfg.features == "grid" else 2)
        values = net.transpose(1, 2)
        pooled = 0
        for idx in index.values():
            pooled = pooled + local_max(values, idx, size)
        return pooled.transpose(1, 2)

    def point_features(
        self, p: torch.Tensor, index: dict[str, torch.Tensor] | None = None, size: int | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """p (B, T, 3) -> per-point features (B, T, C) and their cells (``index``: the cells of
        another layout, e.g. a scene volume of ``size`` cells; default the model's own)."""
        if index is None:
            index = self.cell_indices(p)
        net = self.blocks[0](self.fc_pos(p))
        for block in self.blocks[1:]:
            net = block(torch.cat([net, self.pool_local(index, net, size)], dim=2))
        return self.fc_c(net), index

    def forward(self, p: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        c, index = self.point_features(p)
        values = c.transpose(1, 2)  # (B, C, T)
        r = cfg.resolution
        out = {}
        for key, idx in index.items():
            if key == "grid":
                fea = scatter_mean(values, idx, r**3).reshape(p.shape[0], cfg.c_dim, r, r, r)
                out[key] = self.unets["grid"](fea)
            else:
                fea = scatter_mean(values, idx, r**2).reshape(p.shape[0], cfg.c_dim, r, r)
                out[key] = self.unets["plane"](fea)
        return out


class LocalDecoder(nn.Module):
    """Query points (B, N, 3) + feature maps -> occupancy logits (B, N), or (B, N, out_dim)."""

    def __init__(self, cfg: ConvONetModelConfig, out_dim: int = 1):
        super().__init__()
        self.cfg = cfg
        self.out_dim = out_dim  # 1: occupancy logits (B, N); more: (B, N, out_dim) (SAP's heads)
        hid = cfg.decoder_hidden
        self.fc_p = nn.Linear(3, hid)
        self.fc_c = nn.ModuleList([nn.Linear(cfg.c_dim, hid) for _ in range(cfg.decoder_blocks)])
        self.blocks = nn.ModuleList([ResnetBlockFC(hid) for _ in range(cfg.decoder_blocks)])
        self.fc_out = nn.Linear(hid, out_dim)

    def features_at(self, p: torch.Tensor, features: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, N, C): the features at the query points, summed over the feature maps."""
        c = 0
        for key, fea in features.items():
            c = c + sample_features(fea, p, self.cfg.padding, key)
        return c.transpose(1, 2)

    def forward(self, p: torch.Tensor, features: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.mlp(p, self.features_at(p, features))

    def mlp(self, p: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Positions p (B, N, 3) as the network sees them and their features c (B, N, C) ->
        logits (B, N) (or (B, N, out_dim))."""
        net = self.fc_p(p)
        for fc_c, block in zip(self.fc_c, self.blocks, strict=True):
            net = block(net + fc_c(c))
        out = self.fc_out(F.relu(net))
        return out.squeeze(-1) if self.out_dim == 1 else out


class ConvONet(nn.Module):
    """Convolutional Occupancy Network: LocalPoolPointnet + U-Net(s) + LocalDecoder."""

    def __init__(self, config: ConvONetConfig | None = None):
        super().__init__()
        self.config = config if config is not None else ConvONetConfig()
        self.encoder = LocalPoolPointnet(self.config.model)
        self.decoder = LocalDecoder(self.config.model)

    def encode(self, inputs: torch.Tensor) -> dict[str, torch.Tensor]:
        """inputs (B, T, 3) -> feature maps."""
        return self.encoder(inputs)

    def decode(self, p: torch.Tensor, features: dict[str, torch.Tensor]) -> torch.Tensor:
        """p (B, N, 3) -> logits (B, N)."""
        return self.decoder(p, features)

    def forward(self, p: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        return self.decode(p, self.encode(inputs))

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """BCE with logits summed over query points, mean over the batch (the authors' loss);
        stats "loss" and "iou" (this batch's query points at the threshold)."""
        logits = self(batch["points"], batch["inputs"])
        occ = batch["occ"].to(logits.dtype)
        loss = F.binary_cross_entropy_with_logits(logits, occ, reduction="none").sum(-1).mean()
        with torch.no_grad():
            pred = torch.sigmoid(logits) >= self.config.extraction.threshold
            gt = occ >= 0.5
            iou = (pred & gt).sum() / (pred | gt).sum().clamp(min=1)
        return loss, {"loss": float(loss.detach()), "iou": float(iou)}

    def predict_occupancy_fn(
        self, inputs: torch.Tensor | np.ndarray
    ) -> Callable[[np.ndarray], np.ndarray]:
        """Encode one shape's inputs (1, T, 3) or (T, 3) once; return points (M, 3) numpy ->
        probabilities (M,) numpy, evaluated in chunks of extraction.eval_batch without gradients
        (restoring the train/eval mode it found)."""
        device = next(self.parameters()).device
        x = torch.as_tensor(np.asarray(inputs, dtype=np.float32), device=device)
        if x.dim() == 2:
            x = x[None]
        if x.shape[0] != 1:
            raise ValueError(f"expected one shape (1, T, 3), got {tuple(x.shape)}")
        with eval_mode(self), torch.no_grad():
            features = self.encode(x)
        chunk = self.config.extraction.eval_batch

        def occupancy(points: np.ndarray) -> np.ndarray:
            pts = torch.as_tensor(np.asarray(points, dtype=np.float32), device=device)
            out = np.empty(pts.shape[0], dtype=np.float32)
            with eval_mode(self), torch.no_grad():
                for s in range(0, pts.shape[0], chunk):
                    logits = self.decode(pts[None, s : s + chunk], features)
                    out[s : s + chunk] = torch.sigmoid(logits)[0].cpu().numpy()
            return out

        return occupancy
