"""Initialisation for training from scratch ("training init v1").

`parity_init` exists to reproduce the official fixtures; a run from scratch wants the usual ViT recipe instead
(DINOv2 / VGGT): truncated-normal linear layers, unit LayerNorms, near-zero learned tokens, PyTorch's default
for convolutions, and small LayerScales so that at the start every residual block is close to the identity.
"""

from __future__ import annotations

import torch
from torch import nn

from ghost_pipe.model import StreamVGGT
from ghost_pipe.model.dinov2 import DinoV2
from ghost_pipe.model.layers.mlp import LayerScale

LINEAR_STD = 0.02
LAYER_SCALE = 0.01      # VGGT's aggregator value, used for the DINO blocks too: deep stacks start near identity
TOKEN_STD = 1e-6        # VGGT's camera and register tokens
# Camera-head prior: identity rotation (w = 1), zero translation, ~57 deg field of view. The head sums one
# delta per iteration, so each iteration's bias is the prior over the iteration count. Without it the ReLU on
# the field of view would start at ~0 and, wherever its input starts negative, never receive a gradient.
POSE_PRIOR = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0)


def init_for_training(model: StreamVGGT, seed: int, layer_scale: float = LAYER_SCALE) -> None:
    """Fill every parameter of `model` deterministically from `seed` (in module order). `layer_scale`: the
    LayerScale start (0.01 as VGGT; 1.0 learns about 3x faster per step on the shallow demo stacks)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.Linear):
                _trunc_normal(module.weight, LINEAR_STD, generator)
                if module.bias is not None:
                    module.bias.zero_()
            elif isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                # reset_parameters draws from the global generator: run it under a fork seeded from ours.
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=generator)))
                    module.reset_parameters()
            elif isinstance(module, (nn.LayerNorm, nn.GroupNorm)) and module.weight is not None:
                module.weight.fill_(1.0)
                module.bias.zero_()
            elif isinstance(module, LayerScale):
                module.gamma.fill_(layer_scale)
        agg = model.aggregator
        dino = agg.patch_embed if isinstance(agg.patch_embed, DinoV2) else None
        tokens = [agg.camera_token, agg.register_token] + ([dino.cls_token, dino.register_tokens] if dino else [])
        for token in tokens:
            token.copy_(TOKEN_STD * torch.randn(token.shape, generator=generator))
        if dino is not None:
            _trunc_normal(dino.pos_embed, LINEAR_STD, generator)
            dino.mask_token.zero_()
        head = model.camera_head
        head.empty_pose_tokens.zero_()
        prior = torch.tensor(POSE_PRIOR) / head.iterations
        head.pose_branch.fc2.bias.copy_(prior.to(head.pose_branch.fc2.bias))


def _trunc_normal(tensor: torch.Tensor, std: float, generator: torch.Generator) -> None:
    # Drawn on the CPU and copied, so the numbers do not depend on the device the model lives on.
    value = torch.empty(tensor.shape)
    nn.init.trunc_normal_(value, std=std, a=-2 * std, b=2 * std, generator=generator)
    tensor.copy_(value)
