from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ghost_pipe.model.kv_cache import LayerKVCache
from ghost_pipe.model.layers.rope import RotaryTables


class Attention(nn.Module):
    """Multi-head self-attention with optional qk-norm, 2D RoPE and a streaming KV cache.

    One class for DINOv2 (plain), the aggregator (qk-norm + RoPE; global blocks cached) and the camera-head
    trunk (plain, cached). With a cache, the new keys/values are appended first and the queries attend to
    everything retained, without a mask: that is frame-causal attention, one frame per step (MODEL.md s.2).
    """

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, norm_eps: float = 1e-5) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        # One LayerNorm over the head vector, shared by all heads.
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(
        self,
        x: torch.Tensor,
        rope: RotaryTables | None = None,
        kv_cache: LayerKVCache | None = None,
        frame_index: int = 0,
        attn_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """attn_mask (bool, True = may attend) is for whole-clip training; streaming needs none."""
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)                     # each [B, heads, N, head_dim]
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = rope.apply(q), rope.apply(k)
        if kv_cache is not None:
            if torch.is_autocast_enabled(x.device.type):
                # The reference caches bf16 under autocast; SDPA would cast to it anyway (MODEL.md s.10).
                dt = torch.get_autocast_dtype(x.device.type)
                k, v = k.to(dt), v.to(dt)
            kv_cache.append(k, v, frame_index)
            k, v = kv_cache.keys, kv_cache.values
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)   # scale 1/sqrt(head_dim)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))
