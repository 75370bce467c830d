"""What the occupancy-network methods (ONet, ConvONet) share as registered methods.

Data: :class:`core.data.OccupancyDataset` with the config's ``data.n_points`` query points and
``data.n_inputs`` noisy input points. Validation: volumetric IoU of the predicted occupancy
(probability >= ``extraction.threshold``) at ``TrainConfig.val_points`` points of each val shape's
``points.npz``, averaged over shapes (the authors' ``iou`` on ``points_iou``); the best IoU selects
the model. Reconstruction: MISE (or a dense grid) on the occupancy of one shape's noisy input
cloud, in the canonical object frame.

A method config here has ``data`` (n_points, n_inputs, input_noise) and ``extraction``
(threshold, resolution0, upsampling_steps, box_size, eval_batch); its model has
``predict_occupancy_fn(inputs) -> (points -> probabilities)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from core.data import OccupancyDataset, reconstruction_inputs
from core.registry import MethodSpec, Reconstruction, RegistryError, bounded, check_config
from datagen.dataset import Dataset, DatasetError, Instance

EXTRACTIONS = ("mise", "dense")
#: Fewer input points than this is not a shape: reconstruction refuses the cloud.
MIN_INPUT_POINTS = 16


@dataclass
class OccupancyOptions:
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


def check_input_cloud(points: np.ndarray, source: Path | str, box_size: float) -> None:
    """Refuse an input cloud (M, 3) that cannot be a shape in the canonical frame: NaN or inf,
    fewer than :data:`MIN_INPUT_POINTS` points, or no point inside the cube of side ``box_size``
    centred at the origin. Raises :class:`DatasetError` naming ``source``."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise DatasetError(source, f"input points must be (M, 3), got shape {points.shape}")
    if not np.isfinite(points).all():
        raise DatasetError(source, "input points contain NaN or inf")
    if len(points) < MIN_INPUT_POINTS:
        raise DatasetError(
            source, f"{len(points)} input points; at least {MIN_INPUT_POINTS} are needed"
        )
    inside = (np.abs(points) <= box_size / 2).all(axis=1)
    if not inside.any():
        raise DatasetError(
            source,
            f"no input point lies inside the canonical cube of side {box_size:g} (the points "
            f"span {points.min(0).round(3).tolist()} to {points.max(0).round(3).tolist()}): "
            "is the cloud in the instance's canonical frame?",
        )


def load_input_cloud(
    instance: Instance, data: Any, seed: int, box_size: float
) -> tuple[np.ndarray, Any]:
    """``(inputs (n, 3) float32, the instance's PointCloud)``: pointcloud.npz read and checked
    (:func:`check_input_cloud` with the cube of side ``box_size``), then the input cloud a
    method reconstructs from, ``data.n_inputs`` points with ``data.input_noise``
    (:func:`core.data.reconstruction_inputs`; a point-cloud instance's points as given)."""
    cloud = instance.load_pointcloud()  # rejects empty and NaN clouds, naming the file
    check_input_cloud(cloud.points, instance.root / "pointcloud.npz", box_size)
    inputs = reconstruction_inputs(instance, cloud.points, data.n_inputs, data.input_noise, seed)
    return inputs, cloud


class OccupancySpec(MethodSpec):
    """Base of the occupancy methods' registrations; subclasses set config_cls and build_model."""

    options_cls = OccupancyOptions
    val_metric = "iou"
    val_mode = "max"
    train_inputs: ClassVar[tuple[str, ...]] = ("points", "pointcloud")
    reconstruct_inputs: ClassVar[tuple[str, ...]] = ("pointcloud",)
    produces: ClassVar[tuple[str, ...]] = ("mesh",)

    def build_datasets(
        self, dataset: Dataset, config: Any, train: Any
    ) -> dict[str, OccupancyDataset]:
        common = {
            "n_inputs": config.data.n_inputs,
            "input_noise": config.data.input_noise,
            "seed": train.seed,
        }
        train_set = OccupancyDataset(dataset, "train", n_points=config.data.n_points, **common)
        if not dataset.has_split("val"):  # no val list: train without validation
            return {"train": train_set}
        val_ids = dataset.split("val")
        if train.val_instances is not None:
            val_ids = val_ids[: train.val_instances]
        val_set = OccupancyDataset(
            dataset, None, instance_ids=val_ids, n_points=train.val_points, fixed=True, **common
        )
        return {"train": train_set, "val": val_set}

    def validate(
        self, model: Any, dataset: OccupancyDataset, config: Any, device: torch.device
    ) -> dict[str, float]:
        from core.metrics import volumetric_iou

        ious = []
        for i in range(len(dataset)):
            item = dataset[i]
            fn = model.predict_occupancy_fn(item["inputs"][None])
            prob = fn(item["points"])
            ious.append(volumetric_iou(prob >= config.extraction.threshold, item["occ"]))
        return {"iou": float(np.mean(ious))}

    def check_reconstruction(self, config: Any, options: OccupancyOptions) -> None:
        from core.extract import grid_memory_problem, grid_points_per_axis

        ex = config.extraction
        n = grid_points_per_axis(
            options.extraction, ex.resolution0, ex.upsampling_steps, options.resolution
        )
        problem = grid_memory_problem(n)
        if problem:
            raise RegistryError(f"{self.name} {options.extraction} extraction: {problem}")

    def input_cloud(self, instance: Instance, config: Any, options: OccupancyOptions) -> np.ndarray:
        """The input cloud the model reconstructs from (:func:`load_input_cloud`)."""
        return load_input_cloud(
            instance, config.data, options.input_seed, config.extraction.box_size
        )[0]

    def reconstruct(
        self,
        model: Any,
        instance: Instance,
        config: Any,
        options: OccupancyOptions,
        device: torch.device,
    ) -> Reconstruction:
        from core.extract import extract_mesh

        if options.extraction not in EXTRACTIONS:
            raise ValueError(f"extraction must be one of {EXTRACTIONS}, got {options.extraction!r}")
        inputs = self.input_cloud(instance, config, options)
        ex = config.extraction
        model.eval()
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        fn = model.predict_occupancy_fn(inputs[None])
        timings["encode"] = time.perf_counter() - t0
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
        for key in ("seconds_evaluate", "seconds_marching_cubes"):
            if key in mesh.metadata:
                timings[key.removeprefix("seconds_")] = float(mesh.metadata[key])
        return Reconstruction(
            mesh=mesh,
            extras={
                "extraction": options.extraction,
                "n_evaluated": int(mesh.metadata.get("n_evaluated", 0)),
                "seconds": seconds,
                "seconds_by_stage": timings,
                "n_inputs": config.data.n_inputs,
                "input_noise": config.data.input_noise,
                "input_seed": options.input_seed,
            },
        )
