"""Torch datasets over the project's dataset format (``docs/DATASET_FORMAT.md``).

- :class:`OccupancyDataset`: per shape, query points with occupancies from ``points.npz`` and a
  noisy input point cloud from ``pointcloud.npz`` (ONet / ConvONet / SAP training).
- :class:`PosedViewsDataset`: per (instance, view), the image composited on white with its K and
  c2w (SRN-style image methods).
- :class:`StreamBatchSampler`: batches as a pure function of (seed, iteration), so a resumed run
  draws exactly the batches an uninterrupted one would.

Every random choice is drawn from ``np.random.default_rng([seed, epoch, index])``: an item depends
on nothing but those three numbers (not on worker processes, the order items are asked for, or any
global RNG), which is what makes resume after a kill exact.

Frames: points and input clouds are in the canonical object frame (tight bounding box centred at
the origin, longest side 1; world = canonical * scale + loc). Cameras are in the world frame
(metres), OpenCV convention.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import Sampler

from datagen.dataset import (
    POINTS,
    Dataset,
    DatasetError,
    Instance,
    PointCloud,
    Points,
    composite,
)

#: Distinguishes the sampler's permutation stream from the per-item streams that share a seed.
_SAMPLER_STREAM = 0x5A4D


def _key(key: int | tuple[int, int] | Sequence[int]) -> tuple[int, int]:
    """An item key: ``index`` (epoch 0) or ``(epoch, index)``."""
    if isinstance(key, (tuple, list)):
        epoch, index = key
        return int(epoch), int(index)
    return 0, int(key)


def noisy_subsample(
    points: np.ndarray, n: int | None, noise: float, rng: np.random.Generator
) -> np.ndarray:
    """``n`` of the (M, 3) ``points`` (all when n is None; with replacement only when n > M),
    plus Gaussian noise of std ``noise`` (same units as the points). Returns (n, 3) float32."""
    m = len(points)
    if n is not None:
        idx = rng.choice(m, size=n, replace=n > m)
        points = points[idx]
    out = points.astype(np.float32, copy=True)
    if noise > 0:
        out += (noise * rng.standard_normal(out.shape)).astype(np.float32)
    return out


def reconstruction_inputs(
    instance: Instance, points: np.ndarray, n: int, noise: float, seed: int
) -> np.ndarray:
    """The (n, 3) float32 input cloud a method reconstructs ``instance`` from, out of its
    pointcloud.npz ``points``: the benchmark's noisy subsample (std ``noise``), except for a
    point-cloud instance (:meth:`datagen.dataset.Instance.is_point_cloud`, a user's cloud), whose
    points are the input as given: subsampled to ``n`` when larger, never noised or repeated."""
    rng = np.random.default_rng(seed)
    if instance.is_point_cloud():
        return noisy_subsample(points, n if len(points) > n else None, 0.0, rng)
    return noisy_subsample(points, n, noise, rng)


def load_points(instance: Instance) -> Points:
    """The instance's ``points.npz``, refusing one without query points."""
    p = instance.load_points()
    if len(p.points) == 0:
        raise DatasetError(instance.path(POINTS), "holds no query points")
    return p


@dataclass
class ShapeArrays:
    """One instance's arrays, canonical frame: query points (N, 3) float32 with occupancies (N,)
    bool, surface points and normals (M, 3) float32, loc (3,), scale."""

    points: np.ndarray
    occupancies: np.ndarray
    surface: np.ndarray
    normals: np.ndarray
    loc: np.ndarray
    scale: float


def load_shape(instance: Instance) -> ShapeArrays:
    """Read and check ``points.npz`` and ``pointcloud.npz``; :class:`DatasetError` (naming the
    file) when either is missing, malformed, empty or holds NaN/inf."""
    p = load_points(instance)
    pc: PointCloud = instance.load_pointcloud()  # the reader rejects empty and non-finite clouds
    return ShapeArrays(
        points=p.points,
        occupancies=p.occupancies,
        surface=pc.points,
        normals=pc.normals,
        loc=np.asarray(p.loc, dtype=np.float64).reshape(3),
        scale=float(p.scale),
    )


class OccupancyDataset(TorchDataset):
    """Occupancy supervision for the shapes of one split.

    Item (``ds[index]`` or ``ds[(epoch, index)]``)::

        "inputs": (n_inputs, 3) float32  surface points + N(0, input_noise^2), canonical frame
        "points": (n_points, 3) float32  query points drawn from points.npz (uniform in the box)
        "occ":    (n_points,)   float32  their ground-truth occupancies in {0, 1}
        "idx":    int                    the item's index in this dataset

    Args:
        dataset: the dataset on disk. split: "train" | "val" | "test" (or pass instance_ids).
        n_points: query points per item (None: every point of points.npz, e.g. for validation).
        n_inputs: input points per item (None: the whole point cloud).
        input_noise: std of the Gaussian noise on input points, canonical-frame units.
        seed: base of every random draw. fixed: ignore the epoch (validation sees the same
            sample every time).
        cache: keep each instance's arrays in memory after the first read (about 3.6 MB per
            instance at 100k points); reading two .npz files per item otherwise dominates a
            small model's training step.
        check: read every instance now, so a bad file fails before training starts.
    """

    def __init__(
        self,
        dataset: Dataset,
        split: str | None = "train",
        *,
        n_points: int | None = 2048,
        n_inputs: int | None = 3000,
        input_noise: float = 0.005,
        seed: int = 0,
        fixed: bool = False,
        cache: bool = True,
        check: bool = True,
        instance_ids: Sequence[str] | None = None,
    ) -> None:
        self.dataset = dataset
        self.split = split
        ids = list(instance_ids) if instance_ids is not None else dataset.split(split or "train")
        self.instances = [dataset.instance(i) for i in ids]
        self.n_points = n_points
        self.n_inputs = n_inputs
        self.input_noise = float(input_noise)
        self.seed = int(seed)
        self.fixed = fixed
        self.cache = cache
        self._cache: dict[int, ShapeArrays] = {}
        for n, name in ((n_points, "n_points"), (n_inputs, "n_inputs")):
            if n is not None and n <= 0:
                raise ValueError(f"{name} must be positive or None, got {n}")
        if check:
            for i in range(len(self.instances)):
                self.shape(i)

    def __len__(self) -> int:
        return len(self.instances)

    @property
    def instance_ids(self) -> list[str]:
        return [inst.id for inst in self.instances]

    def shape(self, index: int) -> ShapeArrays:
        """The arrays of instance ``index`` (read once when caching)."""
        arrays = self._cache.get(index)
        if arrays is None:
            arrays = load_shape(self.instances[index])
            if self.cache:
                self._cache[index] = arrays
        return arrays

    def rng(self, epoch: int, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, 0 if self.fixed else epoch, index])

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        epoch, index = _key(key)
        if not 0 <= index < len(self):
            raise IndexError(index)
        s = self.shape(index)
        rng = self.rng(epoch, index)
        if self.n_points is None:
            points, occ = s.points, s.occupancies
        else:
            sel = rng.choice(
                len(s.points), size=self.n_points, replace=self.n_points > len(s.points)
            )
            points, occ = s.points[sel], s.occupancies[sel]
        inputs = noisy_subsample(s.surface, self.n_inputs, self.input_noise, rng)
        return {
            "inputs": inputs,
            "points": np.ascontiguousarray(points, dtype=np.float32),
            "occ": occ.astype(np.float32),
            "idx": index,
        }


class PosedViewsDataset(TorchDataset):
    """Posed images of the instances of one split, one item per (instance, view).

    Item::

        "rgb":      (H, W, 3) float32 in [0, 1], sRGB composited over ``background`` (white)
        "K":        (3, 3) float32 intrinsics, pixels (pixel centres at i + 0.5)
        "c2w":      (4, 4) float32 OpenCV camera-to-world, world frame, metres
        "instance": int  index of the instance in this dataset (SRN's latent index)
        "view":     int  index of the view in the instance's cameras.json
        "idx":      int  the item's flat index

    Args:
        views: which view indices of each instance to use (None: all), e.g. the 2 given views of
            a few-shot test instance.
        cache: keep decoded images in memory.
    """

    def __init__(
        self,
        dataset: Dataset,
        split: str | None = "train",
        *,
        background: tuple[float, float, float] = (1.0, 1.0, 1.0),
        views: Sequence[int] | None = None,
        cache: bool = False,
        instance_ids: Sequence[str] | None = None,
    ) -> None:
        self.dataset = dataset
        ids = list(instance_ids) if instance_ids is not None else dataset.split(split or "train")
        self.instances = [dataset.instance(i) for i in ids]
        self.background = background
        self.cache = cache
        self._cache: dict[int, np.ndarray] = {}
        self.items: list[tuple[int, int]] = []
        for i, inst in enumerate(self.instances):
            n_views = len(inst.views())
            chosen = range(n_views) if views is None else views
            for v in chosen:
                if not 0 <= v < n_views:
                    raise DatasetError(
                        inst.path("cameras.json"), f"has no view {v} ({n_views} views)"
                    )
                if inst.views()[v].rgb is None:
                    raise DatasetError(inst.path("cameras.json"), f"views[{v}] has no rgb image")
                self.items.append((i, v))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        _, index = _key(key)
        if not 0 <= index < len(self):
            raise IndexError(index)
        i, v = self.items[index]
        inst = self.instances[i]
        view = inst.views()[v]
        rgb = self._cache.get(index)
        if rgb is None:
            rgba = inst.load_rgba(v)
            if rgba.shape[:2] != (view.height, view.width):
                raise DatasetError(
                    inst.path(view.rgb or ""),
                    f"image is {rgba.shape[1]}x{rgba.shape[0]}, cameras.json says "
                    f"{view.width}x{view.height}",
                )
            rgb = composite(rgba, self.background)
            if self.cache:
                self._cache[index] = rgb
        return {
            "rgb": rgb,
            "K": np.asarray(view.K, dtype=np.float32),
            "c2w": np.asarray(view.c2w, dtype=np.float32),
            "instance": i,
            "view": v,
            "idx": index,
        }


class StreamBatchSampler(Sampler):
    """Batches of ``(epoch, index)`` keys for iterations ``start`` .. ``stop - 1``.

    The data is an endless stream of per-epoch permutations of range(n), each drawn from
    ``default_rng([seed, _SAMPLER_STREAM, epoch])``; iteration ``it`` takes stream positions
    ``it * batch_size`` .. ``(it + 1) * batch_size - 1``. A batch may straddle two epochs (so any
    batch size works, even one larger than the dataset), and which items a batch holds depends on
    (seed, iteration) alone: the sampler's "position" is just the iteration number.
    """

    def __init__(self, n: int, batch_size: int, seed: int, start: int, stop: int) -> None:
        if n <= 0:
            raise ValueError("cannot sample batches from an empty dataset")
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.n, self.batch_size, self.seed = n, batch_size, int(seed)
        self.start, self.stop = int(start), int(stop)
        self._perms: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def _perm(self, epoch: int) -> np.ndarray:
        perm = self._perms.get(epoch)
        if perm is None:
            perm = np.random.default_rng([self.seed, _SAMPLER_STREAM, epoch]).permutation(self.n)
            self._perms = {epoch: perm}  # batches move forward: keep only the current epoch
        return perm

    def batch(self, iteration: int) -> list[tuple[int, int]]:
        out = []
        for pos in range(iteration * self.batch_size, (iteration + 1) * self.batch_size):
            epoch, k = divmod(pos, self.n)
            out.append((epoch, int(self._perm(epoch)[k])))
        return out

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for it in range(self.start, self.stop):
            yield self.batch(it)


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """Move the tensors of a collated batch to ``device`` (other values unchanged)."""
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }
