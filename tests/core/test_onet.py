"""Occupancy Networks model and the shared layers of core.nn."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.extract import extract_mesh
from core.methods.onet import ONet, ONetConfig, ONetModelConfig
from core.metrics import volumetric_iou
from core.nn import CBatchNorm1d, CResnetBlockConv1d, ResnetBlockFC

torch.set_num_threads(1)  # the machine is shared; these models are small

SMALL = {"model": ONetModelConfig(c_dim=32, encoder_hidden=32, decoder_hidden=32)}
RADIUS = 0.35


def _randomise(module: torch.nn.Module, seed: int = 0) -> None:
    """Replace the authors' zero / identity initialisations so every path carries signal."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in module.parameters():
            fan_in = param[0].numel() if param.dim() > 1 else 10
            param.copy_(torch.randn(param.shape, generator=gen) / fan_in**0.5)


def sphere_batch(batch: int, n_inputs: int, n_points: int, seed: int) -> dict[str, torch.Tensor]:
    """Noisy surface points of a sphere as inputs, uniform box points with occupancy as targets."""
    gen = torch.Generator().manual_seed(seed)
    dirs = torch.randn(batch, n_inputs, 3, generator=gen)
    inputs = RADIUS * dirs / dirs.norm(dim=-1, keepdim=True)
    inputs = inputs + 0.005 * torch.randn(inputs.shape, generator=gen)
    points = 1.1 * (torch.rand(batch, n_points, 3, generator=gen) - 0.5)
    occ = (points.norm(dim=-1) < RADIUS).float()
    return {"inputs": inputs, "points": points, "occ": occ}


def test_layer_shapes_and_identity_init() -> None:
    block = ResnetBlockFC(8, 16)
    x = torch.randn(2, 5, 8)
    assert block(x).shape == (2, 5, 16)
    same = ResnetBlockFC(8)
    # Zero-initialised residual weights: a fresh block only adds its output bias to x.
    assert torch.allclose(same(x) - x, same.fc_1.bias.expand_as(x), atol=1e-6)
    cbn = CBatchNorm1d(c_dim=4, f_dim=6)
    feats = torch.randn(3, 6, 10)
    assert cbn(feats, torch.randn(3, 4)).shape == (3, 6, 10)
    assert cbn(feats, torch.randn(3, 4, 10)).shape == (3, 6, 10)  # per-point condition
    with pytest.raises(ValueError):
        cbn(feats, torch.randn(2, 4))
    cblock = CResnetBlockConv1d(c_dim=4, size_in=6, size_out=5)
    assert cblock(feats, torch.randn(3, 4)).shape == (3, 5, 10)


def test_default_config_is_the_papers() -> None:
    cfg = ONetConfig()
    m, d, e = cfg.model, cfg.data, cfg.extraction
    assert (m.c_dim, m.encoder_hidden, m.decoder_hidden, m.n_blocks) == (512, 512, 256, 5)
    assert d.n_points == 2048
    # Inputs as in ConvONet's comparison (3,000 noisy points), not the ONet paper's 300.
    assert (d.n_inputs, d.input_noise) == (3000, 0.005)
    assert (e.threshold, e.resolution0, e.upsampling_steps) == (0.2, 32, 2)
    assert e.box_size == pytest.approx(1.1)
    model = ONet(cfg)
    assert model.encoder.fc_pos.out_features == 1024 and len(model.encoder.blocks) == 5
    assert len(model.decoder.blocks) == 5


def test_shapes() -> None:
    model = ONet(ONetConfig(**SMALL))
    inputs, p = torch.randn(3, 50, 3), torch.randn(3, 70, 3)
    c = model.encode(inputs)
    assert c.shape == (3, 32)
    assert model.decode(p, c).shape == (3, 70)
    assert model(p, inputs).shape == (3, 70)


def test_encoder_is_permutation_invariant() -> None:
    model = ONet(ONetConfig(**SMALL))
    _randomise(model)
    inputs = torch.randn(2, 40, 3)
    perm = torch.randperm(40)
    assert torch.allclose(model.encode(inputs), model.encode(inputs[:, perm]), atol=1e-5)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = ONet(ONetConfig(**SMALL))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = sphere_batch(4, 64, 256, seed=0)
    # The zero-initialised layers block some gradients on the very first step; after a few steps
    # every parameter must take part.
    for _ in range(3):
        opt.zero_grad()
        model.loss(batch)[0].backward()
        opt.step()
    opt.zero_grad()
    model.loss(batch)[0].backward()
    for name, param in model.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


def test_decoder_uses_the_latent() -> None:
    model = ONet(ONetConfig(**SMALL)).eval()
    p = torch.randn(1, 100, 3)
    c1, c2 = torch.randn(1, 32), torch.randn(1, 32)
    # At the authors' initialisation conditional batch norm ignores c (gamma 1, beta 0) ...
    assert torch.allclose(model.decode(p, c1), model.decode(p, c2))
    # ... but once its gamma/beta maps are non-trivial, c changes the occupancy.
    _randomise(model.decoder)
    diff = (model.decode(p, c1) - model.decode(p, c2)).abs().mean()
    assert diff > 1e-2
    # Only through the conditional batch norms: freeze those maps to constants and c is ignored.
    for module in model.decoder.modules():
        if isinstance(module, CBatchNorm1d):
            torch.nn.init.zeros_(module.conv_gamma.weight)
            torch.nn.init.zeros_(module.conv_beta.weight)
    assert torch.allclose(model.decode(p, c1), model.decode(p, c2))


def test_eval_mode_shapes_are_independent() -> None:
    model = ONet(ONetConfig(**SMALL))
    _randomise(model)
    model.eval()
    inputs, p = torch.randn(2, 30, 3), torch.randn(2, 20, 3)
    together = model(p, inputs)
    alone = model(p[:1], inputs[:1])
    assert torch.allclose(together[:1], alone, rtol=1e-4, atol=1e-4)
    # In train mode batch norm uses the batch's statistics, so the other shape does matter.
    model.train()
    assert not torch.allclose(model(p, inputs)[:1], model(p[:1], inputs[:1]), rtol=1e-2)


def test_loss_is_summed_over_points_and_averaged_over_batch() -> None:
    model = ONet(ONetConfig(**SMALL))
    batch = sphere_batch(2, 32, 64, seed=1)
    loss, stats = model.loss(batch)
    logits = model(batch["points"], batch["inputs"])
    per_point = torch.nn.functional.binary_cross_entropy_with_logits(
        logits, batch["occ"], reduction="none"
    )
    assert loss.item() == pytest.approx(per_point.sum(1).mean().item(), rel=1e-5)
    assert stats["loss"] == pytest.approx(loss.item())
    assert 0.0 <= stats["iou"] <= 1.0


def test_overfits_a_sphere() -> None:
    torch.manual_seed(0)
    model = ONet(ONetConfig(**SMALL))
    steps = 200
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    # Decaying the (high, for speed) learning rate lets batch norm's running statistics, used in
    # eval mode, catch up with the weights; without it eval IoU swung 0.77-0.95 over seeds.
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1 - s / steps)
    for step in range(steps):
        opt.zero_grad()
        loss, stats = model.loss(sphere_batch(8, 300, 512, seed=step))
        loss.backward()
        opt.step()
        sched.step()
    model.train()  # predict_occupancy_fn must switch to eval mode itself and restore this
    inputs = sphere_batch(1, 300, 1, seed=10_000)["inputs"]
    occupancy = model.predict_occupancy_fn(inputs.numpy())
    assert model.training
    points = np.random.default_rng(0).uniform(-0.55, 0.55, size=(20_000, 3)).astype(np.float32)
    prob = occupancy(points)
    assert prob.shape == (20_000,) and prob.dtype == np.float32
    iou = volumetric_iou(
        prob >= model.config.extraction.threshold, np.linalg.norm(points, axis=1) < RADIUS
    )
    print(f"overfit sphere IoU {iou:.3f} after {steps} steps (train-batch IoU {stats['iou']:.3f})")
    assert iou > 0.9
    # The extraction path: a closed mesh of about the sphere's volume.
    mesh = extract_mesh(occupancy, "mise", resolution0=16, upsampling_steps=1)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.15)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_predict_occupancy_on_cuda_matches_cpu() -> None:
    model = ONet(ONetConfig(**SMALL))
    _randomise(model)
    inputs = sphere_batch(1, 100, 1, seed=3)["inputs"]
    points = np.random.default_rng(1).uniform(-0.5, 0.5, size=(500, 3)).astype(np.float32)
    on_cpu = model.predict_occupancy_fn(inputs)(points)
    on_gpu = model.to("cuda").predict_occupancy_fn(inputs.cuda())(points)
    assert np.allclose(on_cpu, on_gpu, atol=1e-4)
