"""Scene Representation Networks (Sitzmann, Zollhoefer and Wetzstein, NeurIPS 2019), in plain
PyTorch, as published (``../shared/reference/METHODS.md``, SRN section).

- phi: canonical coordinates (..., 3) -> features (..., F): ``phi_layers`` layers of Linear +
  LayerNorm (no affine) + ReLU, width ``phi_hidden``.
- Class mode: a hypernetwork maps each instance's latent z (``latent_dim``, auto-decoded: one free
  vector per training instance, initialised N(0, 0.01^2)) to phi's weights and biases, one MLP
  ``latent_dim -> hyper_hidden -> in * out + out`` per phi layer, its last layer's initial weights
  scaled by 0.1. Single-scene mode (``single_scene``): phi's own weights, no latents.
- Ray marcher: an LSTM cell (F -> ``lstm_hidden``, forget-gate bias 1) reads phi at the current
  point and a Linear (``lstm_hidden`` -> 1) says how far to step along the ray; a fixed number of
  ``tracing_steps`` (10) from an initial distance N(``init_depth`` = 0.05, 5e-4^2) off the camera;
  gradients of the LSTM state clamped to [-10, 10]. Every step's distance is returned (the
  interpretability strip).
- Pixel generator: per pixel, ``generator_layers`` LayerNorm-ReLU layers of ``generator_hidden``
  from the feature at the final point, then Linear -> RGB in [-1, 1].
- Loss: 200 MSE(rgb) + 1 * mean(z^2) + 1e-3 * 1e4 * mean(min(t, 0)^2) (negative distances).

Frames and units: rays in the instance's canonical frame (:mod:`core.rays`); distances t in
canonical units along unit directions. The canonical frame (longest side 1, centred) is the
ShapeNet normalisation SRN was published on. The published initial distance (0.05) is the
default; the CPU recipes (bench/bench_srn.py, models/srn-mugs) start the marcher at 1.0, nearer
datagen's surfaces (cameras 1.7-2.0 canonical units from the centre), which measured about the
same as 0.05 over the first 500 single-scene iterations (20.7 against 20.4 dB held out).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from core.registry import RegistryError, bounded, check_config


@dataclass
class SRNModelConfig:
    """The networks; defaults are the published sizes (CPU runs and tests use smaller ones)."""

    latent_dim: int = bounded(256, ge=1)
    phi_hidden: int = bounded(256, ge=1)
    phi_layers: int = bounded(4, ge=2)
    hyper_hidden: int = bounded(256, ge=1)
    lstm_hidden: int = bounded(16, ge=1)
    tracing_steps: int = bounded(10, ge=1)
    init_depth: float = bounded(0.05, ge=0)  # canonical units from the camera
    generator_hidden: int = bounded(256, ge=1)
    generator_layers: int = bounded(5, ge=1)
    single_scene: bool = False  # True: phi's own weights, no hypernetwork and no latents
    # Not in the paper: phi reads [x, sin(2^k pi x), cos(2^k pi x)] for k < phi_frequencies (the
    # positional encoding of NeRF); 0 is the published phi on raw coordinates.
    phi_frequencies: int = bounded(0, ge=0, le=12)
    n_latents: int = bounded(0, ge=0)  # one per training instance; 0: set from the dataset

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class SRNLossConfig:
    rgb_weight: float = bounded(200.0, ge=0)
    latent_weight: float = bounded(1.0, ge=0)
    depth_weight: float = bounded(1e-3 * 1e4, ge=0)  # on mean(min(t, 0)^2)

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class SRNDataConfig:
    """Training rays: ``n_rays`` random pixels of one training view per item, views reduced to
    ``resolution`` (a divisor of the dataset's) with their intrinsics; every ``holdout``-th view of
    each instance is kept out of training for validation (0: none).

    ``curriculum``: earlier stages at other resolutions, ``"RES:UNTIL,..."``, SRN's 64 -> 128 px
    schedule being ``resolution 128, curriculum "64:N"``: 64 px views until iteration N, then
    ``resolution``. Validation and reconstruction always use ``resolution``."""

    resolution: int = bounded(64, ge=4)
    n_rays: int = bounded(1024, ge=1)
    holdout: int = bounded(8, ge=0)
    curriculum: str = ""

    def __post_init__(self) -> None:
        check_config(self)
        self.stages()  # a malformed schedule fails here, naming itself

    def stages(self) -> list[tuple[int, int]]:
        """The curriculum as ``[(until_iteration, resolution), ...]``, iterations increasing."""
        out: list[tuple[int, int]] = []
        for part in filter(None, (p.strip() for p in self.curriculum.split(","))):
            try:
                res, until = (int(x) for x in part.split(":"))
            except ValueError:
                raise RegistryError(
                    f"data.curriculum {self.curriculum!r}: expected RES:UNTIL_ITERATION[,...], "
                    f"got {part!r}"
                ) from None
            if res < 4 or until < 1 or (out and until <= out[-1][0]):
                raise RegistryError(
                    f"data.curriculum {self.curriculum!r}: resolutions >= 4 and iterations "
                    "increasing from 1"
                )
            out.append((until, res))
        return out

    def resolution_at(self, iteration: int) -> int:
        """The training resolution at ``iteration``."""
        return next((res for until, res in self.stages() if iteration < until), self.resolution)


@dataclass
class SRNConfig:
    model: SRNModelConfig = field(default_factory=SRNModelConfig)
    loss: SRNLossConfig = field(default_factory=SRNLossConfig)
    data: SRNDataConfig = field(default_factory=SRNDataConfig)


def _layer_sizes(m: SRNModelConfig) -> list[tuple[int, int]]:
    return [(3 + 6 * m.phi_frequencies, m.phi_hidden)] + [(m.phi_hidden, m.phi_hidden)] * (
        m.phi_layers - 1
    )


class HyperLinear(nn.Module):
    """latent (B, Z) -> one phi layer's weight (B, out, in) and bias (B, out)."""

    def __init__(self, latent_dim: int, hidden: int, n_in: int, n_out: int):
        super().__init__()
        self.n_in, self.n_out = n_in, n_out
        self.net = nn.Sequential(
            nn.Linear(latent_dim, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            nn.Linear(hidden, n_in * n_out + n_out),
        )
        last = self.net[-1]
        nn.init.kaiming_normal_(last.weight, nonlinearity="relu", mode="fan_in")
        with torch.no_grad():
            last.weight.mul_(0.1)  # the published initialisation: the last layer scaled by 0.1
            last.bias.zero_()

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(z)
        w = out[:, : self.n_in * self.n_out].view(-1, self.n_out, self.n_in)
        return w, out[:, self.n_in * self.n_out :]


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """x (..., 3) -> (..., 3 + 6 * frequencies): x, then sin and cos of 2^k pi x, k < frequencies."""
    if frequencies == 0:
        return x
    scales = torch.pi * 2.0 ** torch.arange(frequencies, device=x.device, dtype=x.dtype)
    angles = (x[..., None, :] * scales[:, None]).flatten(-2)  # (..., 3 * frequencies)
    return torch.cat([x, torch.sin(angles), torch.cos(angles)], dim=-1)


class Phi:
    """phi with given weights: a list of (weight (B, out, in), bias (B, out)) per layer, reading
    canonical points through :func:`positional_encoding` with ``frequencies``."""

    def __init__(self, layers: list[tuple[torch.Tensor, torch.Tensor]], frequencies: int = 0):
        self.layers, self.frequencies = layers, frequencies

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, R, 3) -> features (B, R, F)."""
        x = positional_encoding(x, self.frequencies)
        for w, b in self.layers:
            x = torch.baddbmm(b[:, None, :], x, w.transpose(1, 2))
            x = F.relu(F.layer_norm(x, x.shape[-1:]))
        return x


class RayMarcher(nn.Module):
    """The LSTM ray marcher: (phi, origins (B, R, 3), unit directions (B, R, 3)) -> the final
    points' features (B, R, F), distances t (B, R) and every step's distances [(B, R)] * (S + 1)."""

    def __init__(self, m: SRNModelConfig):
        super().__init__()
        self.m = m
        self.lstm = nn.LSTMCell(m.phi_hidden, m.lstm_hidden)
        h = m.lstm_hidden
        with torch.no_grad():  # gates i, f, g, o: the forget gate's biases sum to 1
            self.lstm.bias_ih[h : 2 * h].fill_(1.0)
            self.lstm.bias_hh[h : 2 * h].zero_()
        self.step = nn.Linear(h, 1)

    def forward(
        self, phi: Phi, origins: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        b, r, _ = origins.shape
        t = self.m.init_depth + 5e-4 * torch.randn(b, r, 1, device=origins.device)
        if not self.training:  # the mean start, so renders are deterministic
            t = torch.full((b, r, 1), self.m.init_depth, device=origins.device)
        steps = [t[..., 0]]
        state = None
        for _ in range(self.m.tracing_steps):
            x = origins + t * directions
            v = phi(x).reshape(b * r, -1)
            state = self.lstm(v, state)
            if state[0].requires_grad:
                state[0].register_hook(lambda g: g.clamp(-10.0, 10.0))
            t = t + self.step(state[0]).view(b, r, 1)
            steps.append(t[..., 0])
        features = phi(origins + t * directions)
        return features, t[..., 0], steps


class PixelGenerator(nn.Module):
    """features (..., F) -> RGB (..., 3) in [-1, 1] (as trained; not clamped)."""

    def __init__(self, m: SRNModelConfig):
        super().__init__()
        layers: list[nn.Module] = []
        n = m.phi_hidden
        for _ in range(m.generator_layers):
            layers += [
                nn.Linear(n, m.generator_hidden),
                nn.LayerNorm(m.generator_hidden),
                nn.ReLU(),
            ]
            n = m.generator_hidden
        layers.append(nn.Linear(n, 3))
        self.net = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


class SRN(nn.Module):
    """render(instance indices or latents, origins, directions) -> rgb, distances, steps."""

    def __init__(self, config: SRNConfig | None = None):
        super().__init__()
        self.config = config if config is not None else SRNConfig()
        m = self.config.model
        sizes = _layer_sizes(m)
        if m.single_scene:
            self.phi_layers = nn.ModuleList([nn.Linear(i, o) for i, o in sizes])
        else:
            if m.n_latents < 1:
                raise ValueError("model.n_latents must be set (one latent per training instance)")
            self.latents = nn.Embedding(m.n_latents, m.latent_dim)
            nn.init.normal_(self.latents.weight, 0.0, 0.01)
            self.hyper = nn.ModuleList(
                [HyperLinear(m.latent_dim, m.hyper_hidden, i, o) for i, o in sizes]
            )
        self.marcher = RayMarcher(m)
        self.generator = PixelGenerator(m)

    def phi(self, z: torch.Tensor | None, batch: int) -> Phi:
        """phi for latents z (B, Z) (class mode) or phi's own weights repeated B times."""
        m = self.config.model
        if m.single_scene:
            return Phi(
                [
                    (lin.weight.expand(batch, -1, -1), lin.bias.expand(batch, -1))
                    for lin in self.phi_layers
                ],
                m.phi_frequencies,
            )
        assert z is not None
        return Phi([hyper(z) for hyper in self.hyper], m.phi_frequencies)

    def latent(self, index: torch.Tensor) -> torch.Tensor | None:
        return None if self.config.model.single_scene else self.latents(index)

    def render(
        self, z: torch.Tensor | None, origins: torch.Tensor, directions: torch.Tensor
    ) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        """z (B, Z) or None; rays (B, R, 3) -> "rgb" (B, R, 3) in [-1, 1], "t" (B, R), "steps"."""
        phi = self.phi(z, origins.shape[0])
        features, t, steps = self.marcher(phi, origins, directions)
        return {"rgb": self.generator(features), "t": t, "steps": steps}

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """Batch: "idx" (B,) instance indices, "origins"/"directions" (B, R, 3), "rgb" (B, R, 3)
        in [-1, 1]. The published three terms, weighted by :class:`SRNLossConfig`."""
        w = self.config.loss
        z = self.latent(batch["idx"])
        out = self.render(z, batch["origins"], batch["directions"])
        mse = F.mse_loss(out["rgb"], batch["rgb"])
        reg = (z**2).mean() if z is not None else mse.new_zeros(())
        neg = (out["t"].clamp(max=0.0) ** 2).mean()
        loss = w.rgb_weight * mse + w.latent_weight * reg + w.depth_weight * neg
        psnr = -10.0 * torch.log10(mse.detach() / 4.0)  # images span [-1, 1]: peak-to-peak 2
        return loss, {"loss": float(loss.detach()), "mse": float(mse.detach()), "psnr": float(psnr)}
