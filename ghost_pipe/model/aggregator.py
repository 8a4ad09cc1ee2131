"""Alternating-attention aggregator, streaming form (MODEL.md s.2): one frame per call."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from ghost_pipe.model.kv_cache import LayerKVCache, WindowCarry
from ghost_pipe.model.layers.block import Block
from ghost_pipe.model.layers.rope import RotaryTables, patch_positions

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


class Aggregator(nn.Module):
    """Sizes as keywords, as the heads take theirs (StreamVGGT.__init__ is the one place a ModelConfig is
    unpacked); `patch_embed` is the patch encoder (DINOv2 or the conv encoder), built by the caller."""

    def __init__(self, patch_embed: nn.Module, embed_dim: int, depth: int, num_heads: int, mlp_ratio: float,
                 patch_size: int, num_registers: int, rope_freq: float) -> None:
        super().__init__()
        d = embed_dim
        self.depth, self.patch_size, self.rope_freq = depth, patch_size, rope_freq
        self.head_dim = embed_dim // num_heads
        self.patch_start_idx = 1 + num_registers           # [camera, registers..., patches]
        # Slot 0 is for the first frame only, slot 1 for every later frame.
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, d))
        self.register_token = nn.Parameter(torch.zeros(1, 2, num_registers, d))
        self.patch_embed = patch_embed
        self.frame_blocks = nn.ModuleList(
            Block(d, num_heads, mlp_ratio, qk_norm=True, init_values=0.01) for _ in range(depth))
        self.global_blocks = nn.ModuleList(
            Block(d, num_heads, mlp_ratio, qk_norm=True, init_values=0.01) for _ in range(depth))
        self.register_buffer("_resnet_mean", torch.zeros(1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.ones(1, 3, 1, 1), persistent=False)
        self.reset_buffers()

    def reset_buffers(self) -> None:
        """Fill the non-persistent normalisation constants (also after building on the meta device)."""
        with torch.no_grad():
            self._resnet_mean.copy_(torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1))
            self._resnet_std.copy_(torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1))

    def step(
        self,
        image: torch.Tensor,
        global_caches: list[LayerKVCache],
        frame_index: int,
        first_frame: bool,
        keep_layers: set[int] | None = None,
        on_encoded: Callable[[torch.Tensor], None] | None = None,
    ) -> tuple[dict[int, torch.Tensor], torch.Tensor]:
        """image [1, 3, H, W] in [0, 1] -> ({layer: tokens [1, P, 2*dim]}, encoder patch tokens [1, N, dim]).

        `keep_layers` limits which layers' outputs are returned (the heads need four); None keeps all.
        `on_encoded(patch_tokens)` runs before the first block (a policy that scores the new frame by its
        encoder tokens before its global layers evict: ghost-reference).
        """
        tokens, patch_tokens, rope, _ = self._embed(image, [0 if first_frame else 1])
        if on_encoded is not None:
            on_encoded(patch_tokens)
        outputs: dict[int, torch.Tensor] = {}
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens, rope=rope)
            frame_out = tokens
            # Global attention: this frame's queries over every retained position of earlier frames and itself.
            tokens = self.global_blocks[i](tokens, rope=rope, kv_cache=global_caches[i], frame_index=frame_index)
            if keep_layers is None or i in keep_layers:
                outputs[i] = torch.cat([frame_out, tokens], dim=-1)             # [1, P, 2d]
        return outputs, patch_tokens

    def _embed(self, images: torch.Tensor, slots: list[int]):
        """images [S, 3, H, W] -> tokens [S, P, d] ([camera, registers, patches]), patch-encoder tokens [S, N, d] (DINOv2 or conv),
        the RoPE tables of one frame, and the per-token positions [P, 2]."""
        _, _, H, W = images.shape
        x = (images - self._resnet_mean) / self._resnet_std
        patch_tokens = self.patch_embed(x)                                     # [S, N, d]
        special = torch.cat([self.camera_token[0, slots], self.register_token[0, slots]], dim=1)  # [S, 1+R, d]
        tokens = torch.cat([special.to(patch_tokens.dtype), patch_tokens], dim=1)
        gh, gw = H // self.patch_size, W // self.patch_size
        pos = patch_positions(gh, gw, self.patch_start_idx, images.device)
        rope = RotaryTables(pos, self.head_dim, self.rope_freq, dtype=torch.float32, max_pos=max(gh, gw) + 1)
        return tokens, patch_tokens, rope, pos

    def forward_clip(self, images: torch.Tensor, keep_layers: set[int] | None = None,
                     context_frames: int = 0, carry: list[WindowCarry] | None = None) -> dict[int, torch.Tensor]:
        """Whole clip at once, differentiable: global attention frame-causal by an explicit mask (VGGT's
        non-cached forward), equal to streaming the frames one by one. images [S, 3, H, W] -> {layer: [S, P, 2d]}.
        context_frames N > 0: each frame's global attention sees frame 0 and the newest N frames only (the
        `recent` policy's bounded cache, as the model is used on long videos; Attention.windowed).
        carry (with N > 0): images are the next chunk of a longer clip; one WindowCarry a layer."""
        S = images.shape[0]
        if carry is not None and not context_frames:
            raise ValueError("a chunked clip needs a bounded context (context_frames > 0)")
        first = carry is None or carry[0].next_frame == 0
        tokens, _, rope, pos = self._embed(images, [0 if first else 1] + [1] * (S - 1))
        P, d = tokens.shape[1], tokens.shape[2]
        rope_clip = RotaryTables(pos.repeat(S, 1), self.head_dim, self.rope_freq, dtype=torch.float32)
        frame_of = torch.arange(S, device=images.device).repeat_interleave(P)
        mask = None if context_frames else frame_of[None, :] <= frame_of[:, None]   # key frame <= query frame
        outputs: dict[int, torch.Tensor] = {}
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens, rope=rope)
            frame_out = tokens
            if context_frames:
                tokens = self.global_blocks[i](tokens, rope=rope, window=context_frames,
                                               carry=None if carry is None else carry[i])
            else:
                tokens = self.global_blocks[i](tokens.reshape(1, S * P, d), rope=rope_clip,
                                               attn_mask=mask).reshape(S, P, d)
            if keep_layers is None or i in keep_layers:
                outputs[i] = torch.cat([frame_out, tokens], dim=-1)
        return outputs
