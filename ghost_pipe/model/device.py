"""Which device a run uses: defined once, low down, for the stages, the backends, the CLI and training."""

from __future__ import annotations

import torch


def resolve_device(device: str | None) -> str:
    """"auto" (or None/""): cuda, then mps, then cpu; any other name is returned as given."""
    if device and device != "auto":
        return device
    if torch.cuda.is_available():
        return "cuda"
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return "mps"
    return "cpu"


def float64_device(device: torch.device | str) -> torch.device:
    """Where float64 math for tensors on `device` runs: the device itself, or the CPU for MPS, which has no
    float64 (the signals, the DPT coordinate grid and the quaternions are computed in float64)."""
    device = torch.device(device)
    return torch.device("cpu") if device.type == "mps" else device


def as_float64(t: torch.Tensor) -> torch.Tensor:
    """`t` in float64, moved to the CPU first when its device has no float64 (MPS)."""
    return t.to(float64_device(t.device), torch.float64)
