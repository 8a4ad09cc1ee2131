from __future__ import annotations

import torch
from torch import nn

from ghost_pipe.model.kv_cache import LayerKVCache, WindowCarry
from ghost_pipe.model.layers.attention import Attention
from ghost_pipe.model.layers.mlp import LayerScale, Mlp
from ghost_pipe.model.layers.rope import RotaryTables


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale: x += ls1*attn(norm1 x); x += ls2*mlp(norm2 x)."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        init_values: float = 0.01,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, norm_eps=norm_eps)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(
        self,
        x: torch.Tensor,
        rope: RotaryTables | None = None,
        kv_cache: LayerKVCache | None = None,
        frame_index: int = 0,
        attn_mask: torch.Tensor | None = None,
        window: int = 0,
        carry: WindowCarry | None = None,
    ) -> torch.Tensor:
        """window > 0: x is a whole clip [S, P, C], one frame a row, under `Attention.windowed` (a bounded
        cache's context, training); with `carry`, the next chunk of a longer clip."""
        h = self.norm1(x)
        h = (self.attn.windowed(h, rope, window, carry) if window else
             self.attn(h, rope=rope, kv_cache=kv_cache, frame_index=frame_index, attn_mask=attn_mask))
        x = x + self.ls1(h)
        return x + self.ls2(self.mlp(self.norm2(x)))
