"""Per-frame retrieval descriptors, recorded by the stream stage for loop closure (stages/refine.py).

A model run: the patch encoder's tokens of the frame (DINO features, which the step computes anyway), each
L2-normalised, averaged over the frame, then a fixed seeded random projection to DESCRIPTOR_DIM floats and
L2-normalised again. A random projection keeps cosine similarities (Johnson-Lindenstrauss) and needs no
training, so no second network and no second pass over the video (SwiftVGGT pools VGGT's tokens likewise).
The oracle has no tokens: its descriptor is the image's own, a hue-saturation histogram (16 x 8 bins = 128,
square-rooted: cosine similarity is then the Hellinger affinity). It sees what a model sees, the pixels,
and nothing of the ground truth. On the synthetic room (tests/test_refine*.py) it ranked true revisits above
the 99th percentile of unrelated views more often than colour thumbnails (4 x 4 to 16 x 16) did.
"""

from __future__ import annotations

import numpy as np
import torch

DESCRIPTOR_DIM = 128
PROJECTION_SEED = 20_241_227
HS_BINS = (16, 8)           # hue, saturation bins of the oracle's histogram: 128 = DESCRIPTOR_DIM
_projections: dict[int, np.ndarray] = {}


def _projection(width: int) -> np.ndarray:
    if width not in _projections:
        rng = np.random.default_rng(PROJECTION_SEED + width)
        projection = rng.standard_normal((width, DESCRIPTOR_DIM)) / np.sqrt(DESCRIPTOR_DIM)
        _projections[width] = projection.astype(np.float32)
    return _projections[width]


def _unit(v: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    return (v / norm if norm > 0 and np.isfinite(norm) else np.zeros_like(v)).astype(np.float32)


def token_descriptor(patch_tokens: torch.Tensor) -> np.ndarray:
    """[DESCRIPTOR_DIM] float32 of a frame's patch tokens [N, C]."""
    tokens = patch_tokens.detach().float().cpu().numpy()
    norms = np.linalg.norm(tokens, axis=1, keepdims=True)
    pooled = (tokens / np.maximum(norms, 1e-12)).mean(axis=0)
    return _unit(pooled @ _projection(tokens.shape[1]))


def image_descriptor(image: torch.Tensor) -> np.ndarray:
    """[DESCRIPTOR_DIM] float32 of an image [3, H, W] in [0, 1]: its square-rooted hue-saturation histogram."""
    import cv2
    rgb = np.clip(np.rint(image.detach().float().cpu().numpy().transpose(1, 2, 0) * 255), 0, 255).astype(np.uint8)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1], None, list(HS_BINS), [0, 180, 0, 256]).reshape(-1).astype(np.float64)
    return _unit(np.sqrt(hist))

