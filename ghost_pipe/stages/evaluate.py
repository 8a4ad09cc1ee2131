"""The evaluate stage: Acc / Comp / NC / Chamfer against GT clouds and AbsRel / delta < 1.25 against GT depth.

The metric functions follow EVALUATION.md sections 1, 2 and 5 and live in `ghost_pipe.stages.metrics`
(one module per concept: alignment, reconstruction, depth). The stage that reads a finished run folder and
writes metrics.json is not written yet; it needs the stream stage's outputs.
"""

from __future__ import annotations

from ghost_pipe.stages.metrics import (
    AlignedClouds,
    aggregate_depth_metrics,
    align_long3d,
    align_reconstruction,
    central_crop,
    chamfer_long3d,
    depth_metrics,
    estimate_normals,
    gt_point_maps,
    mean_over_sequences,
    reconstruction_metrics,
)

__all__ = [
    "AlignedClouds", "aggregate_depth_metrics", "align_long3d", "align_reconstruction", "central_crop",
    "chamfer_long3d", "depth_metrics", "estimate_normals", "gt_point_maps", "mean_over_sequences",
    "reconstruction_metrics",
]
