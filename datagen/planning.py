"""What a render job renders: instance ids, seeds, the sorted plan and its shards (bpy-free).

Every instance of a :class:`~datagen.settings.JobSpec` gets an id ``"<class>/<index:06d>"``
(rooms are class ``"room"``) and a seed derived from the root seed, its class and its index only
(:func:`instance_seed`). The plan is sorted by (class, index); ``--shard i/N`` keeps every N-th
entry of it (:func:`shard`). numpy's ``SeedSequence`` makes the seeds.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from .settings import JobSpec

ROOM_CLASS = "room"
#: Seeds are kept below 2**31 so that every consumer (Blender's int properties, Cycles' seed,
#: numpy) takes them as they are.
SEED_MASK = 0x7FFF_FFFF


@dataclass(frozen=True)
class PlannedInstance:
    """One instance to render: ``id`` is ``"<class>/<index:06d>"``."""

    class_name: str
    index: int
    seed: int

    @property
    def id(self) -> str:
        return instance_id(self.class_name, self.index)


def instance_id(class_name: str, index: int) -> str:
    return f"{class_name}/{index:06d}"


def _class_key(class_name: str) -> int:
    # A stable 32-bit number per class name (Python's hash() is salted per process).
    return int.from_bytes(hashlib.sha256(class_name.encode("utf-8")).digest()[:4], "little")


def instance_seed(root_seed: int, class_name: str, index: int) -> int:
    """The seed of instance ``index`` of ``class_name`` under ``root_seed``.

    ``numpy.random.SeedSequence(root_seed, spawn_key=(class key, index))`` is exactly the child
    that ``SeedSequence(root_seed).spawn`` would give at that position of a tree keyed by class
    and index, so an instance's seed depends only on (root seed, class, index): adding classes,
    instances or rooms to a job, reordering ``--classes`` or sharding never changes the seed (and
    so the content) of an instance that already exists. Distinct instances get statistically
    independent streams. The result is in [0, 2**31).
    """
    if root_seed < 0 or index < 0:
        raise ValueError("seeds and indices must be non-negative")
    ss = np.random.SeedSequence(
        entropy=int(root_seed), spawn_key=(_class_key(class_name), int(index))
    )
    return int(ss.generate_state(1, np.uint32)[0]) & SEED_MASK


def plan(job: JobSpec) -> list[PlannedInstance]:
    """Every instance of ``job``, sorted by (class, index); rooms are class ``"room"``."""
    counts = {c: job.instances for c in job.classes}
    if job.rooms:
        counts[ROOM_CLASS] = job.rooms
    return [
        PlannedInstance(c, i, instance_seed(job.seed, c, i))
        for c in sorted(counts)
        for i in range(counts[c])
    ]


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` (1-based: ``1/2`` and ``2/2`` are the two halves) -> ``(i, N)``."""
    try:
        i_text, n_text = text.split("/")
        i, n = int(i_text), int(n_text)
    except ValueError:
        raise ValueError(f"expected i/N such as 1/4, got {text!r}") from None
    if n < 1 or not 1 <= i <= n:
        raise ValueError(f"expected 1 <= i <= N, got {text!r}")
    return i, n


def shard(instances: list[PlannedInstance], i: int, n: int) -> list[PlannedInstance]:
    """Shard ``i`` of ``n`` (1-based): every n-th instance of the sorted plan, starting at i-1.

    The shards of one plan are disjoint and together hold every instance, with sizes differing by
    at most one. All shards must be given the same job (classes, instances, rooms, seed): the
    partition is of that job's sorted plan.
    """
    if n < 1 or not 1 <= i <= n:
        raise ValueError(f"shard {i}/{n}: expected 1 <= i <= N")
    ordered = sorted(instances, key=lambda p: (p.class_name, p.index))
    return ordered[i - 1 :: n]
