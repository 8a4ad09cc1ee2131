"""Model sizes as configuration: the official StreamVGGT size and smaller presets on the same code path."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class ModelConfig:
    """Every size the architecture has. `vggt-1b` is the official StreamVGGT / VGGT-1B model (MODEL.md s.0)."""

    embed_dim: int = 1024            # DINO and aggregator width (the aggregator consumes DINO's tokens as is)
    depth: int = 24                  # frame blocks = global blocks = depth
    num_heads: int = 16              # aggregator heads (head_dim = embed_dim / num_heads; RoPE needs % 4 == 0)
    dino_depth: int = 24
    dino_heads: int = 16
    mlp_ratio: float = 4.0
    patch_size: int = 14
    img_size: int = 518              # the DINO position-embedding grid is (img_size / patch_size)^2
    num_registers: int = 4           # aggregator register tokens (DINO also has 4)
    rope_freq: float = 100.0
    camera_trunk_depth: int = 4
    camera_heads: int = 16
    camera_iterations: int = 4
    dpt_features: int = 256
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    head_layers: tuple[int, int, int, int] = (4, 11, 17, 23)   # aggregator outputs fed to the DPT heads
    # Patch encoder: "dinov2" (the official ViT) or "conv" (conv_encoder.py, for presets trained from scratch
    # on a CPU); either gives the aggregator one layer-normed token per patch.
    encoder: str = "dinov2"

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def patch_start_idx(self) -> int:
        return 1 + self.num_registers    # [camera, registers..., patches]

    def tokens_per_frame(self, height: int, width: int) -> int:
        return self.patch_start_idx + (height // self.patch_size) * (width // self.patch_size)

    def to_dict(self) -> dict:
        return asdict(self)

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads or self.head_dim % 4:
            raise ValueError(f"embed_dim {self.embed_dim} / num_heads {self.num_heads} must give a head_dim divisible by 4 (2D RoPE)")
        if self.encoder not in ("dinov2", "conv"):
            raise ValueError(f"encoder {self.encoder!r} is not 'dinov2' or 'conv'")
        if max(self.head_layers) >= self.depth:
            raise ValueError(f"head_layers {self.head_layers} must be < depth {self.depth}")


PRESETS: dict[str, ModelConfig] = {
    "vggt-1b": ModelConfig(),
    # A few million parameters with the official layout (14-px DINOv2 patches); the built-in demo model is "demo".
    "small": ModelConfig(
        embed_dim=192, depth=8, num_heads=4, dino_depth=4, dino_heads=4,
        camera_trunk_depth=2, camera_heads=4, dpt_features=64, dpt_out_channels=(48, 96, 192, 192),
        head_layers=(1, 3, 5, 7),
    ),
    # The built-in trained model (weights shipped in ghost_pipe/weights/): a narrower, shallower aggregator with
    # 7-pixel patches (18 x 14 tokens at 126 x 98) behind a convolutional patch encoder (issue 12).
    "demo": ModelConfig(
        embed_dim=128, depth=6, num_heads=4, dino_depth=0, dino_heads=4, patch_size=7, encoder="conv",
        camera_trunk_depth=1, camera_heads=4, dpt_features=48, dpt_out_channels=(32, 64, 128, 128),
        head_layers=(1, 2, 4, 5),
    ),
    # For tests: seconds per hundred small frames on a CPU.
    "tiny": ModelConfig(
        embed_dim=64, depth=4, num_heads=4, dino_depth=2, dino_heads=4,
        camera_trunk_depth=2, camera_heads=4, dpt_features=32, dpt_out_channels=(32, 64, 128, 128),
        head_layers=(0, 1, 2, 3),
    ),
}


def get_config(preset: str | ModelConfig) -> ModelConfig:
    if isinstance(preset, ModelConfig):
        return preset
    if preset not in PRESETS:
        raise ValueError(f"unknown model preset {preset!r}; known: {', '.join(PRESETS)}")
    return PRESETS[preset]
