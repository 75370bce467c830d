"""Registers Occupancy Networks (:mod:`core.methods.onet`) with the shared trainer and CLI.

Data, validation (IoU at ``extraction.threshold``) and reconstruction (MISE on one shape's noisy
input cloud) are the occupancy methods' (:mod:`core.methods.occupancy_spec`).
"""

from __future__ import annotations

from typing import Any, ClassVar

from core.methods.occupancy_spec import OccupancyOptions, OccupancySpec
from core.methods.onet import ONet, ONetConfig
from core.registry import register_method

#: ONet's reconstruction options are the occupancy methods' (name kept for callers).
ONetOptions = OccupancyOptions


@register_method("onet")
class ONetSpec(OccupancySpec):
    config_cls = ONetConfig
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 1e-4, "batch_size": 64}

    def build_model(self, config: ONetConfig) -> ONet:
        return ONet(config)
