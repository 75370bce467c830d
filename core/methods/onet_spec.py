"""Registers Occupancy Networks (:mod:`core.methods.onet`) with the shared trainer and CLI.

Data: :class:`core.data.OccupancyDataset` with the config's ``n_points`` query points and
``n_inputs`` noisy input points. Validation: volumetric IoU of the predicted occupancy
(probability >= ``threshold``) at ``TrainConfig.val_points`` points of each val shape's
``points.npz``, averaged over shapes (the authors' ``iou`` on ``points_iou``); the best IoU selects
the model. Reconstruction: MISE (or a dense grid) on the occupancy of one shape's noisy input
cloud, in the canonical object frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from core.data import OccupancyDataset, noisy_subsample
from core.methods.onet import ONet, ONetConfig
from core.registry import (
    MethodSpec,
    Reconstruction,
    RegistryError,
    bounded,
    check_config,
    register_method,
)
from datagen.dataset import Dataset, Instance

EXTRACTIONS = ("mise", "dense")


@dataclass
class ONetOptions:
    """Reconstruction options (``--option KEY=VALUE``).

    extraction: "mise" (the authors' multiresolution extraction) or "dense" (every point of the
        fine grid; same effective resolution, for comparison).
    resolution: dense grid points per axis (None: resolution0 * 2^upsampling_steps + 1).
    input_seed: seed of the input-point subsample and its noise.
    """

    extraction: str = "mise"
    resolution: int | None = bounded(None, ge=2)
    input_seed: int = bounded(0, ge=0)

    def __post_init__(self) -> None:
        check_config(self)
        if self.extraction not in EXTRACTIONS:
            raise RegistryError(f"extraction must be 'mise' or 'dense', got {self.extraction!r}")


@register_method("onet")
class ONetSpec(MethodSpec):
    config_cls = ONetConfig
    options_cls = ONetOptions
    val_metric = "iou"
    val_mode = "max"
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 1e-4, "batch_size": 64}
    train_inputs = ("points", "pointcloud")
    reconstruct_inputs = ("pointcloud",)
    produces = ("mesh",)

    def build_model(self, config: ONetConfig) -> ONet:
        return ONet(config)

    def build_datasets(
        self, dataset: Dataset, config: ONetConfig, train: Any
    ) -> dict[str, OccupancyDataset]:
        common = {
            "n_inputs": config.data.n_inputs,
            "input_noise": config.data.input_noise,
            "seed": train.seed,
        }
        train_set = OccupancyDataset(dataset, "train", n_points=config.data.n_points, **common)
        if not dataset.has_split(
            "val"
        ):  # no val list: train without validation (train.lst is required)
            return {"train": train_set}
        val_ids = dataset.split("val")
        if train.val_instances is not None:
            val_ids = val_ids[: train.val_instances]
        val_set = OccupancyDataset(
            dataset, None, instance_ids=val_ids, n_points=train.val_points, fixed=True, **common
        )
        return {"train": train_set, "val": val_set}

    def validate(
        self, model: ONet, dataset: OccupancyDataset, config: ONetConfig, device: torch.device
    ) -> dict[str, float]:
        from core.metrics import volumetric_iou

        ious = []
        for i in range(len(dataset)):
            item = dataset[i]
            fn = model.predict_occupancy_fn(item["inputs"][None])
            prob = fn(item["points"])
            ious.append(volumetric_iou(prob >= config.extraction.threshold, item["occ"]))
        return {"iou": float(np.mean(ious))}

    def check_reconstruction(self, config: ONetConfig, options: ONetOptions) -> None:
        from core.extract import grid_memory_problem, grid_points_per_axis

        ex = config.extraction
        n = grid_points_per_axis(
            options.extraction, ex.resolution0, ex.upsampling_steps, options.resolution
        )
        problem = grid_memory_problem(n)
        if problem:
            raise RegistryError(f"onet {options.extraction} extraction: {problem}")

    def reconstruct(
        self,
        model: ONet,
        instance: Instance,
        config: ONetConfig,
        options: ONetOptions,
        device: torch.device,
    ) -> Reconstruction:
        from core.extract import extract_mesh

        if options.extraction not in EXTRACTIONS:
            raise ValueError(f"extraction must be one of {EXTRACTIONS}, got {options.extraction!r}")
        cloud = instance.load_pointcloud()  # rejects empty and NaN clouds, naming the file
        rng = np.random.default_rng(options.input_seed)
        inputs = noisy_subsample(cloud.points, config.data.n_inputs, config.data.input_noise, rng)
        ex = config.extraction
        model.eval()
        t0 = time.perf_counter()
        fn = model.predict_occupancy_fn(inputs[None])
        mesh = extract_mesh(
            fn,
            method=options.extraction,  # type: ignore[arg-type]
            resolution0=ex.resolution0,
            upsampling_steps=ex.upsampling_steps,
            threshold=ex.threshold,
            box_size=ex.box_size,
            batch=ex.eval_batch,
            resolution=options.resolution,
        )
        seconds = time.perf_counter() - t0
        return Reconstruction(
            mesh=mesh,
            extras={
                "extraction": options.extraction,
                "n_evaluated": int(mesh.metadata.get("n_evaluated", 0)),
                "seconds": seconds,
                "n_inputs": config.data.n_inputs,
                "input_noise": config.data.input_noise,
                "input_seed": options.input_seed,
            },
        )
