"""The per-frame confidence filter that fuse (its points) and mesh (the depth it integrates) apply alike."""

from __future__ import annotations

from typing import Literal

import numpy as np


def confidence_mask(conf: np.ndarray, mode: Literal["percentile", "absolute"], percentile: float,
                    threshold: float) -> tuple[np.ndarray, float]:
    """Pixels kept, and the threshold used: "percentile" drops the frame's lowest `percentile` % (none at 0),
    "absolute" keeps conf >= `threshold`."""
    if mode == "percentile":
        threshold = float(np.percentile(conf, percentile)) if percentile > 0 else -np.inf
    return conf >= threshold, threshold
