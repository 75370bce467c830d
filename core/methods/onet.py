"""Occupancy Networks (Mescheder et al., CVPR 2019), point-cloud-conditioned, as in the authors' code.

Encoder: ResNet PointNet (`im2mesh/encoder/pointnet.py: ResnetPointnet`) maps T input surface
points to one global latent c. Decoder: `im2mesh/onet/models/decoder.py: DecoderCBatchNorm` maps a
query point p and c to an occupancy logit; c enters only through conditional batch norm. The
pointcloud configuration (`configs/pointcloud/onet.yaml`) has c_dim 512, encoder hidden 512,
decoder hidden 256, no latent z (z_dim 0), 300 noisy input points (sigma 0.005), 2048 query points
per shape, batch 64, Adam lr 1e-4, and extraction by MISE from 32^3 with 2 refinements at
threshold 0.2 inside a box of side 1 + padding 0.1.

Frame: the canonical object frame of the dataset (tight bounding box centred at the origin,
longest side 1), so inputs and query points lie in about [-0.55, 0.55]^3. Units: that frame's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from core.nn import CBatchNorm1d, CResnetBlockConv1d, ResnetBlockFC, eval_mode
from core.registry import bounded, check_config


@dataclass
class ONetModelConfig:
    """The network. Small models for tests or CPU runs: lower c_dim and the hidden sizes."""

    dim: int = bounded(3, ge=1)  # coordinates per point
    c_dim: int = bounded(512, ge=1)  # global latent size
    encoder_hidden: int = bounded(
        512, ge=1
    )  # ResnetPointnet hidden_dim (its fc_pos outputs 2x this)
    decoder_hidden: int = bounded(256, ge=1)  # DecoderCBatchNorm hidden_size
    n_blocks: int = bounded(
        5, ge=1
    )  # residual blocks in encoder and in decoder (5 in the authors' code)

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class ONetDataConfig:
    """What each training item holds."""

    n_points: int = bounded(2048, ge=1)  # query points per shape ("points_subsample")
    # The ONet paper fed 300 points; ConvONet's comparison (and issue 4) use 3,000 noisy points for
    # every method, so the baseline sees the same input as the methods measured against it.
    n_inputs: int = bounded(3000, ge=1)  # input surface points per shape ("pointcloud_n")
    input_noise: float = bounded(
        0.005, ge=0
    )  # std of Gaussian noise on input points, object-frame units

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class ONetExtractionConfig:
    """Occupancy threshold (validation IoU and meshes) and the MISE grid."""

    threshold: float = bounded(0.2, gt=0, lt=1)  # occupancy probability at the surface
    padding: float = bounded(0.1, ge=0)  # extraction box side = 1 + padding
    resolution0: int = bounded(32, ge=2)  # MISE initial grid (cells per axis)
    upsampling_steps: int = bounded(2, ge=0)  # MISE refinements: 32 * 2^2 = 128 cells effective
    eval_batch: int = bounded(100_000, ge=1)  # query points per forward pass at extraction time

    def __post_init__(self) -> None:
        check_config(self)

    @property
    def box_size(self) -> float:
        """Side of the cube, centred at the origin, in which meshes are extracted."""
        return 1.0 + self.padding


@dataclass
class ONetConfig:
    """ONet's settings by concern; defaults are the paper's pointcloud config. The optimiser
    (Adam, lr 1e-4, batch 64) is the trainer's (``ONetSpec.train_defaults``)."""

    model: ONetModelConfig = field(default_factory=ONetModelConfig)
    data: ONetDataConfig = field(default_factory=ONetDataConfig)
    extraction: ONetExtractionConfig = field(default_factory=ONetExtractionConfig)


class ResnetPointnet(nn.Module):
    """PointNet of residual FC blocks with max-pooling + concatenation between blocks.

    fc_pos: dim -> 2h; then 5 blocks 2h -> h, each but the last followed by concatenating the
    per-point features with their max over points (back to 2h); max over points; fc_c(relu) -> c.
    Permutation invariant in the T input points.
    """

    def __init__(self, c_dim: int = 512, dim: int = 3, hidden_dim: int = 512, n_blocks: int = 5):
        super().__init__()
        self.c_dim = c_dim
        self.fc_pos = nn.Linear(dim, 2 * hidden_dim)
        self.blocks = nn.ModuleList(
            [ResnetBlockFC(2 * hidden_dim, hidden_dim) for _ in range(n_blocks)]
        )
        self.fc_c = nn.Linear(hidden_dim, c_dim)
        self.actvn = nn.ReLU()

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        """p: (B, T, dim) input points -> c: (B, c_dim)."""
        net = self.fc_pos(p)
        for i, block in enumerate(self.blocks):
            if i > 0:
                pooled = net.max(dim=1, keepdim=True).values.expand_as(net)
                net = torch.cat([net, pooled], dim=2)
            net = block(net)
        net = net.max(dim=1).values
        return self.fc_c(self.actvn(net))


class DecoderCBatchNorm(nn.Module):
    """Occupancy decoder conditioned on c only through conditional batch norm.

    fc_p (1x1 conv dim -> hidden), 5 CResnetBlockConv1d, CBatchNorm1d, ReLU, 1x1 conv -> 1 logit.
    """

    def __init__(self, dim: int = 3, c_dim: int = 512, hidden_size: int = 256, n_blocks: int = 5):
        super().__init__()
        self.fc_p = nn.Conv1d(dim, hidden_size, 1)
        self.blocks = nn.ModuleList(
            [CResnetBlockConv1d(c_dim, hidden_size) for _ in range(n_blocks)]
        )
        self.bn = CBatchNorm1d(c_dim, hidden_size)
        self.fc_out = nn.Conv1d(hidden_size, 1, 1)
        self.actvn = nn.ReLU()

    def forward(self, p: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """p: (B, N, dim) query points, c: (B, c_dim) -> logits (B, N)."""
        net = self.fc_p(p.transpose(1, 2))
        for block in self.blocks:
            net = block(net, c)
        out = self.fc_out(self.actvn(self.bn(net, c)))
        return out.squeeze(1)


class ONet(nn.Module):
    """Occupancy Network: ResnetPointnet encoder + DecoderCBatchNorm decoder (no latent z).

    Batch norm runs on batch statistics in train mode and on running statistics in eval mode, so
    predictions for one shape depend on the rest of the batch only while training.
    """

    def __init__(self, config: ONetConfig | None = None):
        super().__init__()
        self.config = config if config is not None else ONetConfig()
        cfg = self.config
        m = cfg.model
        self.encoder = ResnetPointnet(m.c_dim, m.dim, m.encoder_hidden, m.n_blocks)
        self.decoder = DecoderCBatchNorm(m.dim, m.c_dim, m.decoder_hidden, m.n_blocks)

    def encode(self, inputs: torch.Tensor) -> torch.Tensor:
        """inputs: (B, T, 3) surface points -> c: (B, c_dim)."""
        return self.encoder(inputs)

    def decode(self, p: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """p: (B, N, 3) query points, c: (B, c_dim) -> occupancy logits (B, N)."""
        return self.decoder(p, c)

    def forward(self, p: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """p: (B, N, 3) query points, inputs: (B, T, 3) -> occupancy logits (B, N)."""
        return self.decode(p, self.encode(inputs))

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """BCE-with-logits summed over query points, mean over the batch (authors' compute_loss).

        batch: "inputs" (B, T, 3), "points" (B, N, 3), "occ" (B, N) float in {0, 1}, on the
        model's device. Returns the scalar loss and float stats: "loss" and "iou" (of this batch's
        query points at config.threshold; a cheap training signal, not the evaluation IoU).
        """
        logits = self(batch["points"], batch["inputs"])
        occ = batch["occ"].to(logits.dtype)
        loss = F.binary_cross_entropy_with_logits(logits, occ, reduction="none").sum(-1).mean()
        with torch.no_grad():
            pred = torch.sigmoid(logits) >= self.config.extraction.threshold
            gt = occ >= 0.5
            union = (pred | gt).sum().clamp(min=1)
            iou = (pred & gt).sum() / union
        return loss, {"loss": float(loss.detach()), "iou": float(iou)}

    def predict_occupancy_fn(
        self, inputs: torch.Tensor | np.ndarray
    ) -> Callable[[np.ndarray], np.ndarray]:
        """Fix one shape's latent and return points (M, 3) numpy -> probabilities (M,) numpy.

        inputs: (1, T, 3) (or (T, 3)) surface points in the object frame. The latent is computed
        once here; the returned function evaluates in eval mode without gradients, in chunks of
        config.eval_batch points, on the model's device, and restores the train/eval mode it found.
        """
        device = next(self.parameters()).device
        inputs_t = torch.as_tensor(inputs, dtype=torch.float32).to(device)
        if inputs_t.dim() == 2:
            inputs_t = inputs_t.unsqueeze(0)
        if inputs_t.shape[0] != 1:
            raise ValueError(f"expected one shape (1, T, 3), got {tuple(inputs_t.shape)}")
        with eval_mode(self), torch.no_grad():
            c = self.encode(inputs_t)
        chunk = self.config.extraction.eval_batch

        def occupancy(points: np.ndarray) -> np.ndarray:
            pts = torch.as_tensor(np.asarray(points, dtype=np.float32), device=device)
            out = np.empty(pts.shape[0], dtype=np.float32)
            with eval_mode(self), torch.no_grad():
                for start in range(0, pts.shape[0], chunk):
                    logits = self.decode(pts[None, start : start + chunk], c)
                    out[start : start + chunk] = torch.sigmoid(logits)[0].cpu().numpy()
            return out

        return occupancy
