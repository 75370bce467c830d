"""Registers Shape As Points, optimisation-based (:mod:`core.sap_optim`), as a method that needs
no training: ``python -m core reconstruct --method sap --dataset DS --split test --out DIR``
(and ``eval --method sap``) fit each instance's noisy input cloud on its own.

Settings (``-o KEY=VALUE``): the fit's ``grids`` and ``steps`` (comma-separated, one per
stage), source points, mesh samples, sigma, lr, seed; the input's ``n_inputs`` noisy surface
points (3,000, sigma 0.005: the README demo's setting for every method). A point-cloud instance
(``reconstruct --input cloud.ply``, a vertices-only selection in Blender) is fitted as given, up
to ``n_inputs`` of its points and no noise (:func:`core.data.reconstruction_inputs`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from core.methods.occupancy_spec import load_input_cloud
from core.registry import (
    MethodSpec,
    Reconstruction,
    RegistryError,
    bounded,
    check_config,
    register_method,
)
from datagen.dataset import Instance


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise RegistryError(f"fit.{name} must be comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise RegistryError(f"fit.{name} must be positive integers, got {text!r}")
    return values


@dataclass
class SAPFitConfig:
    """The optimisation (see :class:`core.sap_optim.SAPOptimConfig`)."""

    grids: str = "32,64,128"
    steps: str = "150,150,60"
    n_source: int = bounded(5000, ge=16)
    n_mesh_samples: int = bounded(5000, ge=16)
    sigma: float = bounded(2.0, ge=0)
    lr: float = bounded(2e-3, gt=0)
    resample_every: int = bounded(100, ge=1)
    seed: int = bounded(0, ge=0)

    def __post_init__(self) -> None:
        check_config(self)
        grids, steps = _ints(self.grids, "grids"), _ints(self.steps, "steps")
        if len(grids) != len(steps):
            raise RegistryError(
                f"fit.grids {self.grids!r} and fit.steps {self.steps!r} differ in length"
            )
        if max(grids) > 512:
            raise RegistryError(f"fit.grids {self.grids!r}: at most 512 per axis")


@dataclass
class SAPDataConfig:
    n_inputs: int = bounded(3000, ge=16)  # noisy surface points the fit sees
    input_noise: float = bounded(0.005, ge=0)  # canonical units

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class SAPConfig:
    fit: SAPFitConfig = field(default_factory=SAPFitConfig)
    data: SAPDataConfig = field(default_factory=SAPDataConfig)


@dataclass
class SAPOptions:
    """input_seed: the seed of the input subsample and its noise."""

    input_seed: int = bounded(0, ge=0)

    def __post_init__(self) -> None:
        check_config(self)


@register_method("sap")
class SAPSpec(MethodSpec):
    config_cls = SAPConfig
    options_cls = SAPOptions
    needs_training = False
    train_inputs: ClassVar[tuple[str, ...]] = ()
    reconstruct_inputs: ClassVar[tuple[str, ...]] = ("pointcloud",)
    produces: ClassVar[tuple[str, ...]] = ("mesh",)

    def reconstruct(
        self,
        model: Any,
        instance: Instance,
        config: SAPConfig,
        options: SAPOptions,
        device: torch.device,
    ) -> Reconstruction:
        from core.dpsr import CANONICAL_SPAN
        from core.sap_optim import SAPOptimConfig, reconstruct_cloud

        inputs, _ = load_input_cloud(instance, config.data, options.input_seed, CANONICAL_SPAN)
        f = config.fit
        optim = SAPOptimConfig(
            grids=_ints(f.grids, "grids"),
            steps=_ints(f.steps, "steps"),
            n_source=f.n_source,
            n_mesh_samples=f.n_mesh_samples,
            n_target=config.data.n_inputs,
            sigma=f.sigma,
            lr=f.lr,
            resample_every=f.resample_every,
            seed=f.seed,
        )
        import sys

        from tqdm import tqdm

        # A bar per fit on stderr (a fit takes minutes): the add-on reads tqdm's lines too.
        with tqdm(
            total=sum(optim.steps), desc=f"SAP {instance.id}", file=sys.stderr, mininterval=0.5
        ) as bar:

            def step(done: int, total: int, loss: float) -> None:
                bar.update(done - bar.n)
                bar.set_postfix_str(f"chamfer {loss:.4f}", refresh=False)

            result = reconstruct_cloud(inputs, optim, progress=step)
        return Reconstruction(
            mesh=result.mesh,
            extras={
                **result.stats,
                "n_inputs": config.data.n_inputs,
                "input_noise": config.data.input_noise,
                "input_seed": options.input_seed,
            },
        )
