"""ConvONet for rooms (``python -m core train convonet-scene``): trained on random crops of a
metric voxel lattice, reconstructed by sliding windows over the whole room.

Units: scene metres, room-centred: ``metric = canonical * scale`` (the room's canonical frame
scaled back, without its loc), so the lattice's voxel has the same size in every room.

Training item (:class:`RoomCropDataset`): a random crop of ``model.grid_resolution`` cells per
axis whose cells are the lattice's, anywhere it overlaps the room's box; the input is the room's
noisy subsample of ``data.n_inputs`` surface points (10,000 as published) cut to the crop and
resampled to ``data.n_crop_inputs`` (duplicates change neither the scatter mean nor the local
max), and ``data.n_points`` query points of points.npz inside the crop. A crop without an input
point is redrawn (``data.crop_tries`` times, then the item is skipped: the trainer's log counts
it as ``empty_crops``, the mean per logged step of how many items of a batch were empty).

Reconstruction: the whole room's feature volume by sliding windows
(:func:`core.methods.convonet_scene.sliding_window_features`, which agree with a whole-room pass),
then MISE in the room's canonical cube as for objects.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset as TorchDataset

from core.data import _key, load_shape, noisy_subsample
from core.methods.convonet import (
    ConvONet,
    ConvONetConfig,
    ConvONetExtractionConfig,
    ConvONetModelConfig,
    scatter_mean,
)
from core.methods.convonet_scene import VolumeFrame, decode_volume, sliding_window_features
from core.methods.occupancy_spec import OccupancyOptions, OccupancySpec, load_input_cloud
from core.registry import Reconstruction, bounded, check_config, register_method
from datagen.dataset import Dataset, Instance


def _scene_model() -> ConvONetModelConfig:
    return ConvONetModelConfig(features="grid", grid_resolution=32, unet3d_norm="none")


@dataclass
class SceneDataConfig:
    """Crops and inputs. Lengths in metres unless said otherwise."""

    voxel: float = bounded(0.05, gt=0)  # lattice cell side (m); a crop is grid_resolution cells
    n_inputs: int = bounded(10_000, ge=1)  # noisy surface points per room (as published)
    input_noise: float = bounded(0.005, ge=0)  # std, in the room's canonical units (published)
    n_crop_inputs: int = bounded(2048, ge=1)  # input points per crop after resampling
    n_points: int = bounded(2048, ge=1)  # query points per crop
    crop_tries: int = bounded(8, ge=1)  # redraws of a crop without input points
    window_keep: int = bounded(32, ge=1)  # cells each sliding window contributes per axis

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class ConvONetSceneConfig:
    """ConvONet on a metric lattice: the model (a local grid U-Net), crops, extraction."""

    model: ConvONetModelConfig = field(default_factory=_scene_model)
    data: SceneDataConfig = field(default_factory=SceneDataConfig)
    extraction: ConvONetExtractionConfig = field(default_factory=ConvONetExtractionConfig)

    def __post_init__(self) -> None:
        if self.model.features != "grid" or self.model.unet3d_norm != "none":
            from core.registry import RegistryError

            raise RegistryError(
                "convonet-scene needs model.features=grid and model.unet3d_norm=none "
                f"(got {self.model.features!r}, {self.model.unet3d_norm!r}): sliding windows "
                "agree with a whole-room pass only for a local U-Net"
            )


#: Metres of empty space kept around a room's input points when reconstructing (4 cells at the
#: default 5 cm): enough for the surface at the outermost points to come from the model.
LATTICE_MARGIN = 0.2


class ConvONetScene(ConvONet):
    """A ConvONet whose grid is a crop of the scene lattice: items carry their crop's first
    cell, positions enter the networks as offsets inside their voxel."""

    def __init__(self, config: ConvONetSceneConfig | None = None):
        config = config if config is not None else ConvONetSceneConfig()
        super().__init__(ConvONetConfig(model=config.model, extraction=config.extraction))
        self.config = config  # type: ignore[assignment]

    def crop_logits(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """batch: "inputs" (B, T, 3) and "points" (B, N, 3) in metres, "start" (B, 3) the crop's
        first lattice cell -> logits (B, N)."""
        r = self.config.model.grid_resolution
        voxel = self.config.data.voxel
        start = batch["start"].to(batch["inputs"].dtype)[:, None, :]
        u = batch["inputs"] / voxel - start
        cells = torch.floor(u).long().clamp(0, r - 1)  # the dataset keeps inputs inside the crop
        index = cells[..., 0] + r * (cells[..., 1] + r * cells[..., 2])
        feats, _ = self.encoder.point_features(u - torch.floor(u), {"grid": index}, r**3)
        vol = scatter_mean(feats.transpose(1, 2), index, r**3)
        vol = self.encoder.unets["grid"](vol.reshape(vol.shape[0], vol.shape[1], r, r, r))
        uq = batch["points"] / voxel - start
        vgrid = (2 * uq / r - 1)[:, :, None, None]
        c = F.grid_sample(vol, vgrid, mode="bilinear", padding_mode="border", align_corners=False)
        c = c.reshape(c.shape[0], c.shape[1], -1).transpose(1, 2)
        return self.decoder.mlp(uq - torch.floor(uq), c)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        logits = self.crop_logits(batch)
        occ = batch["occ"].to(logits.dtype)
        per_item = F.binary_cross_entropy_with_logits(logits, occ, reduction="none").sum(-1)
        # Items whose every crop was empty weigh nothing (they hold no supervision).
        weight = (
            1.0 - batch["empty"].to(logits.dtype) if "empty" in batch else torch.ones_like(per_item)
        )
        loss = (per_item * weight).sum() / weight.sum().clamp(min=1.0)
        with torch.no_grad():
            pred = torch.sigmoid(logits) >= self.config.extraction.threshold
            gt = occ >= 0.5
            iou = (pred & gt).sum() / (pred | gt).sum().clamp(min=1)
        stats = {"loss": float(loss.detach()), "iou": float(iou)}
        if "empty" in batch:
            stats["empty_crops"] = float(batch["empty"].sum())
        return loss, stats

    def predict_scene_fn(self, inputs: np.ndarray, scale: float, window_keep: int | None = None):
        """Encode a whole room's inputs (T, 3) in its canonical frame by sliding windows; return
        canonical points (M, 3) numpy -> probabilities (M,) numpy, and the number of windows.

        The lattice covers the inputs' bounding box grown by :data:`LATTICE_MARGIN` metres (in
        the padded canonical cube): space farther than that from every input point is empty
        (probability 0) without being encoded. Each window contributes ``window_keep`` cells
        per axis (None: the model's ``data.window_keep``); the stitched volume does not depend on
        it, only time and memory do."""
        cfg = self.config
        device = next(self.parameters()).device
        metric = torch.as_tensor(np.asarray(inputs, np.float32) * scale, device=device)
        f = 2 ** (cfg.model.unet3d_levels - 1)
        box = cfg.extraction.box_size / 2 * scale
        lo = np.maximum(metric.min(0).values.cpu().numpy() - LATTICE_MARGIN, -box)
        hi = np.minimum(metric.max(0).values.cpu().numpy() + LATTICE_MARGIN, box)
        frame = VolumeFrame.covering(lo, hi, cfg.data.voxel, f)
        keep = window_keep or cfg.data.window_keep
        keep = max(f, keep // f * f)
        was = self.training
        self.eval()
        with torch.no_grad():
            features, n_windows = sliding_window_features(self, metric, frame, keep)
        self.train(was)
        chunk = cfg.extraction.eval_batch
        shape = torch.as_tensor(frame.shape, device=device)

        def occupancy(points: np.ndarray) -> np.ndarray:
            q = torch.as_tensor(np.asarray(points, np.float32) * scale, device=device)
            out = np.zeros(len(q), np.float32)
            u = frame.continuous(q)  # lattice coordinates: inside is [0, shape) on every axis
            where = torch.nonzero(((u >= 0) & (u < shape)).all(-1))[:, 0]
            with torch.no_grad():
                for s in range(0, len(where), chunk):
                    rows = where[s : s + chunk]
                    logits = decode_volume(self, features, frame, q[rows])
                    out[rows.cpu().numpy()] = torch.sigmoid(logits).cpu().numpy()
            return out

        return occupancy, n_windows


class RoomCropDataset(TorchDataset):
    """Random lattice-aligned crops of the rooms of one split (see the module doc). Item::

    "inputs" (n_crop_inputs, 3), "points" (n_points, 3) float32 metres; "occ" (n_points,);
    "start" (3,) int64 the crop's first cell; "empty" 1 when no crop had inputs (the loss
    gives such an item no weight and the log counts it), "idx".
    """

    def __init__(
        self,
        dataset: Dataset,
        split: str | None,
        config: ConvONetSceneConfig,
        *,
        seed: int = 0,
        fixed: bool = False,
        instance_ids: list[str] | None = None,
    ) -> None:
        ids = list(instance_ids) if instance_ids is not None else dataset.split(split or "train")
        self.instances = [dataset.instance(i) for i in ids]
        self.config = config
        self.seed = int(seed)
        self.fixed = fixed
        self.shapes = [load_shape(inst) for inst in self.instances]

    def __len__(self) -> int:
        return len(self.instances)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        epoch, index = _key(key)
        d, m = self.config.data, self.config.model
        s = self.shapes[index]
        rng = np.random.default_rng([self.seed, 0 if self.fixed else epoch, index])
        inputs = noisy_subsample(s.surface, d.n_inputs, d.input_noise, rng) * s.scale
        points = s.points * s.scale
        r = m.grid_resolution
        lo = np.floor(points.min(0) / d.voxel).astype(int)
        hi = np.floor(points.max(0) / d.voxel).astype(int) + 1
        for _ in range(d.crop_tries):
            start = np.array(
                [
                    rng.integers(a - r // 2, max(a - r // 2 + 1, b - r // 2))
                    for a, b in zip(lo, hi, strict=True)
                ]
            )
            cells_in = np.floor(inputs / d.voxel).astype(int) - start
            keep = ((cells_in >= 0) & (cells_in < r)).all(1)
            if keep.any():
                break
        else:
            return self._empty(start, index)
        cells_q = np.floor(points / d.voxel).astype(int) - start
        keep_q = ((cells_q >= 0) & (cells_q < r)).all(1)
        crop_inputs = inputs[keep][rng.integers(0, keep.sum(), d.n_crop_inputs)]
        qi = np.flatnonzero(keep_q)
        sel = qi[rng.integers(0, len(qi), d.n_points)]
        return {
            "inputs": crop_inputs.astype(np.float32),
            "points": points[sel].astype(np.float32),
            "occ": s.occupancies[sel].astype(np.float32),
            "start": start.astype(np.int64),
            "empty": 0,
            "idx": index,
        }

    def _empty(self, start: np.ndarray, index: int) -> dict[str, Any]:
        d = self.config.data
        centre = ((start + self.config.model.grid_resolution / 2) * d.voxel).astype(np.float32)
        return {
            "inputs": np.tile(centre, (d.n_crop_inputs, 1)),
            "points": np.tile(centre, (d.n_points, 1)),
            "occ": np.zeros(d.n_points, np.float32),
            "start": start.astype(np.int64),
            "empty": 1,
            "idx": index,
        }


@dataclass
class SceneOptions(OccupancyOptions):
    """As for objects (extraction, resolution, input_seed), and ``window_keep``: cells per axis
    each sliding window contributes (None: the model's ``data.window_keep``; the result is the
    same, only time and memory change: a window holds ``window_keep`` plus twice the U-Net's
    reach cells per axis, the reach being 32 cells for the default 3-level model)."""

    window_keep: int | None = bounded(None, ge=1)


@register_method("convonet-scene")
class ConvONetSceneSpec(OccupancySpec):
    config_cls = ConvONetSceneConfig
    options_cls = SceneOptions
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 1e-4, "batch_size": 32}

    def build_model(self, config: ConvONetSceneConfig) -> ConvONetScene:
        return ConvONetScene(config)

    def build_datasets(
        self, dataset: Dataset, config: ConvONetSceneConfig, train: Any
    ) -> dict[str, RoomCropDataset]:
        out = {"train": RoomCropDataset(dataset, "train", config, seed=train.seed)}
        if dataset.has_split("val"):
            ids = dataset.split("val")
            if train.val_instances is not None:
                ids = ids[: train.val_instances]
            out["val"] = RoomCropDataset(
                dataset, None, config, seed=train.seed, fixed=True, instance_ids=ids
            )
        return out

    def validate(
        self, model: ConvONetScene, dataset: RoomCropDataset, config: Any, device: torch.device
    ) -> dict[str, float]:
        """IoU on one fixed crop per val room (the crops' query points)."""
        from core.metrics import volumetric_iou

        ious = []
        was = model.training
        model.eval()
        with torch.no_grad():
            for i in range(len(dataset)):
                item = dataset[i]
                if item["empty"]:
                    continue
                batch = {
                    k: torch.as_tensor(np.asarray(item[k]))[None].to(device)
                    for k in ("inputs", "points", "start")
                }
                prob = torch.sigmoid(model.crop_logits(batch))[0].cpu().numpy()
                ious.append(volumetric_iou(prob >= config.extraction.threshold, item["occ"]))
        model.train(was)
        return {"iou": float(np.mean(ious)) if ious else 0.0}

    def reconstruct(
        self,
        model: ConvONetScene,
        instance: Instance,
        config: ConvONetSceneConfig,
        options: SceneOptions,
        device: torch.device,
    ) -> Reconstruction:
        from core.extract import extract_mesh

        inputs, cloud = load_input_cloud(
            instance, config.data, options.input_seed, config.extraction.box_size
        )
        ex = config.extraction
        t0 = time.perf_counter()
        fn, n_windows = model.predict_scene_fn(inputs, float(cloud.scale), options.window_keep)
        t_encode = time.perf_counter() - t0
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
        return Reconstruction(
            mesh=mesh,
            extras={
                "extraction": options.extraction,
                "n_evaluated": int(mesh.metadata.get("n_evaluated", 0)),
                "seconds": time.perf_counter() - t0,
                "seconds_by_stage": {
                    "encode": t_encode,
                    "evaluate": float(mesh.metadata["seconds_evaluate"]),
                    "marching_cubes": float(mesh.metadata["seconds_marching_cubes"]),
                },
                "windows": n_windows,
                "n_inputs": config.data.n_inputs,
                "input_noise": config.data.input_noise,
                "input_seed": options.input_seed,
            },
        )
