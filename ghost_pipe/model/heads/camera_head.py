"""Camera head with its streaming trunk cache (MODEL.md s.6)."""

from __future__ import annotations

import torch
from torch import nn

from ghost_pipe.model.kv_cache import LayerKVCache
from ghost_pipe.model.layers.block import Block
from ghost_pipe.model.layers.mlp import Mlp


class CameraHead(nn.Module):
    """Iterative AdaLN-modulated refinement of the 9-dim pose encoding from the camera token.

    Streaming quirk, kept for exactness: each trunk block's cache gains one entry per *iteration*, so at frame
    t, iteration i a query attends over 4t + i + 1 keys (every iteration of earlier frames, the earlier
    iterations of this frame, itself). This is what the official `inference()` does.
    """

    def __init__(self, dim: int, trunk_depth: int, num_heads: int, iterations: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.iterations = iterations
        self.trunk = nn.Sequential(*[Block(dim, num_heads, mlp_ratio, init_values=0.01) for _ in range(trunk_depth)])
        self.token_norm = nn.LayerNorm(dim, eps=1e-5)
        self.trunk_norm = nn.LayerNorm(dim, eps=1e-5)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, 9))
        self.embed_pose = nn.Linear(9, dim)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.adaln_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim, dim // 2, 9)

    def step(self, camera_token: torch.Tensor, trunk_caches: list[LayerKVCache], frame_index: int) -> torch.Tensor:
        """camera_token [1, 1, dim] (layer -1, token 0) -> pose encoding [1, 1, 9] of the last iteration."""
        pose_tokens = self.token_norm(camera_token)
        pred = None   # accumulated pre-activation encoding
        for _ in range(self.iterations):
            inp = self.embed_pose(self.empty_pose_tokens if pred is None else pred)
            shift, scale, gate = self.poseLN_modulation(inp).chunk(3, dim=-1)
            z = gate * (self.adaln_norm(pose_tokens) * (1 + scale) + shift) + pose_tokens
            for blk, cache in zip(self.trunk, trunk_caches):
                z = blk(z, kv_cache=cache, frame_index=frame_index)
            delta = self.pose_branch(self.trunk_norm(z))
            pred = delta if pred is None else pred + delta
        # Activations: translation and quaternion linear, field of view ReLU.
        return torch.cat([pred[..., :7], torch.relu(pred[..., 7:])], dim=-1)
