"""Layers shared by the occupancy-network family (ONet, ConvONet, SAP's point encoder).

Each layer follows the authors' `im2mesh/layers.py` (Occupancy Networks, Mescheder et al. 2019),
including its initialisation: the weights of the second linear map of every residual block start
at zero, so a fresh block is its shortcut (identity or projection) plus a constant bias, and
conditional batch norm starts as plain batch norm (gamma = 1, beta = 0 whatever the condition). Tests that want to see a layer react to its
inputs must therefore train or re-initialise it first.

Shape names: B batch, T points (per shape), F / C feature channels, c_dim condition size.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


class ResnetBlockFC(nn.Module):
    """Pre-activation residual block of two linear layers: x_s + fc_1(relu(fc_0(relu(x)))).

    Acts on the last dimension, so any leading shape works: (..., size_in) -> (..., size_out).
    ONet's and ConvONet's PointNet encoders and ConvONet's occupancy decoder use it.

    Args:
        size_in: input features.
        size_out: output features (default size_in).
        size_h: hidden features (default min(size_in, size_out)).
    """

    def __init__(self, size_in: int, size_out: int | None = None, size_h: int | None = None):
        super().__init__()
        size_out = size_in if size_out is None else size_out
        size_h = min(size_in, size_out) if size_h is None else size_h
        self.size_in, self.size_h, self.size_out = size_in, size_h, size_out
        self.fc_0 = nn.Linear(size_in, size_h)
        self.fc_1 = nn.Linear(size_h, size_out)
        self.actvn = nn.ReLU()
        # A learned projection only where the widths differ; bias-free as in the authors' code.
        self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out, bias=False)
        # Zero weights in the residual branch: every block starts as its shortcut plus a constant,
        # which keeps deep stacks well-conditioned from the first step.
        nn.init.zeros_(self.fc_1.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., size_in) -> (..., size_out)."""
        net = self.fc_0(self.actvn(x))
        dx = self.fc_1(self.actvn(net))
        x_s = x if self.shortcut is None else self.shortcut(x)
        return x_s + dx


class CBatchNorm1d(nn.Module):
    """Conditional batch norm: normalise x without affine terms, then gamma(c) * x_hat + beta(c).

    gamma and beta are 1x1 convolutions of the condition c, so c may be one global code per shape
    (B, c_dim) or one code per point (B, c_dim, T).

    Args:
        c_dim: condition channels.
        f_dim: feature channels of x.
        norm_method: "batch_norm" (statistics over batch and points; running statistics in eval
            mode, as ONet) or "instance_norm" (statistics per shape).
    """

    def __init__(self, c_dim: int, f_dim: int, norm_method: str = "batch_norm"):
        super().__init__()
        self.c_dim, self.f_dim = c_dim, f_dim
        self.conv_gamma = nn.Conv1d(c_dim, f_dim, 1)
        self.conv_beta = nn.Conv1d(c_dim, f_dim, 1)
        if norm_method == "batch_norm":
            self.bn: nn.Module = nn.BatchNorm1d(f_dim, affine=False)
        elif norm_method == "instance_norm":
            self.bn = nn.InstanceNorm1d(f_dim, affine=False)
        else:
            raise ValueError(f"unknown norm_method {norm_method!r}")
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Start as unconditional normalisation: gamma = 1, beta = 0 for every c."""
        nn.init.zeros_(self.conv_gamma.weight)
        nn.init.zeros_(self.conv_beta.weight)
        nn.init.ones_(self.conv_gamma.bias)
        nn.init.zeros_(self.conv_beta.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """x: (B, f_dim, T), c: (B, c_dim) or (B, c_dim, T) -> (B, f_dim, T)."""
        if x.shape[0] != c.shape[0] or c.shape[1] != self.c_dim:
            raise ValueError(f"condition {tuple(c.shape)} does not fit features {tuple(x.shape)}")
        if c.dim() == 2:
            c = c.unsqueeze(2)
        net = self.bn(x)
        return self.conv_gamma(c) * net + self.conv_beta(c)


class CResnetBlockConv1d(nn.Module):
    """Residual block of two 1x1 convolutions, each preceded by conditional batch norm and ReLU.

    x_s + fc_1(relu(cbn_1(fc_0(relu(cbn_0(x, c))), c))); per-point, so T query points are
    processed independently except through the batch-norm statistics.

    Args:
        c_dim: condition channels.
        size_in: input channels.
        size_h: hidden channels (default size_in).
        size_out: output channels (default size_in).
        norm_method: see CBatchNorm1d.
    """

    def __init__(
        self,
        c_dim: int,
        size_in: int,
        size_h: int | None = None,
        size_out: int | None = None,
        norm_method: str = "batch_norm",
    ):
        super().__init__()
        size_h = size_in if size_h is None else size_h
        size_out = size_in if size_out is None else size_out
        self.bn_0 = CBatchNorm1d(c_dim, size_in, norm_method=norm_method)
        self.bn_1 = CBatchNorm1d(c_dim, size_h, norm_method=norm_method)
        self.fc_0 = nn.Conv1d(size_in, size_h, 1)
        self.fc_1 = nn.Conv1d(size_h, size_out, 1)
        self.actvn = nn.ReLU()
        self.shortcut = None if size_in == size_out else nn.Conv1d(size_in, size_out, 1, bias=False)
        nn.init.zeros_(self.fc_1.weight)  # starts as its shortcut, as ResnetBlockFC

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """x: (B, size_in, T), c: (B, c_dim) or (B, c_dim, T) -> (B, size_out, T)."""
        net = self.fc_0(self.actvn(self.bn_0(x, c)))
        dx = self.fc_1(self.actvn(self.bn_1(net, c)))
        x_s = x if self.shortcut is None else self.shortcut(x)
        return x_s + dx


@contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Module in eval mode inside the block; the mode it had is restored on exit."""
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


@contextmanager
def deterministic_algorithms() -> Iterator[None]:
    """``torch.use_deterministic_algorithms(True)`` inside the block, the previous setting after.

    With more than one CPU thread, the backward pass of advanced indexing (an accumulating
    ``index_put_``) adds in thread order, so two runs of SAP's fit differed in the fourth digit;
    the deterministic kernels make the same seed give the same mesh."""
    was = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(was)
