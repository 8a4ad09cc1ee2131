"""The decoded frames on disk (frames/NNNNNN.png, written by the decode stage), read back by the stages after
it: as RGB for colours and photometric alignment, as the float tensor the model sees."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ghost_pipe.stages.context import StageError


def load_rgb(path: str | Path) -> np.ndarray:
    """A decoded frame PNG -> uint8 [H, W, 3] RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise StageError(f"{path}: cannot read decoded frame (deleted or corrupt; re-run decode)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_frame(path: str | Path) -> torch.Tensor:
    """A decoded frame PNG -> the float [3, H, W] tensor the model sees (as `preprocess_image` made it)."""
    return torch.from_numpy(load_rgb(path)).permute(2, 0, 1).float() / 255.0
