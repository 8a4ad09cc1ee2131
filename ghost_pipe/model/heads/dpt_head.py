"""DPT head for dense depth and points (MODEL.md s.4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ghost_pipe.model.device import float64_device


def _uv_embedding(channels: int, h: int, w: int, aspect: float, device: torch.device) -> torch.Tensor:
    """Sinusoidal embedding of a normalised UV grid -> [channels, h, w] fp32 (computed in float64, on the CPU
    for a device without float64, then moved to `device`)."""
    target, device = device, float64_device(device)
    diag = (aspect ** 2 + 1.0) ** 0.5
    span_x, span_y = aspect / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w, dtype=torch.float32, device=device)
    ys = torch.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h, dtype=torch.float32, device=device)
    uu, vv = torch.meshgrid(xs, ys, indexing="xy")                 # [h, w] each

    def sincos(coord: torch.Tensor, dim: int) -> torch.Tensor:
        omega = torch.arange(dim // 2, dtype=torch.float64, device=device) / (dim / 2.0)
        omega = 1.0 / 100.0 ** omega
        ang = coord.reshape(-1).double()[:, None] * omega[None]
        return torch.cat([ang.sin(), ang.cos()], dim=1).float()

    emb = torch.cat([sincos(uu, channels // 2), sincos(vv, channels // 2)], dim=-1)
    return emb.view(h, w, channels).permute(2, 0, 1).to(target)


class _PositionCache:
    """0.1 x the UV embedding per (shape, aspect, device, dtype), computed once per run instead of at every
    step, and stored contiguous: the embedding comes out of `_uv_embedding` channels-last, and adding such a
    view to a contiguous feature map takes the strided path (about 0.1 s a step per head at 294x224, full
    resolution). The values added are the same bits either way, the sum's layout too (x's)."""

    def __init__(self) -> None:
        self._cache: dict[tuple, torch.Tensor] = {}

    def add(self, x: torch.Tensor, aspect: float) -> torch.Tensor:
        # Inference-mode tensors may not enter autograd (training): each mode keeps its own.
        key = (x.shape[1], x.shape[2], x.shape[3], aspect, str(x.device), x.dtype,
               torch.is_inference_mode_enabled())
        emb = self._cache.get(key)
        if emb is None:
            if len(self._cache) > 16:         # a run has a handful of sizes; a long-lived model may see more
                self._cache.clear()
            emb = (0.1 * _uv_embedding(*key[:3], aspect, x.device)[None].to(x.dtype)).contiguous()
            self._cache[key] = emb
        return x + emb


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The reference's in-place ReLU mutates its input, so its skip adds relu(x), not x. Reproduced here
        # without mutation: relu(x) + conv2(relu(conv1(relu(x)))).
        rx = torch.relu(x)
        return self.conv2(torch.relu(self.conv1(rx))) + rx


class FeatureFusionBlock(nn.Module):
    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None, size=None) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (int(x.shape[-2] * 2), int(x.shape[-1] * 2))
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Scratch(nn.Module):
    def __init__(self, in_channels: tuple[int, ...], features: int, output_dim: int) -> None:
        super().__init__()
        for k, c in enumerate(in_channels, start=1):
            setattr(self, f"layer{k}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, output_dim, 1))


class DPTHead(nn.Module):
    """Tokens of four aggregator layers -> dense prediction [B, H, W, output_dim-1] and confidence [B, H, W].

    activation "exp" (depth) or "inv_log" (points: sign(x)(exp|x| - 1)); confidence is 1 + exp(c).
    """

    def __init__(self, dim_in: int, output_dim: int, activation: str, layers: tuple[int, ...],
                 features: int, out_channels: tuple[int, ...], patch_size: int = 14) -> None:
        super().__init__()
        self.layers = tuple(layers)
        self.activation = activation
        self.patch_size = patch_size
        self.norm = nn.LayerNorm(dim_in, eps=1e-5)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, c, 1) for c in out_channels)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4),
            nn.ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2),
            nn.Identity(),
            nn.Conv2d(out_channels[3], out_channels[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = _Scratch(tuple(out_channels), features, output_dim)
        self._pos = _PositionCache()

    def forward(self, layer_tokens: dict[int, torch.Tensor], height: int, width: int,
                patch_start_idx: int) -> tuple[torch.Tensor, torch.Tensor]:
        gh, gw = height // self.patch_size, width // self.patch_size
        aspect = width / height
        feats = []
        for k, layer in enumerate(self.layers):
            x = self.norm(layer_tokens[layer][:, patch_start_idx:])           # [B, N, dim_in]
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[-1], gh, gw)
            x = self._pos.add(self.projects[k](x), aspect)
            feats.append(self.resize_layers[k](x))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{k}_rn")(f) for k, f in enumerate(feats, start=1))
        out = s.refinenet4(l4, size=l3.shape[2:])
        out = s.refinenet3(out, l3, size=l2.shape[2:])
        out = s.refinenet2(out, l2, size=l1.shape[2:])
        out = s.refinenet1(out, l1)
        out = s.output_conv1(out)
        out = F.interpolate(out, size=(gh * self.patch_size, gw * self.patch_size), mode="bilinear", align_corners=True)
        out = s.output_conv2(self._pos.add(out, aspect))
        fmap = out.permute(0, 2, 3, 1)                                          # channels last
        value, conf = fmap[..., :-1], fmap[..., -1]
        if self.activation == "exp":
            value = torch.exp(value)
        elif self.activation == "inv_log":
            value = torch.sign(value) * torch.expm1(torch.abs(value))
        else:
            raise ValueError(f"unknown DPT activation {self.activation!r}")
        return value, 1 + torch.exp(conf)
