"""Registers Convolutional Occupancy Networks (:mod:`core.methods.convonet`) with the trainer and
CLI: ``python -m core train convonet --model.features triplane|plane|grid ...``.

Data, validation (IoU at ``extraction.threshold``) and reconstruction (MISE on one shape's noisy
input cloud) are the occupancy methods' (:mod:`core.methods.occupancy_spec`); the optimiser
defaults are the paper's (Adam, lr 1e-4, batch 32).
"""

from __future__ import annotations

from typing import Any, ClassVar

from core.methods.convonet import ConvONet, ConvONetConfig
from core.methods.occupancy_spec import OccupancySpec
from core.registry import register_method


@register_method("convonet")
class ConvONetSpec(OccupancySpec):
    config_cls = ConvONetConfig
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 1e-4, "batch_size": 32}

    def build_model(self, config: ConvONetConfig) -> ConvONet:
        return ConvONet(config)
