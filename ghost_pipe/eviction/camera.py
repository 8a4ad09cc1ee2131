"""Bounding the camera head's trunk cache: the anchor frame plus the newest N frames.

The official head keeps every refinement iteration of every frame (4 entries per frame per trunk block,
~256 KiB per frame at full size, 2.3 GiB at 9,545 frames); `full` reproduces that and is the default.
"""

from __future__ import annotations

import torch

from ghost_pipe.model.kv_cache import KVCache, LayerKVCache


def bound_camera_cache(camera_cache: KVCache, newest_frames: int, iterations: int) -> None:
    if newest_frames < 1:
        raise ValueError(f"camera cache: keep at least the newest frame (got {newest_frames})")

    def keep_anchor_and_newest(layer: LayerKVCache, incoming: int, frame_index: int) -> torch.Tensor:
        f = layer.frame_index
        return ((f == 0) | (f > frame_index - newest_frames)).nonzero().squeeze(1)

    for layer in camera_cache.layers:
        layer.bind(iterations * (newest_frames + 1), evict=keep_anchor_and_newest)
