"""A small convolutional patch encoder: the demo preset's stand-in for the DINOv2 blocks.

Trained from scratch on a CPU, a ViT patch encoder learns depth several times slower per step than a small
convolutional network (issue 12's probes), so the `demo` preset puts this in front of the aggregator instead.
It keeps the aggregator's contract: one token per patch of `patch_size` pixels, row-major, width `dim`,
layer-normed as DINOv2's output, so the frame/global attention, the KV cache and its eviction policies, the
heads and GHOST's saliency signal (computed from these tokens) run unchanged.

    full resolution   two 3x3 conv layers (local edges and texture, the U-Net's first stage)
    patchify          a patch_size x patch_size convolution with stride patch_size -> one vector per patch
    patch grid        residual 3x3 conv blocks (context across neighbouring patches before attention)
"""

from __future__ import annotations

import torch
from torch import nn


def _norm(channels: int) -> nn.GroupNorm:
    # GroupNorm, not BatchNorm: the same computation in training (batches of frames) and streaming (one frame).
    return nn.GroupNorm(min(8, channels), channels)


class _ResidualBlock(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.norm1 = _norm(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.norm2 = _norm(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.norm2(self.conv2(torch.nn.functional.gelu(self.norm1(self.conv1(x)))))
        return torch.nn.functional.gelu(x + y)


class ConvEncoder(nn.Module):
    """images [B, 3, H, W] (ImageNet-normalised) -> patch tokens [B, (H/p)(W/p), dim]."""

    def __init__(self, dim: int, patch_size: int, stem_channels: int = 32, blocks: int = 2) -> None:
        super().__init__()
        self.patch_size = patch_size
        c = stem_channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, c, 3, padding=1), _norm(c), nn.GELU(),
            nn.Conv2d(c, c, 3, padding=1), _norm(c), nn.GELU(),
        )
        self.patchify = nn.Conv2d(c, dim, kernel_size=patch_size, stride=patch_size)
        self.blocks = nn.Sequential(*(_ResidualBlock(dim) for _ in range(blocks)))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.blocks(self.patchify(self.stem(images)))                  # [B, dim, H/p, W/p]
        return self.norm(x.flatten(2).transpose(1, 2))                      # [B, N, dim], row-major patches
