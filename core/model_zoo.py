"""Trained models that ship with the project (``models/<name>/``), usable without training.

Each model folder holds::

    model.pt     a "best" checkpoint (weights only) written by ``python -m core train``
    card.json    the model card: the exact training command, the training data (dataset seed,
                 classes, split sizes, the sha256 of the files training read), iterations, wall
                 time, machine, and the evaluation on held-out instances
    README.md    the same card for people (written from card.json by scripts/ship_model.py)

``python -m core reconstruct|eval --model NAME`` loads ``models/NAME/model.pt``; ``python -m core
models`` lists them. The add-on's Reconstruct panel offers the same names.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

from datagen.dataset import Dataset, DatasetError

#: The folder of shipped models, at the project root beside core/ (the extension zip carries it
#: there too).
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
MODEL_FILE = "model.pt"
CARD_FILE = "card.json"
CARD_KIND = "neural-scenes-model-card"
_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
#: The files of an instance that the occupancy methods train on (what the data hash covers).
TRAINING_FILES = ("points.npz", "pointcloud.npz")
#: What an image method (SRN) trains on: the cameras and the RGB images (shell patterns).
IMAGE_TRAINING_FILES = ("cameras.json", "rgb/*")


def training_files(train_inputs: tuple[str, ...]) -> tuple[str, ...]:
    """The instance files (names or shell patterns) behind a method's ``train_inputs``."""
    names = {"points": ("points.npz",), "pointcloud": ("pointcloud.npz",),
             "views": IMAGE_TRAINING_FILES}  # fmt: skip
    return tuple(f for k in train_inputs for f in names.get(k, ()))


class ModelZooError(ValueError):
    """An unknown model name or a model folder that is incomplete."""


def available_models(root: Path = MODELS_DIR) -> list[str]:
    """Names of the shipped models (folders holding both model.pt and card.json)."""
    if not root.is_dir():
        return []
    return sorted(
        p.name
        for p in root.iterdir()
        if _NAME.match(p.name) and (p / MODEL_FILE).is_file() and (p / CARD_FILE).is_file()
    )


def model_path(name: str, root: Path = MODELS_DIR) -> Path:
    """``models/<name>/model.pt``; an unknown or malformed name is an error listing the names."""
    names = available_models(root)
    if not _NAME.match(name) or name not in names:
        listed = ", ".join(names) if names else "none"
        raise ModelZooError(f"no shipped model {name!r} in {root} (available: {listed})")
    return root / name / MODEL_FILE


def read_card(name: str, root: Path = MODELS_DIR) -> dict[str, Any]:
    """The model card of a shipped model (card.json), checked for its kind."""
    path = model_path(name, root).parent / CARD_FILE
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ModelZooError(f"{path}: unreadable model card ({e})") from None
    if not isinstance(card, dict) or card.get("kind") != CARD_KIND:
        raise ModelZooError(f"{path}: not a model card (kind must be {CARD_KIND!r})")
    return card


def training_data_sha256(
    dataset: Dataset,
    splits: tuple[str, ...] = ("train", "val"),
    files: tuple[str, ...] = TRAINING_FILES,
) -> str:
    """One sha256 over what training read: for every instance of ``splits`` (sorted ids), the
    manifest's sha256 of its ``files`` (names, or shell patterns such as ``rgb/*`` matched
    against the manifest's records, sorted). Independent of timings and of the files training
    did not read (for the occupancy methods: render settings and images), so two renders of the
    same seeds give the same hash."""
    from fnmatch import fnmatchcase

    records = dataset.manifest.get("instances", {})
    lines = []
    for split in splits:
        if not dataset.has_split(split):
            continue
        for iid in sorted(dataset.split(split)):
            have = records.get(iid, {}).get("sha256", {})
            for pattern in files:
                names = sorted(n for n in have if fnmatchcase(n, pattern))
                if not names:
                    raise DatasetError(
                        dataset.root / "manifest.json", f"{iid} has no sha256 for {pattern}"
                    )
                lines += [f"{split} {iid}/{name} {have[name]}\n" for name in names]
    return hashlib.sha256("".join(lines).encode()).hexdigest()
