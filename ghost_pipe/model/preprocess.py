"""Image preprocessing identical to the official `load_and_preprocess_images` (MODEL.md s.9).

PIL bicubic (antialiased when shrinking, on uint8, so the result is quantised), "crop" or "pad" mode, sizes
rounded to multiples of 14. Works on files and on decoded video frames (uint8 RGB arrays).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from PIL import Image

TARGET = 518
PATCH = 14


def target_size(width: int, height: int, mode: str = "crop", target: int = TARGET) -> tuple[int, int]:
    """(new_w, new_h) before cropping/padding. Python round: ties to even, as the reference."""
    if mode == "crop":
        return target, round(height * (target / width) / PATCH) * PATCH
    if mode == "pad":
        if width >= height:
            return target, round(height * (target / width) / PATCH) * PATCH
        return round(width * (target / height) / PATCH) * PATCH, target
    raise ValueError(f"unknown preprocessing mode {mode!r} (use 'crop' or 'pad')")


def _to_pil(image: Image.Image | np.ndarray) -> Image.Image:
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
            raise ValueError(f"expected a uint8 HxWx3 (RGB) or HxWx4 array, got {image.dtype} {image.shape}")
        image = Image.fromarray(image)
    if image.mode == "RGBA":
        # Alpha-composite onto opaque white, as the reference.
        background = Image.new("RGBA", image.size, (255, 255, 255, 255))
        image = Image.alpha_composite(background, image)
    return image.convert("RGB")


def preprocess_image(image: Image.Image | np.ndarray, mode: str = "crop", target: int = TARGET) -> torch.Tensor:
    """One image (PIL or uint8 RGB array) -> float [3, H, W] in [0, 1]."""
    img = _to_pil(image)
    new_w, new_h = target_size(*img.size, mode=mode, target=target)
    img = img.resize((new_w, new_h), Image.Resampling.BICUBIC)
    t = torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1).float() / 255.0
    if mode == "crop" and new_h > target:
        top = (new_h - target) // 2
        t = t[:, top: top + target]
    if mode == "pad":
        t = _pad_to(t, target, target)
    return t


def _pad_to(t: torch.Tensor, height: int, width: int) -> torch.Tensor:
    dh, dw = height - t.shape[1], width - t.shape[2]
    if dh <= 0 and dw <= 0:
        return t
    top, left = dh // 2, dw // 2
    return torch.nn.functional.pad(t, (left, dw - left, top, dh - top), value=1.0)


def load_and_preprocess_images(paths: Iterable[str | Path], mode: str = "crop", target: int = TARGET) -> torch.Tensor:
    """Files -> [N, 3, H, W]; differing shapes are padded with white to the largest, centred (as the reference)."""
    images = []
    for p in paths:
        try:
            with Image.open(p) as im:
                images.append(preprocess_image(im, mode=mode, target=target))
        except (OSError, ValueError) as exc:
            raise ValueError(f"{p}: cannot read image ({exc})") from exc
    if not images:
        raise ValueError("no images given")
    H = max(t.shape[1] for t in images)
    W = max(t.shape[2] for t in images)
    return torch.stack([_pad_to(t, H, W) for t in images])
