"""DINOv2 ViT with registers, as VGGT builds it (MODEL.md s.1): the patch encoder of the aggregator."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ghost_pipe.model.layers.block import Block


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)    # [B, N, dim], row-major patches


class DinoV2(nn.Module):
    """Returns the final-normed patch tokens [B, N, dim]; DINO's cls and register outputs are discarded."""

    def __init__(self, dim: int, depth: int, num_heads: int, patch_size: int, img_size: int,
                 mlp_ratio: float = 4.0, num_registers: int = 4) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.num_registers = num_registers
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_registers, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)   # unused at inference
        self.patch_embed = PatchEmbed(patch_size, dim)
        self.blocks = nn.ModuleList(
            Block(dim, num_heads, mlp_ratio, qk_norm=False, norm_eps=1e-6, init_values=1.0) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, n_patches: int, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        n_table = self.pos_embed.shape[1] - 1
        if n_patches == n_table and w == h:
            return self.pos_embed
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        m = int(math.sqrt(n_table))
        dim = pos.shape[-1]
        # VGGT uses the size form with antialias and no offset (unlike stock DINOv2).
        patch_pos = F.interpolate(
            patch_pos.reshape(1, m, m, dim).permute(0, 3, 1, 2),
            size=(h // self.patch_size, w // self.patch_size), mode="bicubic", antialias=True,
        )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat([cls_pos, patch_pos], dim=1).to(dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        B, _, H, W = images.shape
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(B, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_encoding(x.shape[1] - 1, H, W, x.dtype)
        # Registers go right after cls and get no position embedding: [cls, reg x R, patches].
        x = torch.cat([x[:, :1], self.register_tokens.expand(B, -1, -1), x[:, 1:]], dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)[:, 1 + self.num_registers:]
