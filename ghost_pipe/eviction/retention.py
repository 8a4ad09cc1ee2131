"""A compact record of what each layer's cache retains: per layer, the share of its positions that come
from each source-frame bin. Written by the stream stage after each chunk; the run report draws it."""

from __future__ import annotations

import torch


def retention_record(state, num_bins: int = 64) -> dict[str, list]:
    """Columns for one moment of the run (after `state.frames_seen` frames).

    Bins split frames [0, frames_seen) into at most `num_bins` equal ranges; for a per-head cache the counts
    are over all heads' positions, so shares stay fractions of the layer. Columns: frames_seen, layer,
    bin, frame_start, frame_end (exclusive), retained, share, layer_positions, budget.
    """
    n = max(state.frames_seen, 1)
    bins = min(num_bins, n)
    # Frame f goes to bin floor(f * bins / n): equal ranges whatever the run length.
    edges = [(b * n + bins - 1) // bins for b in range(bins + 1)]
    cols: dict[str, list] = {k: [] for k in ("frames_seen", "layer", "bin", "frame_start", "frame_end", "retained",
                                             "share", "layer_positions", "budget")}
    for layer in state.cache.layers:
        frames = layer.frame_index.reshape(-1).to("cpu")
        counts = torch.bincount(frames * bins // n, minlength=bins)[:bins].tolist()
        total = int(frames.numel())
        for b, count in enumerate(counts):
            cols["frames_seen"].append(state.frames_seen)
            cols["layer"].append(layer.layer)
            cols["bin"].append(b)
            cols["frame_start"].append(edges[b])
            cols["frame_end"].append(edges[b + 1])
            cols["retained"].append(int(count))
            cols["share"].append(count / total if total else 0.0)
            cols["layer_positions"].append(layer.length)
            cols["budget"].append(-1 if layer.budget is None else int(layer.budget))
    return cols
