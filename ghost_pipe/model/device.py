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
