"""ConvONet on scene lattices: the U-Net's reach is bounded as stated, and the feature volume
stitched from sliding windows equals the whole-scene pass on every query (no seams)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.methods.convonet import (
    ConvONet,
    ConvONetConfig,
    ConvONetModelConfig,
    UNet3d,
    unet3d_radius,
)
from core.methods.convonet_scene import (
    VolumeFrame,
    decode_volume,
    encode_volume,
    sliding_window_features,
    window_margin,
)


def _scene_model(levels: int = 2, norm: str = "none") -> ConvONet:
    torch.manual_seed(0)
    model = ConvONet(
        ConvONetConfig(
            model=ConvONetModelConfig(
                features="grid", grid_resolution=8, c_dim=8, encoder_hidden=8, unet3d_levels=levels,
                unet3d_filters=8, unet3d_norm=norm, decoder_hidden=8,
            )
        )
    )  # fmt: skip
    for p in model.parameters():  # residual blocks start at zero: give every layer weights
        torch.nn.init.normal_(p, std=0.2)
    return model.eval()


@pytest.mark.parametrize("levels", [1, 2, 3])
def test_unet3d_reach_is_within_the_bound(levels: int) -> None:
    torch.manual_seed(1)
    net = UNet3d(4, 4, levels=levels, filters=8, norm="none").eval()
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.3)
    r = unet3d_radius(levels)
    n = 2 * r + 2**levels + 4
    n += (-n) % 2 ** (levels - 1)
    x = torch.rand(1, 4, n, n, n)
    y = x.clone()
    c = n // 2
    y[0, :, c, c, c] += 1.0
    with torch.no_grad():
        diff = (net(x) - net(y)).abs().amax(1)[0]
    changed = torch.nonzero(diff > 0)
    assert len(changed) > 1
    reach = int((changed - c).abs().max())
    assert reach <= r, (reach, r)
    assert reach >= r // 3  # the bound is not absurdly loose


def test_sliding_windows_equal_the_whole_scene_on_every_query() -> None:
    model = _scene_model(levels=2)
    g = torch.Generator().manual_seed(2)
    # A 3 m x 2 m x 1 m "room": a floor and a wall of points plus a few boxes' worth of noise.
    floor = torch.rand(3000, 3, generator=g) * torch.tensor([3.0, 2.0, 0.0])
    wall = torch.rand(2000, 3, generator=g) * torch.tensor([3.0, 0.0, 1.0]) + torch.tensor(
        [0, 2.0, 0]
    )
    blob = torch.rand(1000, 3, generator=g) * 0.5 + torch.tensor([1.0, 0.8, 0.0])
    # In float64, so that "equal" means equal: float32 convolutions of different window sizes
    # round differently, by about 1e-5 of the features' scale.
    model = model.double()
    points = torch.cat([floor, wall, blob]).double()
    f = 2 ** (model.config.model.unet3d_levels - 1)
    frame = VolumeFrame.covering(points.min(0).values.numpy(), points.max(0).values.numpy(), 0.1, f)
    assert all(n % f == 0 for n in frame.shape)
    with torch.no_grad():
        whole = encode_volume(model, points, frame)
        stitched, n_windows = sliding_window_features(model, points, frame, keep=8)
        assert n_windows > 8 and window_margin(model) > 0
        torch.testing.assert_close(stitched, whole, atol=1e-10, rtol=1e-10)
        queries = (
            torch.rand(20000, 3, generator=g, dtype=torch.float64)
            * torch.tensor([3.2, 2.2, 1.2], dtype=torch.float64)
            - 0.1
        )
        torch.testing.assert_close(
            decode_volume(model, stitched, frame, queries),
            decode_volume(model, whole, frame, queries),
            atol=1e-10,
            rtol=1e-10,
        )


def test_features_do_not_depend_on_where_the_lattice_starts() -> None:
    """Shifting the scene by whole voxels shifts its lattice cells and nothing else: the networks
    see positions inside their voxel. (float64 and a binary voxel size, so the shift is exact.)"""
    model = _scene_model(levels=2).double()
    g = torch.Generator().manual_seed(3)
    points = torch.rand(2000, 3, generator=g, dtype=torch.float64)
    shift = torch.tensor([0.75, -1.5, 3.0], dtype=torch.float64)  # 6, -12, 24 voxels of 1/8
    frame = VolumeFrame.covering(np.zeros(3), np.ones(3), 0.125, 2)
    moved = VolumeFrame.covering(shift.numpy(), shift.numpy() + 1, 0.125, 2)
    assert moved.shape == frame.shape
    assert np.subtract(moved.start, frame.start).tolist() == [6, -12, 24]
    with torch.no_grad():
        a = encode_volume(model, points, frame)
        b = encode_volume(model, points + shift, moved)
    torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_sliding_windows_refuse_a_global_unet() -> None:
    model = _scene_model(norm="group")
    frame = VolumeFrame.covering(np.zeros(3), np.ones(3), 0.1, 2)
    with pytest.raises(ValueError, match="local U-Net"):
        sliding_window_features(model, torch.rand(10, 3), frame)
