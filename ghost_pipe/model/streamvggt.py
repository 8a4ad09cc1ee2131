"""StreamVGGT: the streaming (frame-causal) VGGT, driven one frame per `step` call."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn

from ghost_pipe.model.aggregator import Aggregator
from ghost_pipe.model.config import ModelConfig
from ghost_pipe.model.conv_encoder import ConvEncoder
from ghost_pipe.model.dinov2 import DinoV2
from ghost_pipe.model.heads.camera_head import CameraHead
from ghost_pipe.model.heads.dpt_head import DPTHead
from ghost_pipe.model.kv_cache import ChunkCarry, ClipKVCache, KVCache, LayerKVCache
from ghost_pipe.model.pose_encoding import pose_encoding_to_extri_intri
from ghost_pipe.model.state import StreamState


@dataclass
class StepOutput:
    """One frame's predictions (network-input resolution; world = the first frame's camera)."""

    depth: torch.Tensor          # [H, W] camera z-depth
    depth_conf: torch.Tensor     # [H, W] >= 1
    points: torch.Tensor         # [H, W, 3] world points (the point head's pts3d_in_other_view)
    points_conf: torch.Tensor    # [H, W] >= 1
    pose_enc: torch.Tensor       # [9] absT_quaR_FoV of the last camera iteration
    extrinsic: torch.Tensor      # [3, 4] camera-from-world
    intrinsic: torch.Tensor      # [3, 3] pixels
    patch_tokens: torch.Tensor   # [N, dim] patch-encoder tokens (eviction signals use them; N = (H/p)(W/p))
    frame_index: int
    patch_size: int = 14         # p: the model's patch size (14 for vggt-1b; the token grid is (H/p, W/p))


class StreamVGGT(nn.Module):
    has_kv_cache = True         # the stages' Predictor interface (stages/predictor.py); the oracle has none

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        encoder = (ConvEncoder(cfg.embed_dim, cfg.patch_size) if cfg.encoder == "conv" else
                   DinoV2(cfg.embed_dim, cfg.dino_depth, cfg.dino_heads, cfg.patch_size, cfg.img_size, cfg.mlp_ratio,
                          num_registers=4))
        self.aggregator = Aggregator(encoder, cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.mlp_ratio, cfg.patch_size,
                                     cfg.num_registers, cfg.rope_freq)
        dim2 = 2 * cfg.embed_dim
        self.camera_head = CameraHead(dim2, cfg.camera_trunk_depth, cfg.camera_heads, cfg.camera_iterations, cfg.mlp_ratio)
        dpt = dict(layers=cfg.head_layers, features=cfg.dpt_features, out_channels=cfg.dpt_out_channels,
                   patch_size=cfg.patch_size)
        self.point_head = DPTHead(dim2, 4, "inv_log", **dpt)
        self.depth_head = DPTHead(dim2, 2, "exp", **dpt)
        # bf16 autocast on the CPU (AMX / AVX512-BF16), as the official inference on CUDA: the trunk in bf16
        # (load_streamvggt also holds its weights in bf16), the heads in fp32. None: fp32 (the CPU default).
        self.cpu_autocast: torch.dtype | None = None

    @property
    def device(self) -> torch.device:
        return self.aggregator.camera_token.device

    def new_state(self, policy=None, image_size: tuple[int, int] | None = None) -> StreamState:
        """An empty streaming state, with `policy` (an eviction policy object: `attach(state)`,
        `set_tokens_per_frame(n)`, the hooks the store and `step` call) bound to it; None keeps every position.

        The model is handed a policy, it never builds one (DESIGN.md): `ghost_pipe.eviction.new_state(model,
        policy="ghost", budget=..., ...)` builds it by name from the one registry. image_size (H, W) lets the
        policy check its budget now rather than at the first frame.
        """
        state = self._empty_state()
        if policy is not None:
            state.policy = policy
            policy.attach(state)
            if image_size is not None:
                policy.set_tokens_per_frame(self.cfg.tokens_per_frame(*image_size))
        return state

    def _empty_state(self) -> StreamState:
        cfg = self.cfg
        return StreamState(
            cache=KVCache([LayerKVCache(cfg.num_heads, cfg.head_dim, layer=i) for i in range(cfg.depth)]),
            camera_cache=KVCache([LayerKVCache(cfg.camera_heads, 2 * cfg.embed_dim // cfg.camera_heads, layer=i)
                                  for i in range(cfg.camera_trunk_depth)]),
            device=str(self.device),
        )

    @property
    def compute_dtype(self) -> str:
        """In words, for the outputs' metadata: what the step computes in."""
        if self.device.type == "cuda":
            return "bf16 autocast (heads fp32)" if torch.cuda.is_bf16_supported() else "fp16 autocast (heads fp32)"
        if self.device.type == "cpu" and self.cpu_autocast is not None:
            return "bf16 autocast (heads fp32)"
        return str(self.aggregator.camera_token.dtype).replace("torch.", "")

    def _autocast(self) -> contextlib.AbstractContextManager:
        # As the official inference: bf16 autocast on CUDA where supported (fp16 below sm80); on the CPU bf16
        # autocast when asked for (`cpu_autocast`), fp32 otherwise.
        dev = self.device
        if dev.type == "cuda":
            dt = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            return torch.autocast("cuda", dtype=dt)
        if dev.type == "cpu" and self.cpu_autocast is not None:
            return torch.autocast("cpu", dtype=self.cpu_autocast)
        return contextlib.nullcontext()

    @torch.no_grad()
    def step(self, image: torch.Tensor, state: StreamState) -> StepOutput:
        """Process one frame. image: float [3, H, W] in [0, 1], H and W multiples of the patch size."""
        cfg = self.cfg
        if image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(f"expected an image [3, H, W], got shape {tuple(image.shape)}")
        _, H, W = image.shape
        if H % cfg.patch_size or W % cfg.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {cfg.patch_size}")
        param_dtype = self.camera_head.token_norm.weight.dtype       # the heads' (bf16 keeps them fp32)
        img = image.to(self.device, self.aggregator.camera_token.dtype)[None]
        t = state.frames_seen
        keep = set(cfg.head_layers) | {cfg.depth - 1}
        policy = state.policy
        if policy is not None:
            if policy.tokens_per_frame is None:
                policy.set_tokens_per_frame(cfg.tokens_per_frame(H, W))
            policy.begin_frame(state, t)
        with self._autocast():
            tokens, patch_tokens = self.aggregator.step(
                img, state.cache.layers, frame_index=t, first_frame=(t == 0), keep_layers=keep,
                on_encoded=None if policy is None else (
                    lambda pt: policy.frame_encoded(state, t, pt[0], (H // cfg.patch_size, W // cfg.patch_size))))
            # Heads in full precision, as the official inference (autocast disabled around them).
            autocast = torch.is_autocast_enabled(self.device.type)
            with torch.autocast(self.device.type, enabled=False) if autocast else contextlib.nullcontext():
                tokens = {k: v.to(param_dtype) for k, v in tokens.items()}
                pose_enc = self.camera_head.step(tokens[cfg.depth - 1][:, :1], state.camera_cache.layers, frame_index=t)
                pose_enc = pose_enc.reshape(9)
                depth, depth_conf = self.depth_head(tokens, H, W, cfg.patch_start_idx)
                points, points_conf = self.point_head(tokens, H, W, cfg.patch_start_idx)
        state.frames_seen = t + 1
        extrinsic, intrinsic = pose_encoding_to_extri_intri(pose_enc.float(), H, W)
        out = StepOutput(
            depth=depth[0, ..., 0], depth_conf=depth_conf[0], points=points[0], points_conf=points_conf[0],
            pose_enc=pose_enc, extrinsic=extrinsic, intrinsic=intrinsic, patch_tokens=patch_tokens[0],
            frame_index=t, patch_size=cfg.patch_size,
        )
        if policy is not None:
            policy.end_frame(state, out)
        return out

    def new_chunk_carry(self) -> ChunkCarry:
        """An empty carry for `forward_clip` over a clip given chunk by chunk (truncated gradients)."""
        return ChunkCarry(self.cfg.depth, self.cfg.camera_trunk_depth)

    def forward_clip(self, images: torch.Tensor, context_frames: int = 0,
                     carry: ChunkCarry | None = None) -> dict[str, torch.Tensor]:
        """Differentiable whole-clip pass for training, numerically the streaming path (the camera head runs
        frame by frame with the same per-iteration cache as `step`). images [S, 3, H, W] in [0, 1] ->
        depth [S, H, W], depth_conf [S, H, W], points [S, H, W, 3], points_conf [S, H, W], pose_enc [S, 9].
        context_frames N > 0: the stream under the `recent` policy at (N + 1) frames' tokens a layer (frame 0
        and the newest N frames); 0: the full cache. carry (with N > 0; `new_chunk_carry`): images are the
        next chunk of a longer clip, the chunks' outputs together those of the clip in one pass; call
        `carry.detach()` after each chunk's backward to stop the gradients there."""
        cfg = self.cfg
        S, _, H, W = images.shape
        tokens = self.aggregator.forward_clip(images, keep_layers=set(cfg.head_layers) | {cfg.depth - 1},
                                              context_frames=context_frames,
                                              carry=None if carry is None else carry.windows)
        caches = [ClipKVCache() for _ in range(cfg.camera_trunk_depth)] if carry is None else carry.trunk
        cam = tokens[cfg.depth - 1][:, :1]                                       # [S, 1, 2d]
        pose_enc = torch.cat([self.camera_head.step(cam[t:t + 1], caches, frame_index=t) for t in range(S)])
        depth, depth_conf = self.depth_head(tokens, H, W, cfg.patch_start_idx)
        points, points_conf = self.point_head(tokens, H, W, cfg.patch_start_idx)
        return {"depth": depth[..., 0], "depth_conf": depth_conf, "points": points, "points_conf": points_conf,
                "pose_enc": pose_enc.reshape(S, 9)}
