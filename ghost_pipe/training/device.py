"""Where training runs and in what precision."""

from __future__ import annotations

import contextlib

import torch

from ghost_pipe.model.device import resolve_device
from ghost_pipe.training.config import TrainConfigError


def training_device(name: str | None) -> torch.device:
    """`name` checked (a clear error where it is unusable), or the one `resolve_device("auto")` picks."""
    if name:
        try:
            device = torch.device(name)
        except RuntimeError as exc:
            raise TrainConfigError(f"--device {name}: {exc}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise TrainConfigError(f"--device {name}: CUDA is not available on this machine")
        return device
    return torch.device(resolve_device("auto"))


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """bf16 on CUDA GPUs that support it; otherwise None (fp32). fp16 would need loss scaling, so it is not used."""
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return None


def autocast(device: torch.device) -> contextlib.AbstractContextManager:
    dtype = autocast_dtype(device)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)
