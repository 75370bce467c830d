"""Registers Scene Representation Networks (:mod:`core.methods.srn`) as ``srn``, a method that
produces images (and a mesh from their depth, :mod:`core.methods.srn_mesh`): ``python -m core train srn --dataset DS`` (class mode: one latent per training
instance) or ``--model.single-scene true`` (one scene, no hypernetwork); ``reconstruct`` renders
an instance's views into the bundle's ``views/`` and ``eval`` scores them with PSNR and SSIM.

Data: each training item is one training instance, one of its training views (every
``data.holdout``-th view is held out) reduced to ``data.resolution`` with its intrinsics
(:func:`core.rays.resample_view`), and ``data.n_rays`` random pixels of it: rays in the
instance's canonical frame (:func:`core.rays.view_rays`) and their colours composited on white,
in [-1, 1] as SRN trains. Validation: PSNR of the held-out views of the training instances at
``data.resolution``. Reconstruction: a training instance is rendered with its own latent;
another one (unseen) is fitted first, few-shot: the networks frozen, a fresh latent fitted to
``shots`` of its views (``fit_steps`` Adam steps), and its other views rendered.

The latents' instance ids are part of the model config (``model.latent_ids``, written by
training), so a checkpoint says which instance each latent is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from core.data import _key
from core.methods.srn import SRN, SRNConfig, SRNDataConfig, SRNLossConfig, SRNModelConfig
from core.rays import resample_view, view_rays
from core.registry import (
    MethodSpec,
    Reconstruction,
    RegistryError,
    bounded,
    check_config,
    register_method,
)
from datagen.dataset import CAMERAS, Dataset, DatasetError, Instance, composite


@dataclass
class SRNModelSettings(SRNModelConfig):
    latent_ids: str = ""  # comma-separated instance ids of the latents (set by training)
    # Their manifest seeds, comma-separated (set by training): ids repeat across datasets
    # (mug/000001 of every dataset), so an instance is a training one only if its seed matches.
    latent_seeds: str = ""


@dataclass
class SRNMethodConfig(SRNConfig):
    model: SRNModelSettings = field(default_factory=SRNModelSettings)
    loss: SRNLossConfig = field(default_factory=SRNLossConfig)
    data: SRNDataConfig = field(default_factory=SRNDataConfig)


@dataclass
class SRNOptions:
    """Reconstruction options: ``shots`` views fit an unseen instance's latent (views 0 .. shots-1
    of it; they are not rendered or scored), in ``fit_steps`` Adam steps at ``fit_lr`` with
    ``fit_rays`` rays per step; ``chunk`` rays per forward pass when rendering. The bundle also
    gets the ray marcher's per-step depth of the first rendered view (``views/marcher_steps.png``)
    and, with ``turntable`` N, N frames circling the object (``views/turntable_000.png`` ...)."""

    shots: int = bounded(2, ge=1)
    turntable: int = bounded(0, ge=0)  # frames of a turntable (views "turntable_000", ...)
    mesh_resolution: int = bounded(128, ge=8, le=256)  # DPSR grid of the mesh from the depth
    fit_steps: int = bounded(300, ge=1)
    fit_lr: float = bounded(1e-3, gt=0)
    fit_rays: int = bounded(2048, ge=1)
    chunk: int = bounded(8192, ge=1)
    seed: int = bounded(0, ge=0)

    def __post_init__(self) -> None:
        check_config(self)


@dataclass
class ViewRays:
    """One view at some resolution: rays (HW, 3) x 2 canonical, colours (HW, 3) in [-1, 1]."""

    origins: np.ndarray
    directions: np.ndarray
    rgb: np.ndarray
    width: int
    height: int


def load_view(instance: Instance, i: int, resolution: int | None) -> ViewRays:
    """View ``i`` of ``instance`` reduced to ``resolution`` pixels across (None: as stored)."""
    v = instance.views()[i]
    image = composite(instance.load_rgba(i))
    if image.shape[:2] != (v.height, v.width):
        raise DatasetError(
            instance.path(v.rgb or CAMERAS),
            f"image is {image.shape[1]} x {image.shape[0]}, cameras.json says {v.width} x {v.height}",
        )
    factor = 1 if resolution is None else v.width // resolution
    if resolution is not None and (v.width % resolution or factor < 1):
        raise DatasetError(
            instance.path(CAMERAS),
            f"views[{i}] is {v.width} px wide: data.resolution {resolution} must divide it",
        )
    image, K = resample_view(image, v.K, factor)
    loc, scale = instance.frame()
    o, d, _ = view_rays(K, v.c2w, image.shape[1], image.shape[0], loc, scale)
    return ViewRays(
        o.astype(np.float32),
        d.astype(np.float32),
        (image.reshape(-1, 3) * 2.0 - 1.0).astype(np.float32),
        image.shape[1],
        image.shape[0],
    )


def instance_seed(instance: Instance) -> str:
    """The instance's seed in its dataset's manifest, as text ("" when the manifest has none)."""
    seed = instance.record.get("seed")
    return "" if seed is None else str(seed)


def split_views(n: int, holdout: int) -> tuple[list[int], list[int]]:
    """(training view indices, held-out ones): every ``holdout``-th view (from view holdout-1)."""
    held = [i for i in range(n) if holdout and i % holdout == holdout - 1]
    return [i for i in range(n) if i not in held], held


class RayDataset(TorchDataset):
    """Items ``{"idx", "origins", "directions", "rgb"}``: ``n_rays`` random rays of one training
    view of training instance ``idx`` (random per (seed, epoch, index)), or every ray of one view
    (``rays=None``: a validation item over ``items`` = [(instance index, view index)])."""

    def __init__(
        self,
        instances: list[Instance],
        config: SRNMethodConfig,
        seed: int,
        items: list[tuple[int, int]] | None = None,
        global_batch: int = 1,
    ) -> None:
        d = config.data
        self.instances, self.seed, self.n_rays = instances, seed, d.n_rays
        self.items = items
        self.data, self.global_batch = d, max(1, global_batch)
        # Training views at every resolution of the curriculum (validation: data.resolution).
        resolutions = {d.resolution} | ({r for _, r in d.stages()} if items is None else set())
        self.views: dict[tuple[int, int, int], ViewRays] = {}
        self.train_views: list[list[int]] = []
        for k, inst in enumerate(instances):
            n = len(inst.views())
            if n == 0:
                raise DatasetError(inst.path(CAMERAS), "has no views; SRN trains on posed images")
            train, _ = split_views(n, d.holdout)
            if not train:
                raise DatasetError(inst.path(CAMERAS), f"{n} views leave none to train on")
            self.train_views.append(train)
            for i in train if items is None else [v for kk, v in items if kk == k]:
                for res in resolutions:
                    self.views[(k, i, res)] = load_view(inst, i, res)

    def __len__(self) -> int:
        return len(self.instances) if self.items is None else len(self.items)

    def resolution_for_epoch(self, epoch: int) -> int:
        """The curriculum's resolution for the items of ``epoch``: that of the iteration the
        epoch starts in (the sampler draws ``global_batch`` items per iteration), so a stage
        switches at the first epoch boundary at or after its iteration, and an item stays a
        function of its (epoch, index) key alone (exact resume)."""
        return self.data.resolution_at(epoch * len(self.instances) // self.global_batch)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        epoch, index = _key(key)
        if self.items is not None:
            k, i = self.items[index]
            v = self.views[(k, i, self.data.resolution)]
            return {"idx": k, "origins": v.origins, "directions": v.directions, "rgb": v.rgb}
        if not 0 <= index < len(self):
            raise IndexError(index)
        rng = np.random.default_rng([self.seed, epoch, index])
        i = self.train_views[index][rng.integers(len(self.train_views[index]))]
        v = self.views[(index, i, self.resolution_for_epoch(epoch))]
        pick = rng.choice(len(v.rgb), size=self.n_rays, replace=self.n_rays > len(v.rgb))
        return {
            "idx": index,
            "origins": v.origins[pick],
            "directions": v.directions[pick],
            "rgb": v.rgb[pick],
        }


@torch.no_grad()
def render_rays(
    model: SRN, z: torch.Tensor | None, origins: np.ndarray, directions: np.ndarray, chunk: int
) -> tuple[np.ndarray, np.ndarray]:
    """Colours (N, 3) in [0, 1] and distances (N,) of N rays, in chunks, without gradients."""
    device = next(model.parameters()).device
    rgb, t = [], []
    for s in range(0, len(origins), chunk):
        o = torch.as_tensor(origins[s : s + chunk], device=device)[None]
        d = torch.as_tensor(directions[s : s + chunk], device=device)[None]
        out = model.render(z, o, d)
        rgb.append(((out["rgb"][0] + 1) / 2).clamp(0, 1).cpu().numpy())
        t.append(out["t"][0].cpu().numpy())
    return np.concatenate(rgb), np.concatenate(t)


def fit_latent(
    model: SRN, views: list[ViewRays], options: SRNOptions, device: torch.device
) -> torch.Tensor:
    """Few-shot: a fresh latent (1, Z) fitted to ``views`` with the networks frozen."""
    from core.nn import eval_mode

    m = model.config.model
    gen = torch.Generator().manual_seed(options.seed)
    z = (0.01 * torch.randn(1, m.latent_dim, generator=gen)).to(device).requires_grad_()
    opt = torch.optim.Adam([z], lr=options.fit_lr)
    o = np.concatenate([v.origins for v in views])
    d = np.concatenate([v.directions for v in views])
    c = np.concatenate([v.rgb for v in views])
    w = model.config.loss
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        with eval_mode(model):
            for _ in range(options.fit_steps):
                pick = torch.randint(len(c), (options.fit_rays,), generator=gen).numpy()
                out = model.render(
                    z,
                    torch.as_tensor(o[pick], device=device)[None],
                    torch.as_tensor(d[pick], device=device)[None],
                )
                target = torch.as_tensor(c[pick], device=device)[None]
                loss = w.rgb_weight * torch.nn.functional.mse_loss(out["rgb"], target)
                loss = loss + w.latent_weight * (z**2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    return z.detach()


@register_method("srn")
class SRNSpec(MethodSpec):
    config_cls = SRNMethodConfig
    options_cls = SRNOptions
    val_metric = "psnr"
    val_mode = "max"
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 5e-5, "batch_size": 4}
    train_inputs: ClassVar[tuple[str, ...]] = ("views",)
    reconstruct_inputs: ClassVar[tuple[str, ...]] = ("views",)
    produces: ClassVar[tuple[str, ...]] = ("images", "mesh")

    def build_model(self, config: SRNMethodConfig) -> SRN:
        return SRN(config)

    def build_datasets(
        self, dataset: Dataset, config: SRNMethodConfig, train: Any
    ) -> dict[str, RayDataset]:
        ids = dataset.split("train")
        m = config.model
        if m.single_scene and len(ids) != 1:
            raise RegistryError(
                f"{dataset.root}: single-scene SRN trains on one instance; the train split has "
                f"{len(ids)} (make a dataset of one, or use class mode)"
            )
        instances = [dataset.instance(i) for i in ids]
        seeds = ",".join(instance_seed(inst) for inst in instances)
        if (m.latent_ids and m.latent_ids.split(",") != ids) or (
            m.latent_seeds and m.latent_seeds != seeds
        ):
            raise RegistryError(
                f"{dataset.root}: the train split is not the instances this model's latents were "
                "made for (model.latent_ids, model.latent_seeds)"
            )
        m.latent_ids, m.latent_seeds = ",".join(ids), seeds
        m.n_latents = 0 if m.single_scene else len(ids)
        from core import distributed

        global_batch = int(train.batch_size or 1) * distributed.context().world_size
        out = {"train": RayDataset(instances, config, train.seed, global_batch=global_batch)}
        held = [
            (k, i)
            for k, inst in enumerate(instances)
            for i in split_views(len(inst.views()), config.data.holdout)[1]
        ]
        if train.val_instances is not None:
            held = [h for h in held if h[0] < train.val_instances]
        if held:
            out["val"] = RayDataset(instances, config, train.seed, items=held)
        return out

    def validate(
        self, model: SRN, dataset: RayDataset, config: SRNMethodConfig, device: torch.device
    ) -> dict[str, float]:
        from core.metrics import psnr
        from core.nn import eval_mode

        scores = []
        with eval_mode(model):
            for j in range(len(dataset)):
                item = dataset[j]
                z = model.latent(torch.tensor([item["idx"]], device=device))
                rgb, _ = render_rays(model, z, item["origins"], item["directions"], 8192)
                scores.append(psnr(rgb, (item["rgb"] + 1) / 2))
        return {"psnr": float(np.mean(scores))}

    def reconstruct(
        self,
        model: SRN,
        instance: Instance,
        config: SRNMethodConfig,
        options: SRNOptions,
        device: torch.device,
    ) -> Reconstruction:
        from core.nn import eval_mode

        ids = config.model.latent_ids.split(",") if config.model.latent_ids else []
        seeds = config.model.latent_seeds.split(",") if config.model.latent_seeds else []
        n = len(instance.views())
        # A training instance: its id and (where the checkpoint records them) its seed match.
        trained_on = instance.id in ids and (
            not seeds or seeds[ids.index(instance.id)] == instance_seed(instance)
        )
        if trained_on:
            z = model.latent(torch.tensor([ids.index(instance.id)], device=device))
            known, held = split_views(n, config.data.holdout)
            # Novel views of a training instance: its held-out views (all, without a holdout).
            shown, mode = (held or list(range(n))), "training instance"
        elif config.model.single_scene:
            raise RegistryError(
                f"{instance.id}: a single-scene SRN renders only its own scene ({ids[0] if ids else '?'})"
            )
        else:
            if n <= options.shots:
                raise DatasetError(
                    instance.path(CAMERAS),
                    f"has {n} views: {options.shots}-shot fitting leaves none to render",
                )
            fit = [load_view(instance, i, config.data.resolution) for i in range(options.shots)]
            z = fit_latent(model, fit, options, device)
            known = list(range(options.shots))
            shown, mode = list(range(options.shots, n)), f"{options.shots}-shot"
        from core.methods.srn_mesh import mesh_from_points, oriented_points

        views: dict[str, np.ndarray] = {}
        clouds: list[tuple[np.ndarray, np.ndarray]] = []
        with eval_mode(model):
            for i in shown:
                v = load_view(instance, i, None)
                rgb, t = render_rays(model, z, v.origins, v.directions, options.chunk)
                views[f"{i:06d}"] = rgb.reshape(v.height, v.width, 3)
                clouds.append(oriented_points(v.origins, v.directions, t, rgb, v.width, v.height))
        # The mesh: every rendered view's depth back-projected, Poisson-surfaced (DPSR).
        pts = np.concatenate([c[0] for c in clouds])
        nrm = np.concatenate([c[1] for c in clouds])
        mesh = mesh_from_points(pts, nrm, options.mesh_resolution)
        from core.methods.srn_render import render_camera, step_strip, turntable_poses

        loc, scale = instance.frame()
        first = instance.views()[shown[0]]
        out = render_camera(
            model, z, first.K, first.c2w, first.width, first.height, loc, scale, steps=True
        )
        near, far = (first.near, first.far) if first.far > first.near else (0.0, 3.0 * scale)
        views["marcher_steps"] = step_strip(out["steps"], near, far).astype(np.float32) / 255.0
        if options.turntable:
            radius = float(np.linalg.norm(first.c2w[:3, 3] - loc))
            elevation = float(np.degrees(np.arcsin((first.c2w[2, 3] - loc[2]) / radius)))
            for k, c2w in enumerate(turntable_poses(loc, radius, elevation, options.turntable)):
                frame = render_camera(model, z, first.K, c2w, first.width, first.height, loc, scale)
                views[f"turntable_{k:03d}"] = frame["rgb"]
        return Reconstruction(
            mesh=mesh,
            views=views,
            extras={
                "srn_mode": mode,
                "views": len(shown),
                "turntable": options.turntable,
                "mesh_points": len(pts),
                "known_views": known,
                "mesh_from": "rendered depth -> oriented points -> DPSR",
            },
        )

    def evaluate(
        self, instance: Instance, reconstruction: Reconstruction, n_samples: int = 100_000
    ) -> dict[str, Any]:
        """PSNR/SSIM of the rendered views and the mesh metrics, and the paper's two baselines on
        the same views: the mean colour of the known views (the few-shot inputs, or a training
        instance's training views) as a constant image, and the known view whose camera centre is
        nearest in direction from the object."""
        from core.metrics import psnr, ssim

        out = super().evaluate(instance, reconstruction, n_samples)
        known = reconstruction.extras.get("known_views") or []
        scored = [int(k) for k in reconstruction.views if k.isdigit()]
        if not known or not scored:
            return out
        views = instance.views()
        loc, _ = instance.frame()
        images = {i: composite(instance.load_rgba(i)) for i in set(known) | set(scored)}
        mean_colour = np.mean([images[i].reshape(-1, 3).mean(0) for i in known], axis=0)

        def direction(i: int) -> np.ndarray:
            d = views[i].c2w[:3, 3] - loc
            return d / np.linalg.norm(d)

        rows = []
        for i in scored:
            gt = images[i]
            nearest = max(known, key=lambda k: float(direction(k) @ direction(i)))
            flat = np.broadcast_to(mean_colour.astype(gt.dtype), gt.shape)
            near_img = images[nearest] if images[nearest].shape == gt.shape else flat
            rows.append((psnr(flat, gt), ssim(flat, gt), psnr(near_img, gt), ssim(near_img, gt)))
        keys = ("psnr_mean_colour", "ssim_mean_colour", "psnr_nearest_view", "ssim_nearest_view")
        out.update({k: float(np.mean([r[j] for r in rows])) for j, k in enumerate(keys)})
        return out

    def snapshot(
        self,
        model: SRN,
        dataset: RayDataset,
        config: SRNMethodConfig,
        device: torch.device,
        out: Path,
        iteration: int,
    ) -> None:
        """``renders/iter_<iteration>.png``: up to four held-out views, ground truth above the
        render (the novel views as training goes)."""
        from core.methods.srn_render import strip, to_uint8, write_png
        from core.nn import eval_mode

        top, bottom = [], []
        with eval_mode(model):
            for j in range(min(4, len(dataset))):
                item = dataset[j]
                k, i = dataset.items[j] if dataset.items else (item["idx"], 0)
                v = dataset.views[(k, i, dataset.data.resolution)]
                z = model.latent(torch.tensor([item["idx"]], device=device))
                rgb, _ = render_rays(model, z, item["origins"], item["directions"], 8192)
                top.append(to_uint8((item["rgb"].reshape(v.height, v.width, 3) + 1) / 2))
                bottom.append(to_uint8(rgb.reshape(v.height, v.width, 3)))
        if top:
            a, b = strip(top), strip(bottom)
            gap = np.full((2, a.shape[1], 3), 255, np.uint8)
            write_png(out / "renders" / f"iter_{iteration:06d}.png", np.concatenate([a, gap, b]))
