"""Video depth metrics on Bonn (EVALUATION.md section 5): AbsRel and delta < 1.25.

Per sequence: predictions are resized to the GT size (bicubic); valid pixels are 0 < d_gt < 70 m; ONE
scale for the whole sequence (all frames pooled) is fitted by an L1 criterion with 10 Weiszfeld
(IRLS) steps from s0 = mean(gt) / mean(pred); no shift, no per-frame alignment, no clipping.
Sequences are combined by a mean weighted by their valid-pixel counts (the bench's mean rows).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

MAX_DEPTH = 70.0  # metres (the evaluator's max_depth)
IRLS_STEPS = 10
IRLS_EPSILON = 1e-8
MIN_SCALE = 1e-3
MIN_PREDICTION = 1e-5  # predictions are clamped to this before the ratio test


def depth_metrics(
    pred_depths: Sequence[np.ndarray] | np.ndarray,
    gt_depths: Sequence[np.ndarray] | np.ndarray,
    *,
    align: str = "scale",
    max_depth: float = MAX_DEPTH,
) -> dict[str, float]:
    """AbsRel and delta < 1.25 of one sequence's predicted depths (T maps) against GT depths (T maps).

    `align="scale"` is the published protocol; `"none"` evaluates metric predictions as they are.
    Returns abs_rel, delta_1_25, the applied scale and valid_pixels (the weight for aggregation).
    """
    if len(pred_depths) != len(gt_depths):
        raise ValueError(f"{len(pred_depths)} predicted depth maps but {len(gt_depths)} GT maps")
    if len(gt_depths) == 0:
        raise ValueError("no depth maps")
    preds, gts = [], []
    for pred, gt in zip(pred_depths, gt_depths):
        pred, gt = np.asarray(pred, dtype=np.float32), np.asarray(gt, dtype=np.float64)
        if pred.shape != gt.shape:
            pred = cv2.resize(pred, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_CUBIC)
        valid = np.isfinite(gt) & (gt > 0) & (gt < max_depth)
        preds.append(pred[valid].astype(np.float64))
        gts.append(gt[valid])
    p, g = np.concatenate(preds), np.concatenate(gts)
    if len(g) == 0:
        # The evaluator reports zeros for a sequence without valid pixels; its weight is then 0.
        return {"abs_rel": 0.0, "delta_1_25": 0.0, "scale": 1.0, "valid_pixels": 0}
    if align == "scale":
        scale = l1_scale(p, g)
    elif align == "none":
        scale = 1.0
    else:
        raise ValueError(f"unknown depth alignment {align!r} (use 'scale' or 'none')")
    p = scale * p
    abs_rel = float(np.mean(np.abs(p - g) / g))
    p = np.maximum(p, MIN_PREDICTION)
    delta = float(np.mean(np.maximum(p / g, g / p) < 1.25))
    return {"abs_rel": abs_rel, "delta_1_25": delta, "scale": float(scale), "valid_pixels": int(len(g))}


def l1_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    """The scale s minimising sum |s p - g|, by 10 Weiszfeld steps from mean(g) / mean(p), s >= 1e-3."""
    scale = np.mean(gt) / np.mean(pred)
    for _ in range(IRLS_STEPS):
        weights = 1.0 / (np.abs(scale * pred - gt) + IRLS_EPSILON)
        scale = np.sum(weights * pred * gt) / np.sum(weights * pred * pred)
    return float(max(scale, MIN_SCALE))
