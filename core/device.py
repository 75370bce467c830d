"""Device selection: ``auto`` picks CUDA when torch sees a GPU, else the CPU."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")


class DeviceError(ValueError):
    """A device that was asked for and is not available."""


def resolve_device(name: str = "auto") -> torch.device:
    """``"auto" | "cpu" | "cuda" | "cuda:N"`` -> a ``torch.device`` that exists on this machine.

    ``cuda`` without a visible GPU is an error rather than a silent fall-back to the CPU: a run
    asked for a GPU would otherwise take hours longer than its user expects.
    """
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise DeviceError(f"--device {name}: torch {torch.__version__} sees no CUDA device")
        device = torch.device(name)
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise DeviceError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
        return device
    raise DeviceError(f"unknown device {name!r}; expected one of {DEVICES} (or cuda:N)")
