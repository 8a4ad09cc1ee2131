"""Fuse stage: confidence-filtered point maps -> one voxelised, coloured cloud, `fused.ply`.

Built incrementally: points of a few frames at a time are binned into voxels and merged into a running
per-voxel sum (xyz, rgb, confidence, count), so RAM is bounded by the number of occupied voxels, not by the
number of frames. The output point of a voxel is the mean of the points that fell into it. Merging happens
in a fixed order, so two runs over the same stream write byte-identical files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ghost_pipe.io.ply import write_point_cloud
from ghost_pipe.stages.context import StageContext, StageError
from ghost_pipe.stages.decode import FRAMES_TABLE, load_rgb
from ghost_pipe.stages.stream import chunk_indices, open_chunk, read_stream_table

FUSED_PLY = "fused.ply"
_BITS = 21                 # per axis in the packed voxel key: +-2^20 voxels
_OFFSET = 1 << (_BITS - 1)


@dataclass(frozen=True)
class FuseParams:
    # points: the point head's world points (as StreamVGGT's demo); depth: the depth head's map unprojected
    # with the predicted camera (VGGT sec. 4.3 finds depth + camera more accurate than the point map).
    source: str = "points"
    conf_filter: str = "percentile"   # percentile: drop each frame's lowest conf_percentile %; absolute: conf >= conf_threshold
    conf_percentile: float = 20.0     # VGGT maintainers' advice: drop the lowest ~20 % (vggt #74)
    conf_threshold: float = 1.5       # for "absolute" (confidences are 1 + exp(x) >= 1)
    voxel_size: float = 0.0           # model units; 0 = voxel_fraction x the median frame depth
    voxel_fraction: float = 1 / 256
    merge_points: int = 4_000_000     # points gathered before a merge (bounds the working memory)

    def validate(self) -> None:
        if self.source not in ("points", "depth"):
            raise ValueError(f"[fuse] source must be 'points' or 'depth', got {self.source!r}")
        if self.conf_filter not in ("percentile", "absolute"):
            raise ValueError(f"[fuse] conf_filter must be 'percentile' or 'absolute', got {self.conf_filter!r}")
        if not 0 <= self.conf_percentile < 100:
            raise ValueError(f"[fuse] conf_percentile must be in [0, 100), got {self.conf_percentile}")
        if self.voxel_size < 0 or self.voxel_fraction <= 0:
            raise ValueError("[fuse] voxel_size must be >= 0 and voxel_fraction > 0")
        if self.merge_points < 1:
            raise ValueError("[fuse] merge_points must be >= 1")


def frame_mask(conf: np.ndarray, p: FuseParams) -> tuple[np.ndarray, float]:
    """Pixels kept by the confidence filter, and the threshold used."""
    if p.conf_filter == "percentile":
        threshold = float(np.percentile(conf, p.conf_percentile)) if p.conf_percentile > 0 else -np.inf
    else:
        threshold = p.conf_threshold
    return conf >= threshold, threshold


def voxel_keys(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Packed int64 voxel keys of N x 3 points, and the mask of points inside the key range."""
    q = np.floor(points / voxel)
    inside = np.all(np.abs(q) < _OFFSET - 1, axis=1)
    q = q[inside].astype(np.int64) + _OFFSET
    keys = (q[:, 0] << (2 * _BITS)) | (q[:, 1] << _BITS) | q[:, 2]
    return keys, inside


class VoxelAccumulator:
    """Per-voxel sums kept sorted by key; `add` merges a batch, `mean` gives the cloud."""

    def __init__(self) -> None:
        self.keys = np.empty(0, np.int64)
        self.sums = np.empty((0, 7), np.float64)     # x, y, z, r, g, b, confidence
        self.counts = np.empty(0, np.int64)

    def add(self, keys: np.ndarray, values: np.ndarray, counts: np.ndarray | None = None) -> None:
        if counts is None:
            counts = np.ones(len(keys), np.int64)
        all_keys = np.concatenate([self.keys, keys])
        uniq, inverse = np.unique(all_keys, return_inverse=True)
        all_values = np.concatenate([self.sums, values])
        # bincount sums in index order: deterministic for a fixed merge order.
        self.sums = np.stack([np.bincount(inverse, weights=all_values[:, j], minlength=len(uniq))
                              for j in range(all_values.shape[1])], axis=1)
        self.counts = np.bincount(inverse, weights=np.concatenate([self.counts, counts]),
                                  minlength=len(uniq)).astype(np.int64)
        self.keys = uniq

    def __len__(self) -> int:
        return len(self.keys)

    def mean(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mean = self.sums / self.counts[:, None]
        rgb = np.clip(np.rint(mean[:, 3:6]), 0, 255).astype(np.uint8)
        return mean[:, :3].astype(np.float32), rgb, mean[:, 6].astype(np.float32)


def scene_scale(table) -> float:
    """The median of the frames' median depths: the scene scale in model units (scale is normalised)."""
    return float(np.median(table.column("depth_median").to_numpy()))


def unproject_depth(depth: np.ndarray, cam_from_world: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """World points [H*W, 3] of a z-depth map: X_cam = d K^-1 [u, v, 1] with integer pixel coordinates u, v
    (VGGT's unprojection, and the synthetic renderer's rays, with the principal point at W/2, H/2), then
    X = R^T (X_cam - t) for the camera-from-world [R | t]."""
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    k = np.asarray(intrinsic, dtype=np.float64)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - k[0, 2]) / k[0, 0] * depth
    y = (v - k[1, 2]) / k[1, 1] * depth
    cam = np.stack([x, y, depth], axis=-1).reshape(-1, 3)
    pose = np.asarray(cam_from_world, dtype=np.float64)
    rotation, translation = pose[:3, :3], pose[:3, 3]
    return (cam - translation) @ rotation


def frame_points(arrays: dict[str, np.ndarray], i: int, source: str) -> tuple[np.ndarray, np.ndarray]:
    """World points [H*W, 3] and their confidence [H*W] (float64) of row `i` of a chunk's arrays: the point
    head's (source "points"), or the depth map unprojected with the predicted camera ("depth"). The one place
    that choice is made, for fuse and evaluate alike."""
    if source == "depth":
        points = unproject_depth(arrays["depth"][i], arrays["cam_from_world"][i], arrays["intrinsic"][i])
        return points, np.asarray(arrays["depth_conf"][i], dtype=np.float64).reshape(-1)
    return (np.asarray(arrays["points"][i], dtype=np.float64).reshape(-1, 3),
            np.asarray(arrays["points_conf"][i], dtype=np.float64).reshape(-1))


def image_paths(run_dir) -> dict[int, str]:
    """frame_index -> decoded PNG (relative to the run folder)."""
    rows = pq.read_table(Path(run_dir) / FRAMES_TABLE, columns=["frame_index", "image_path"]).to_pylist()
    return {row["frame_index"]: row["image_path"] for row in rows}


def run_fuse(ctx: StageContext, p: FuseParams) -> dict:
    p.validate()
    table = read_stream_table(ctx.run_dir)
    scale = scene_scale(table)
    voxel = p.voxel_size or p.voxel_fraction * scale
    if not np.isfinite(voxel) or voxel <= 0:
        raise StageError(f"[fuse] voxel size {voxel} is not positive (median depth {scale}); set [fuse] voxel_size")
    images = image_paths(ctx.run_dir)
    acc = VoxelAccumulator()
    pending: list[tuple[np.ndarray, np.ndarray]] = []
    pending_n = 0
    seen = kept = outside = 0
    thresholds = []

    def flush() -> None:
        nonlocal pending, pending_n
        if not pending:
            return
        keys = np.concatenate([k for k, _ in pending])
        values = np.concatenate([v for _, v in pending])
        # Reduce the batch on its own first, then merge: the merge cost is then O(voxels), not O(points).
        uniq, inverse = np.unique(keys, return_inverse=True)
        sums = np.stack([np.bincount(inverse, weights=values[:, j], minlength=len(uniq)) for j in range(7)], axis=1)
        acc.add(uniq, sums, np.bincount(inverse, minlength=len(uniq)).astype(np.int64))
        pending, pending_n = [], 0

    frame_rows = {r["frame_index"]: r for r in table.select(["frame_index", "chunk_index", "row_in_chunk"]).to_pylist()}
    n = len(frame_rows)
    bar = ctx.progress(total=n, desc="fuse")
    done = 0
    try:
        for c in chunk_indices(ctx.run_dir):
            arrays = open_chunk(ctx.run_dir, c)
            chunk_rows = sorted((r for r in frame_rows.values() if r["chunk_index"] == c), key=lambda r: r["row_in_chunk"])
            for r in chunk_rows:
                ctx.check_stop()
                i = r["row_in_chunk"]
                points, conf = frame_points(arrays, i, p.source)
                rgb = load_rgb(ctx.path(images[r["frame_index"]])).reshape(-1, 3).astype(np.float64)
                mask, threshold = frame_mask(conf, p)
                mask &= np.all(np.isfinite(points), axis=1)
                thresholds.append(threshold)
                seen += mask.size
                keys, inside = voxel_keys(points[mask], voxel)
                outside += int((~inside).sum())
                values = np.concatenate([points[mask][inside], rgb[mask][inside], conf[mask][inside, None]], axis=1)
                kept += len(keys)
                pending.append((keys, values))
                pending_n += len(keys)
                if pending_n >= p.merge_points:
                    flush()
                done += 1
                bar.update(1)
                ctx.on_progress("fuse", done, n)
        flush()
    finally:
        bar.close()
    if len(acc) == 0:
        raise StageError(f"fused cloud is empty: 0 of {seen} points passed the confidence filter "
                         f"({p.conf_filter}, percentile {p.conf_percentile}, threshold {p.conf_threshold}); "
                         "lower the threshold")
    xyz, rgb, confidence = acc.mean()
    write_point_cloud(ctx.path(FUSED_PLY), xyz, rgb, confidence,
                      comments=["ghost-pipe fused cloud", "scale_units normalized",
                                "world_frame camera of frame 0 (OpenCV axes)", f"voxel_size {voxel!r}"])
    return {"points": int(len(acc)), "points_in": int(seen), "points_kept": int(kept), "points_outside_grid": outside,
            "voxel_size": voxel, "scene_scale": scale,
            "conf_threshold_median": float(np.median(thresholds)) if thresholds else None}
