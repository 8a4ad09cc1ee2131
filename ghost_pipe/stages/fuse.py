"""Fuse stage: confidence-filtered point maps -> one voxelised, coloured cloud, `fused.ply`.

Built incrementally: points of a few frames at a time are binned into voxels and merged into a running
per-voxel sum (xyz, rgb, confidence, count), so RAM is bounded by the number of occupied voxels, not by the
number of frames; past `max_points` occupied voxels the voxel doubles (the grids nest, so merging the sums
is exact), which bounds memory and file by the grid however long the video. The output point of a voxel is
the mean of the points that fell into it. Merging happens in a fixed order, so two runs over the same stream
write byte-identical files.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ghost_pipe.io.ply import write_point_cloud
from ghost_pipe.stages.context import StageContext, StageError, throughput
from ghost_pipe.stages.params import check_choices, param
from ghost_pipe.stages.substitution import Substitution, substitute
from ghost_pipe.io.run_folder import FUSED_PLY
from ghost_pipe.stages.confidence import confidence_mask
from ghost_pipe.stages.decoded_frames import load_rgb
from ghost_pipe.stages.intrinsics import known_camera
from ghost_pipe.stages.refine_outputs import iter_frames, points_source
from ghost_pipe.stages.stream_outputs import arrays_for, read_stream_table, scale_units, scene_scale
POINTS_IGNORE_KNOWN = ("[fuse] source = \"points\": the point head's world points do not use the job's known "
                       "intrinsics; [fuse] source = \"depth\" unprojects the depth with them in the predicted poses")
_BITS = 21                 # per axis in the packed voxel key: +-2^20 voxels
_OFFSET = 1 << (_BITS - 1)


@dataclass(frozen=True)
class FuseParams:
    # points: the point head's world points (as StreamVGGT's demo); depth: the depth head's map unprojected
    # with the run's camera (VGGT sec. 4.3 finds depth + camera more accurate than the point map), with the
    # job's known intrinsics or tracking's calibrated ones where it has them (stages/intrinsics.py). auto: depth
    # with the track stage's cameras (the point head's points live in the camera head's world), else points.
    source: Literal["auto", "points", "depth"] = param(
        "auto", "points: the point head's world points; depth: the depth map unprojected with the camera; "
                "auto: depth when the cameras are tracked, else points")
    conf_filter: Literal["percentile", "absolute"] = param(
        "percentile", "percentile: drop each frame's lowest conf_percentile %; absolute: keep conf >= conf_threshold")
    # VGGT maintainers' advice: drop the lowest ~20 % (vggt #74).
    conf_percentile: float = param(20.0, "for \"percentile\": the share (%) of each frame's pixels dropped, "
                                         "lowest first")
    conf_threshold: float = param(1.5, "for \"absolute\": the least confidence kept (confidences are 1 + exp(x) >= 1)")
    voxel_size: float = param(0.0, "voxel, model units; 0 = voxel_fraction x the median frame depth")
    voxel_fraction: float = param(1 / 256, "the voxel as a fraction of the median frame depth (with voxel_size = 0)")
    # 1 M points kept the 3,000-frame benchmark's fuse at 1.75 GB peak RSS, 4 M at 2.7 GB.
    merge_points: int = param(1_000_000, "points gathered before a merge (bounds the working memory)")
    # The voxel doubles exactly (the grids nest), so memory and file size are bounded by the grid, not the frames.
    max_points: int = param(4_000_000, "the cloud's cap: past it the voxel doubles (a substitution)")
    strict: bool = param(False, "refuse instead of doubling the voxel past max_points")

    KEY_WHEN_SET = ("strict",)  # in the key only when set (jobs/runner.key_params): older keys hold

    def validate(self) -> None:
        check_choices(self, "fuse")
        if not 0 <= self.conf_percentile < 100:
            raise ValueError(f"[fuse] conf_percentile must be in [0, 100), got {self.conf_percentile}")
        if self.voxel_size < 0 or self.voxel_fraction <= 0:
            raise ValueError("[fuse] voxel_size must be >= 0 and voxel_fraction > 0")
        if self.merge_points < 1 or self.max_points < 8:
            # 8: the voxels around the origin (indices -1 and 0 on each axis) never merge by doubling.
            raise ValueError("[fuse] merge_points must be >= 1 and max_points >= 8")


def frame_mask(conf: np.ndarray, p: FuseParams) -> tuple[np.ndarray, float]:
    """Pixels kept by the job's confidence filter, and the threshold used."""
    return confidence_mask(conf, p.conf_filter, p.conf_percentile, p.conf_threshold)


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

    def coarsen(self) -> None:
        """Merge into the grid of twice the voxel size. The grids nest (floor(x / 2v) = floor(floor(x / v) / 2)),
        so the result is what accumulating at 2v from the start gives, up to the order of the sums."""
        mask = (1 << _BITS) - 1
        q = np.stack([(self.keys >> (2 * _BITS)) & mask, (self.keys >> _BITS) & mask, self.keys & mask], axis=1)
        q = (q - _OFFSET) // 2 + _OFFSET
        keys = (q[:, 0] << (2 * _BITS)) | (q[:, 1] << _BITS) | q[:, 2]
        sums, counts = self.sums, self.counts
        self.keys = np.empty(0, np.int64)
        self.sums = np.empty((0, 7), np.float64)
        self.counts = np.empty(0, np.int64)
        self.add(keys, sums, counts)

    def mean(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mean = self.sums / self.counts[:, None]
        rgb = np.clip(np.rint(mean[:, 3:6]), 0, 255).astype(np.uint8)
        return mean[:, :3].astype(np.float32), rgb, mean[:, 6].astype(np.float32)


def run_fuse(ctx: StageContext, p: FuseParams) -> dict:
    p.validate()
    started = time.perf_counter()
    p = replace(p, source=points_source(ctx.run_dir, p.source))
    known = known_camera(ctx.run_dir) is not None
    if known and p.source == "points":
        ctx.warn(POINTS_IGNORE_KNOWN)
    table = read_stream_table(ctx.run_dir)
    scale = scene_scale(table)
    voxel = p.voxel_size or p.voxel_fraction * scale
    if not np.isfinite(voxel) or voxel <= 0:
        raise StageError(f"[fuse] voxel size {voxel} is not positive (median depth {scale}); set [fuse] voxel_size")
    acc = VoxelAccumulator()
    voxel_now = [voxel]          # doubled by flush() when the cloud passes max_points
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
        while len(acc) > p.max_points:
            before = len(acc)
            acc.coarsen()
            voxel_now[0] *= 2
            if len(acc) == before:
                break                 # nothing left to merge (a few voxels about the origin)

    n = len(table)
    bar = ctx.progress(total=n, desc="fuse")
    done = 0
    try:
        for frame in iter_frames(ctx.run_dir, arrays_for(p.source), columns=["image_path"], table=table):
            ctx.check_stop()
            points, conf = frame.world_points(p.source)
            rgb = load_rgb(ctx.path(frame.row["image_path"])).reshape(-1, 3).astype(np.float64)
            mask, threshold = frame_mask(conf, p)
            mask &= np.all(np.isfinite(points), axis=1)
            thresholds.append(threshold)
            seen += mask.size
            keys, inside = voxel_keys(points[mask], voxel_now[0])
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
    substitutions = []
    if voxel_now[0] != voxel:
        substitutions.append(substitute(ctx, Substitution(
            "fuse", "fuse.voxel_size", voxel, voxel_now[0],
            f"the cloud passed max_points = {p.max_points:,} occupied voxels"), strict=p.strict))
    xyz, rgb, confidence = acc.mean()
    write_point_cloud(ctx.path(FUSED_PLY), xyz, rgb, confidence,
                      comments=["ghost-pipe fused cloud", f"scale_units {scale_units(ctx.run_dir)}",
                                "world_frame camera of frame 0 (OpenCV axes)", f"voxel_size {voxel_now[0]!r}"])
    return {"points": int(len(acc)), "points_in": int(seen), "points_kept": int(kept), "points_outside_grid": outside,
            "voxel_size": voxel_now[0], "voxel_size_requested": voxel, "scene_scale": scale,
            "conf_threshold_median": float(np.median(thresholds)) if thresholds else None,
            **({"substitutions": substitutions} if substitutions else {}),
            **({"intrinsics": "known" if p.source == "depth" else "not used (source = points)"} if known else {}),
            "source": p.source, "throughput": throughput(started, frames=n, points=seen)}
