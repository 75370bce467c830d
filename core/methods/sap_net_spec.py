"""Registers learning-based Shape As Points (:mod:`core.methods.sap_net`) as ``sap-learned``:
``python -m core train sap-learned --dataset DS``, then ``reconstruct`` / ``eval`` with the
checkpoint like the occupancy methods.

Data: ConvONet's items (3,000 noisy inputs per shape) plus the shape's ground-truth indicator grid
``chi`` (:class:`core.methods.sap_net.IndicatorCache`, kept under :func:`core.methods.sap_net.
cache_root` by pointcloud.npz's sha256, so the first epoch makes them and later runs read them).
Validation: IoU of chi < 0 at ``val_points`` points of each val shape's points.npz (the same
measure as ONet's and ConvONet's validation). Reconstruction: DPSR of the predicted oriented
points and marching cubes at level 0: a closed mesh by construction (the field is positive at
the grid's border), canonical frame. Optimiser defaults as published: Adam 5e-4, batch 32.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
import torch
import trimesh

from core.data import OccupancyDataset
from core.methods.occupancy_spec import OccupancyOptions, load_input_cloud
from core.methods.sap_net import IndicatorCache, SAPNet, SAPNetConfig, cache_root
from core.registry import MethodSpec, Reconstruction, register_method
from datagen.dataset import Dataset, Instance


class IndicatorDataset(OccupancyDataset):
    """:class:`core.data.OccupancyDataset` items plus ``"chi"`` (r, r, r) float32, the shape's
    ground-truth indicator grid."""

    def __init__(self, *args: Any, resolution: int, cache: IndicatorCache, **kwargs: Any) -> None:
        self.indicators = cache
        self.resolution = resolution
        super().__init__(*args, **kwargs)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        item = super().__getitem__(key)
        index = item["idx"]
        s = self.shape(index)
        inst = self.instances[index]
        item["chi"] = self.indicators.get(inst.path("pointcloud.npz"), s.surface, s.normals)
        return item


@register_method("sap-learned")
class SAPLearnedSpec(MethodSpec):
    config_cls = SAPNetConfig
    options_cls = OccupancyOptions
    val_metric = "iou"
    val_mode = "max"
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 5e-4, "batch_size": 32}
    train_inputs: ClassVar[tuple[str, ...]] = ("points", "pointcloud")
    reconstruct_inputs: ClassVar[tuple[str, ...]] = ("pointcloud",)
    produces: ClassVar[tuple[str, ...]] = ("mesh",)

    def build_model(self, config: SAPNetConfig) -> SAPNet:
        return SAPNet(config)

    def build_datasets(
        self, dataset: Dataset, config: SAPNetConfig, train: Any
    ) -> dict[str, IndicatorDataset]:
        res = config.model.psr_resolution
        cache = IndicatorCache(res, cache_root())
        common = {
            "n_inputs": config.data.n_inputs,
            "input_noise": config.data.input_noise,
            "seed": train.seed,
            "resolution": res,
            "cache": cache,
        }
        # Training items need no query points: one keeps the batch small.
        out = {"train": IndicatorDataset(dataset, "train", n_points=1, **common)}
        if dataset.has_split("val"):
            val_ids = dataset.split("val")
            if train.val_instances is not None:
                val_ids = val_ids[: train.val_instances]
            out["val"] = IndicatorDataset(
                dataset,
                None,
                instance_ids=val_ids,
                n_points=train.val_points,
                fixed=True,
                **common,
            )
        return out

    def validate(
        self, model: SAPNet, dataset: IndicatorDataset, config: SAPNetConfig, device: torch.device
    ) -> dict[str, float]:
        from core.metrics import volumetric_iou
        from core.nn import eval_mode

        ious, mses = [], []
        with eval_mode(model), torch.no_grad():
            for i in range(len(dataset)):
                item = dataset[i]
                inputs = torch.as_tensor(item["inputs"], device=device)[None]
                chi = model(inputs)
                pts = torch.as_tensor(item["points"], device=device)[None]
                inside = model.occupancy_at(chi, pts)[0].cpu().numpy()
                ious.append(volumetric_iou(inside, item["occ"]))
                gt = torch.as_tensor(item["chi"], device=device)
                mses.append(float(((chi[0] - gt) ** 2).mean()))
        return {"iou": float(np.mean(ious)), "psr_mse": float(np.mean(mses))}

    def reconstruct(
        self,
        model: SAPNet,
        instance: Instance,
        config: SAPNetConfig,
        options: OccupancyOptions,
        device: torch.device,
    ) -> Reconstruction:
        from core.dpsr import CANONICAL_SPAN
        from core.nn import eval_mode

        inputs, _ = load_input_cloud(instance, config.data, options.input_seed, CANONICAL_SPAN)
        t0 = time.perf_counter()
        stages: dict[str, float] = {}
        with eval_mode(model):
            verts, faces = model.mesh(torch.as_tensor(inputs, device=device), stages)
        mesh = trimesh.Trimesh(verts, faces, process=True)
        return Reconstruction(
            mesh=mesh,
            extras={
                "seconds": time.perf_counter() - t0,
                "seconds_by_stage": stages,  # encode: network; evaluate: DPSR; marching cubes
                "psr_resolution": config.model.psr_resolution,
                "watertight": bool(mesh.is_watertight),
                "is_volume": bool(mesh.is_volume),
                "input_seed": options.input_seed,
            },
        )
