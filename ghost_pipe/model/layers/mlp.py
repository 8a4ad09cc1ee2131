from __future__ import annotations

import torch
from torch import nn


class Mlp(nn.Module):
    """Linear -> exact (erf) GELU -> Linear, as in DINOv2 and VGGT (MODEL.md s.1, s.2)."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel residual scale; the trained values come from the checkpoint."""

    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_values))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Not in place: under autocast an fp32 gamma promotes a bf16 branch back to fp32 (MODEL.md s.10).
        return x * self.gamma
