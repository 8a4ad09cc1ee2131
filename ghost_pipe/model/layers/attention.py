from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ghost_pipe.model.kv_cache import LayerKVCache, WindowCarry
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
        q, k, v = self._project(x, rope)
        if kv_cache is not None:
            if torch.is_autocast_enabled(x.device.type):
                # The reference caches bf16 under autocast; SDPA would cast to it anyway (MODEL.md s.10).
                dt = torch.get_autocast_dtype(x.device.type)
                k, v = k.to(dt), v.to(dt)
            kv_cache.append(k, v, frame_index)
            k, v = kv_cache.keys, kv_cache.values
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)   # scale 1/sqrt(head_dim)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))

    def _project(self, x: torch.Tensor, rope: RotaryTables | None) -> tuple[torch.Tensor, ...]:
        """x [B, N, C] -> q, k, v, each [B, heads, N, head_dim], q and k normed and rotated."""
        B, N, _ = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = rope.apply(q), rope.apply(k)
        return q, k, v

    def windowed(self, x: torch.Tensor, rope: RotaryTables, window: int,
                 carry: WindowCarry | None = None) -> torch.Tensor:
        """Whole-clip global attention under a bounded cache, differentiable (training): x [S, P, C], one
        frame a row; frame t attends to frame 0 and to the newest `window` frames, itself included, as the
        `recent` policy's cache holds them at a budget of (window + 1) frames' tokens a layer. Frames that
        fit in the window see every earlier frame (one causal block); each later frame gathers its
        window + 1 frames, so memory grows with S * window, not with S^2 as a dense mask would.
        carry: x is the next chunk of a longer clip, whose earlier frames' keys and values the carry holds
        (detached: truncated gradients); it is refilled with this chunk's."""
        S, P, C = x.shape
        q, k, v = self._project(x, rope)            # each [S, heads, P, head_dim]
        if carry is not None:
            return self._windowed_chunk(q, k, v, window, carry)
        early = min(S, window + 1)                  # frames 0 .. window see the whole clip so far
        frame_of = torch.arange(early, device=x.device).repeat_interleave(P)
        causal = frame_of[None, :] <= frame_of[:, None]
        as_one = self._frames_as_one
        head = F.scaled_dot_product_attention(as_one(q[:early]), as_one(k[:early]), as_one(v[:early]),
                                              attn_mask=causal)
        parts = [head.reshape(self.num_heads, early, P, self.head_dim).transpose(0, 1)]
        if S > early:
            t = torch.arange(early, S, device=x.device)[:, None]
            newest = t - window + 1 + torch.arange(window, device=x.device)      # [L, window], all >= 1
            frames = torch.cat([torch.zeros_like(t), newest], 1)                  # frame 0, then the window

            def gathered(m: torch.Tensor) -> torch.Tensor:  # [S, heads, P, D] -> [L, heads, (window+1) P, D]
                return m[frames].transpose(1, 2).reshape(len(t), self.num_heads, -1, self.head_dim)

            parts.append(F.scaled_dot_product_attention(q[early:], gathered(k), gathered(v)))
        out = torch.cat(parts)                      # [S, heads, P, D]
        return self.proj(out.transpose(1, 2).reshape(S, P, C))

    def _frames_as_one(self, m: torch.Tensor) -> torch.Tensor:
        """[F, heads, P, D] -> [1, heads, F * P, D]: several frames' tokens as one sequence."""
        return m.transpose(0, 1).reshape(1, self.num_heads, -1, self.head_dim)

    def _windowed_chunk(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, window: int,
                        carry: WindowCarry) -> torch.Tensor:
        """`windowed` for one chunk of a clip: the chunk's queries over the carried frames and its own, one
        dense masked attention (a chunk is short, so the mask stays small)."""
        S, _, P, _ = q.shape
        frames = carry.next_frame + torch.arange(S, device=q.device)
        if carry.keys is not None:
            k, v = torch.cat([carry.keys.to(k.dtype), k]), torch.cat([carry.values.to(v.dtype), v])
            key_frames = torch.cat([carry.frames, frames])
        else:
            key_frames = frames
        f, t = key_frames[None, :], frames[:, None]
        visible = (f == 0) | ((f <= t) & (f > t - window))                       # [S, F]: the rule above
        mask = visible.repeat_interleave(P, 0).repeat_interleave(P, 1)
        as_one = self._frames_as_one
        out = F.scaled_dot_product_attention(as_one(q), as_one(k), as_one(v), attn_mask=mask)
        carry.keep(k, v, key_frames, window)
        out = out.reshape(self.num_heads, S, P, self.head_dim).permute(1, 2, 0, 3)   # [S, P, heads, D]
        return self.proj(out.reshape(S, P, self.num_heads * self.head_dim))
