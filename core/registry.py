"""The method registry: each reconstruction method is one module that registers a spec.

A method plugs into the shared trainer and CLI by subclassing :class:`MethodSpec` and decorating
it with ``@register_method("name")`` in a module under ``core/methods/``. Nothing else changes:
the registry imports the modules named in :data:`METHOD_MODULES` and then every other module of
the ``core.methods`` package, so a new file (``core/methods/convonet.py``) is found on its own.

A spec says:

- ``config_cls``: the method's dataclass config, nested by concern (``model``, ``data``,
  ``extraction``: dataclass fields holding dataclasses). It is stored inside checkpoints as a
  plain dict and each leaf becomes an option of ``train METHOD`` (``--model.c-dim 128``).
- ``train_defaults``: the method's optimiser settings (optimizer, lr, schedule, batch size); the
  trainer's config (:class:`core.trainer.TrainConfig`) is their one home and takes these where
  the user gave nothing.
- ``train_inputs`` / ``reconstruct_inputs``: what it reads per instance, from :data:`INPUTS`
  ("points", "pointcloud", "views", "mesh"); the CLI checks a dataset against them before any
  work (:func:`core.evaluate.check_inputs`). ``produces``: "mesh", "images" or both.
- ``build_model(config) -> nn.Module`` and ``build_datasets(dataset, config, train)``.
- ``training_step(model, batch) -> (loss, stats)`` (default: ``model.loss(batch)``).
- ``validate(model, dataset, config, device) -> {metric: value}`` and which metric selects the
  best model (``val_metric``, ``val_mode`` "max" for IoU/PSNR, "min" for losses/distances).
- ``reconstruct(model, instance, config, options, device) -> Reconstruction``: a mesh in the
  instance's canonical object frame and/or rendered images of the instance's views.
- ``evaluate(instance, reconstruction, n_samples) -> {metric: value}``: default mesh metrics for
  a mesh (:func:`core.evaluate.mesh_scores`) and PSNR/SSIM for images
  (:func:`core.evaluate.image_scores`), whichever the method produces.

This module imports neither torch nor numpy, so listing methods and building the CLI stay cheap
until a method's own module is imported.
"""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    from pathlib import Path

    import torch
    import trimesh
    from torch import nn

    from datagen.dataset import Dataset, Instance

#: Method modules imported first, in this order (they register themselves when imported). Every
#: other module of ``core.methods`` is imported afterwards too, so listing a module here only
#: fixes the order and makes an import failure of a listed module an error rather than a warning.
METHOD_MODULES: tuple[str, ...] = ("core.methods.onet_spec", "core.methods.convonet_spec")

METHODS_PACKAGE = "core.methods"

VAL_MODES = ("max", "min")

#: What a method may read per instance: points.npz (occupancy samples), pointcloud.npz (surface
#: samples with normals), the posed views (cameras.json and each view's RGB image), mesh.ply.
INPUTS = ("points", "pointcloud", "views", "mesh")
#: What a reconstruction may hold: a mesh (canonical frame), images (the instance's views).
OUTPUTS = ("mesh", "images")
#: The settings ``train_defaults`` may give (every other trainer setting is the user's).
OPTIMISER_SETTINGS = (
    "optimizer",
    "lr",
    "lr_schedule",
    "lr_step",
    "lr_gamma",
    "weight_decay",
    "batch_size",
)


class RegistryError(ValueError):
    """An unknown method, a clashing registration, or a config that does not fit its method."""


@dataclass
class NoOptions:
    """Reconstruction options of a method that has none."""


@dataclass
class Reconstruction:
    """What ``MethodSpec.reconstruct`` returns.

    mesh: ``trimesh.Trimesh`` in the instance's canonical object frame (the frame of points.npz
        and pointcloud.npz; world = canonical * scale + loc), outward normals. May be empty;
        None for a method that produces images only.
    extras: plain JSON-able facts about the run (seconds, points evaluated, extraction method),
        recorded in the bundle's ``bundle.json``.
    views: rendered images, name -> (H, W, 3) float in [0, 1], written to ``views/``. A name that
        is a view index of the instance ("000003") is that view's camera, and image metrics
        compare it with that view's ground truth.
    """

    mesh: trimesh.Trimesh | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    views: dict[str, Any] = field(default_factory=dict)


class MethodSpec:
    """Base class of a method's registration; subclass and decorate with ``register_method``."""

    name: ClassVar[str] = ""
    config_cls: ClassVar[type] = NoOptions
    #: Reconstruction-time options (dataclass), settable with ``--option KEY=VALUE``.
    options_cls: ClassVar[type] = NoOptions
    val_metric: ClassVar[str] = "iou"
    val_mode: ClassVar[str] = "max"
    #: The method's optimiser settings (keys of :data:`OPTIMISER_SETTINGS`), the paper's values.
    train_defaults: ClassVar[dict[str, Any]] = {"optimizer": "adam", "lr": 1e-4, "batch_size": 32}
    train_inputs: ClassVar[tuple[str, ...]] = ()
    reconstruct_inputs: ClassVar[tuple[str, ...]] = ()
    produces: ClassVar[tuple[str, ...]] = ("mesh",)
    #: False for a method that reconstructs without a trained model (SAP's optimisation):
    #: ``reconstruct``/``eval --method NAME`` then run it with no checkpoint, and
    #: ``reconstruct`` receives ``model=None``.
    needs_training: ClassVar[bool] = True

    def build_model(self, config: Any) -> nn.Module:
        raise NotImplementedError

    def build_datasets(
        self, dataset: Dataset, config: Any, train: Any
    ) -> dict[str, torch.utils.data.Dataset]:
        """``{"train": ..., "val": ...}`` ("val" may be missing: no validation then).

        train: the :class:`core.trainer.TrainConfig` (seed, validation sizes). Items of the train
        set must be addressable by ``(epoch, index)`` tuples as well as plain indices (see
        :class:`core.data.StreamBatchSampler`), so that sampling depends only on (seed, epoch,
        index) and resume is exact.
        """
        raise NotImplementedError

    def training_step(
        self, model: nn.Module, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """One batch (already on the model's device) -> (scalar loss, float stats for the log)."""
        return model.loss(batch)  # type: ignore[operator]

    def validate(
        self, model: nn.Module, dataset: torch.utils.data.Dataset, config: Any, device: torch.device
    ) -> dict[str, float]:
        """Validation metrics, including ``val_metric``. Must not touch global RNG state."""
        raise NotImplementedError

    def reconstruct(
        self, model: nn.Module, instance: Instance, config: Any, options: Any, device: torch.device
    ) -> Reconstruction:
        raise NotImplementedError

    def snapshot(
        self,
        model: nn.Module,
        dataset: torch.utils.data.Dataset,
        config: Any,
        device: torch.device,
        out: Path,
        iteration: int,
    ) -> None:
        """After each validation (rank 0): write pictures of the model's progress under ``out``
        (the training folder), e.g. novel-view strips. Must not touch global RNG state. Default:
        nothing."""

    def check_reconstruction(self, config: Any, options: Any) -> None:
        """Raise :class:`RegistryError` for settings that cannot run (a grid that cannot fit in
        memory), before any work starts. Field bounds are checked already (:func:`check_config`)."""

    def evaluate(
        self,
        instance: Instance,
        reconstruction: Reconstruction,
        n_samples: int = 100_000,
    ) -> dict[str, Any]:
        """Metrics of one reconstruction against the instance's ground truth: mesh metrics when
        the method produces a mesh, PSNR/SSIM when it produces images (both for both)."""
        from core.evaluate import image_scores, mesh_scores

        out: dict[str, Any] = {}
        if "mesh" in self.produces:
            if reconstruction.mesh is None:
                raise RegistryError(f"method {self.name!r} produces a mesh but returned none")
            out.update(mesh_scores(reconstruction.mesh, instance, n_samples))
        if "images" in self.produces:
            out.update(image_scores(reconstruction.views, instance))
        return out


_REGISTRY: dict[str, MethodSpec] = {}
_IMPORT_ERRORS: dict[str, str] = {}
_discovered = False


def register_method(name: str) -> Callable[[type[MethodSpec]], type[MethodSpec]]:
    """Class decorator: register a :class:`MethodSpec` subclass under ``name``."""

    def decorate(cls: type[MethodSpec]) -> type[MethodSpec]:
        if not (isinstance(cls, type) and issubclass(cls, MethodSpec)):
            raise RegistryError(
                f"register_method({name!r}) needs a MethodSpec subclass, got {cls!r}"
            )
        if cls.val_mode not in VAL_MODES:
            raise RegistryError(f"method {name!r}: val_mode must be one of {VAL_MODES}")
        for attr in ("config_cls", "options_cls"):
            if not dataclasses.is_dataclass(getattr(cls, attr)):
                raise RegistryError(f"method {name!r}: {attr} must be a dataclass")
        for attr, allowed in (
            ("train_inputs", INPUTS),
            ("reconstruct_inputs", INPUTS),
            ("produces", OUTPUTS),
        ):
            bad = sorted(set(getattr(cls, attr)) - set(allowed))
            if bad:
                raise RegistryError(f"method {name!r}: {attr} {bad} not in {allowed}")
        if not cls.produces:
            raise RegistryError(f"method {name!r}: produces nothing (expected some of {OUTPUTS})")
        bad = sorted(set(cls.train_defaults) - set(OPTIMISER_SETTINGS))
        if bad:
            raise RegistryError(
                f"method {name!r}: train_defaults {bad} are not optimiser settings "
                f"({', '.join(OPTIMISER_SETTINGS)})"
            )
        existing = _REGISTRY.get(name)
        # Re-importing the same module (importlib.reload, pytest) re-registers the same class name.
        if existing is not None and type(existing).__qualname__ != cls.__qualname__:
            raise RegistryError(f"method {name!r} is already registered by {type(existing)!r}")
        cls.name = name
        _REGISTRY[name] = cls()
        return cls

    return decorate


def discover() -> None:
    """Import the method modules once (listed ones first, then the rest of ``core.methods``).

    A listed module that fails to import raises; an unlisted one is recorded and reported when
    its method is asked for, so one broken experimental module does not break the others.
    """
    global _discovered
    if _discovered:
        return
    for module in METHOD_MODULES:
        importlib.import_module(module)
    package = importlib.import_module(METHODS_PACKAGE)
    for info in pkgutil.iter_modules(package.__path__, prefix=f"{METHODS_PACKAGE}."):
        if info.name in METHOD_MODULES:
            continue
        try:
            importlib.import_module(info.name)
        except Exception as e:  # a half-finished method module must not hide the others
            _IMPORT_ERRORS[info.name] = f"{type(e).__name__}: {e}"
    _discovered = True


def available_methods() -> list[str]:
    """Names of the registered methods, sorted."""
    discover()
    return sorted(_REGISTRY)


def import_errors() -> dict[str, str]:
    """Method modules that failed to import: module name -> "ErrorType: message"."""
    discover()
    return dict(_IMPORT_ERRORS)


def get_method(name: str) -> MethodSpec:
    """The registered spec of ``name``; :class:`RegistryError` otherwise, naming the module of
    that name and its error when ``core/methods/<name>.py`` failed to import, else listing the
    known methods (and every module that failed)."""
    discover()
    spec = _REGISTRY.get(name)
    module = f"{METHODS_PACKAGE}.{name.replace('-', '_')}"
    if spec is None and module in _IMPORT_ERRORS:
        raise RegistryError(
            f"method {name!r}: its module {module} failed to import: {_IMPORT_ERRORS[module]}"
        )
    if spec is None:
        msg = f"unknown method {name!r}; available: {', '.join(sorted(_REGISTRY)) or 'none'}"
        if _IMPORT_ERRORS:
            msg += "; modules that failed to import: " + "; ".join(
                f"{m} ({e})" for m, e in sorted(_IMPORT_ERRORS.items())
            )
        raise RegistryError(msg)
    return spec


# ----------------------------------------------------------------------------------------------
# Dataclass configs <-> plain dicts (what checkpoints and bundles store)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A dataclass config as a plain dict of JSON/pickle-safe values."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"expected a dataclass instance, got {type(config).__name__}")
    return dataclasses.asdict(config)


def field_types(cls: type) -> dict[str, Any]:
    """Resolved type hints of a dataclass's init fields (``from __future__ import annotations``
    leaves them as strings)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls) if f.init}


def bounded(
    default: Any,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """A dataclass field with a default and numeric bounds, checked by :func:`check_value` when
    the CLI parses it and by :func:`check_config` for a whole config (None values pass: they mean
    "not set")."""
    return field(default=default, metadata={"bounds": {"ge": ge, "gt": gt, "le": le, "lt": lt}})


_BOUND_TEXT = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}


def check_value(cls: type, name: str, value: Any) -> str | None:
    """None if ``value`` fits field ``name`` of dataclass ``cls``, else what is wrong.

    Every float must be finite (NaN or infinity is never a setting); bounded fields must lie in
    their bounds."""
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if (isinstance(value, float) and value != value) or value in (float("inf"), float("-inf")):
        return f"{value!r} is not a finite number"
    meta = {f.name: f.metadata for f in dataclasses.fields(cls)}.get(name, {})
    for op, limit in meta.get("bounds", {}).items():
        if limit is None:
            continue
        ok = {"ge": value >= limit, "gt": value > limit, "le": value <= limit, "lt": value < limit}[
            op
        ]
        if not ok:
            return f"must be {_BOUND_TEXT[op]} {limit}, got {value!r}"
    return None


def check_config(config: Any, source: str | None = None) -> Any:
    """``config`` if every field is within its bounds, else :class:`RegistryError` naming the
    field (and ``source``, e.g. the checkpoint it came from). For ``__post_init__``."""
    for f in dataclasses.fields(config):
        problem = check_value(type(config), f.name, getattr(config, f.name))
        if problem:
            where = f"{source}: " if source else ""
            raise RegistryError(f"{where}{type(config).__name__}.{f.name} {problem}")
    return config


def _is_config_class(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def config_from_dict(cls: type, values: dict[str, Any], source: str = "config") -> Any:
    """Rebuild a dataclass from a plain dict (nested dataclass fields from nested dicts); unknown
    keys raise :class:`RegistryError` naming ``source`` (a config from a newer or different
    method must not be half-applied). Missing keys take the field defaults, so configs saved
    before a field was added still load."""
    if not isinstance(values, dict):
        raise RegistryError(f"{source}: expected a dict of settings, got {type(values).__name__}")
    known = field_types(cls)
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise RegistryError(f"{source}: unknown settings {unknown} for {cls.__name__}")
    kwargs = {
        k: config_from_dict(known[k], v, f"{source}.{k}") if _is_config_class(known[k]) else v
        for k, v in values.items()
    }
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise RegistryError(f"{source}: {e}") from None


@dataclass(frozen=True)
class ConfigField:
    """One leaf setting of a (possibly nested) config: ``path`` "model.c_dim", the dataclass
    ``owner`` that declares it, its ``name`` there, its type ``tp`` and its default."""

    path: str
    owner: type
    name: str
    tp: Any
    default: Any


def config_fields(cls: type, prefix: str = "") -> dict[str, ConfigField]:
    """Every leaf field of dataclass ``cls``, nested dataclasses flattened to dotted paths
    ("model.c_dim"), in declaration order. The CLI makes one option of each."""
    out: dict[str, ConfigField] = {}
    types = field_types(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = types[f.name]
        if _is_config_class(tp):
            out.update(config_fields(tp, f"{prefix}{f.name}."))
        else:
            default = (
                f.default
                if f.default is not dataclasses.MISSING
                else (
                    f.default_factory() if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
                )
            )
            out[prefix + f.name] = ConfigField(prefix + f.name, cls, f.name, tp, default)
    return out


def replace_paths(config: Any, values: dict[str, Any]) -> Any:
    """A copy of ``config`` with dotted-path settings replaced ({"model.c_dim": 16}); every
    changed dataclass runs its ``__post_init__`` checks again."""
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for path, value in values.items():
        head, dot, rest = path.partition(".")
        if dot:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = value
    for head, sub in nested.items():
        direct[head] = replace_paths(getattr(config, head), sub)
    try:
        return dataclasses.replace(config, **direct) if direct else config
    except TypeError as e:
        raise RegistryError(f"{type(config).__name__}: {e}") from None
