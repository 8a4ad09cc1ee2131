"""Evaluate stage: metrics.json for inputs with ground truth, from a finished run folder.

The metrics and alignments are helper functions of `ghost_pipe.stages.metrics` (EVALUATION.md); this module
only gathers what they need from the run folder and the input:
- 7-Scenes / NRGBD (and the synthetic scenes, written in the 7-Scenes layout): predicted point maps of the
  evaluated frames against GT point maps of the same pixels (section 2a alignment), Acc / Comp / NC; plus
  depth AbsRel / delta < 1.25.
- Bonn: depth AbsRel / delta < 1.25 (section 5).
- Long3D: every frame's points (sub-sampled to at most `long3d_max_points`) against the GT map (section 2b),
  Acc / Comp / NC and Chamfer.
GT depth is brought to the model's pixel grid by the same geometric transform the decode stage applied to
the colour (nearest neighbour), with the intrinsics adjusted to match.

Bounded memory and time, however long the run and whatever the prediction looks like: frames are read one at
a time (the GT once; what later passes need of it, and the depth pixel pairs, go to an unnamed scratch file
in the run folder, io/scratch.py); the alignment's medians are exact in two streamed passes each; the clouds
that reach ICP and the nearest-neighbour queries hold at most `max_points` pixel pairs (7-Scenes / NRGBD; a
seeded uniform sample past it, recorded in metrics.json, `alignment.pred_points_before_sampling`) or
`long3d_max_points` points a cloud (Long3D's GT map is sampled while it is read); nearest neighbours are
found by a k-d tree that stays fast on a collapsed or needle-like prediction (metrics/nearest.py). Each
step reports progress (a tqdm bar, `on_progress("evaluate", ..., phase=step)` for `ghost-pipe status`, an
`evaluate_step` event as it starts) and is a point where a cancel stops the stage.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Literal
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import torch

from ghost_pipe.datasets.frame import DatasetError, Frame, IndexedFrameSource
from ghost_pipe.io.atomic import write_json_atomic
from ghost_pipe.io.scratch import ScratchRows
from ghost_pipe.model.preprocess import target_size
from ghost_pipe.stages.context import StageContext, StageError, throughput
from ghost_pipe.io.run_folder import FRAMES_TABLE, METRICS_JSON
from ghost_pipe.stages.inputs import GT_KINDS, DecodeParams, open_source
from ghost_pipe.stages.intrinsics import known_camera
from ghost_pipe.stages.params import check_choices, param
from ghost_pipe.stages import refine_outputs
from ghost_pipe.stages.refine_outputs import iter_frames
from ghost_pipe.stages.stream_outputs import ROW_COLUMNS, arrays_for, read_stream_table
from ghost_pipe.stages.substitution import run_substitutions

RECONSTRUCTION_KINDS = ("7scenes", "nrgbd")
SAMPLE_SEED = 42  # = metrics.alignment.SAMPLE_SEED (not imported here: the metrics import Open3D)
DEPTH_CHUNK = 1 << 22  # depth pixel pairs a pass over the scratch file holds at once (64 MiB as float64 pairs)


@dataclass(frozen=True)
class EvaluateParams:
    run: Literal["auto", "on", "off"] = param(
        "auto", "auto: when the input has ground truth; on: required; off: never")
    max_frames: int = param(0, "evaluate at most this many frames, spread evenly; 0 = all")
    long3d_max_points: int = param(1_200_000, "Long3D: the points sampled for the cloud metrics")
    # 7-Scenes / NRGBD: the most pixel pairs of the crop that go on to ICP and the cloud metrics; past it a
    # seeded uniform sample of that many, GHOST's Long3D sample size (the protocol keeps every pair: 0 does
    # too, and evaluate's memory and time then grow with the frames: ICP alone costs 30 nearest-neighbour
    # queries a pair). 1.2 M holds 23 frames' 224 x 224 crops whole (the sparse protocols, the demo).
    max_points: int = param(1_200_000, "7-Scenes / NRGBD: the most pixel pairs for ICP and the cloud metrics "
                                       "(a seeded sample); 0 = all")
    pose_max_frames: int = param(64, "frames (spread evenly) whose relative rotations are scored; 0 = none")
    trajectory_max_frames: int = param(2000, "frames (spread evenly) of ATE / RPE (metrics/trajectory.py); 0 = none")
    source: Literal["auto", "points", "depth"] = param(
        "auto", "the evaluated point maps: points (point head), depth (+ camera) or auto, as [fuse] source")

    KEY_WHEN_SET = ("max_points",)  # in the key only when set (jobs/runner.key_params): older keys hold

    def validate(self) -> None:
        check_choices(self, "evaluate")
        if self.max_frames < 0 or self.long3d_max_points < 1 or self.pose_max_frames < 0 or self.max_points < 0:
            raise ValueError("[evaluate] max_frames, max_points and pose_max_frames must be >= 0, "
                             "long3d_max_points >= 1")
        if self.trajectory_max_frames < 0 or self.trajectory_max_frames in (1, 2):
            raise ValueError("[evaluate] trajectory_max_frames must be 0 (none) or >= 3")


def job_fields(model, stream) -> dict:
    """The job fields metrics.json carries beside the metrics (ModelParams, StreamParams): which weights,
    which preset, which policy and budget, so a metrics file says what produced it."""
    from ghost_pipe.model.builtin import describe_weights
    weights = ("none: the oracle predictor streamed the input's ground truth" if model.predictor == "oracle"
               else describe_weights(model.preset, model.checkpoint)[0])
    return {"weights": weights, "model_preset": model.preset,
            "policy": stream.policy, "budget": stream.budget}


def wants_evaluation(p: EvaluateParams, kind: str) -> bool:
    return p.run == "on" or (p.run == "auto" and kind in GT_KINDS)


def gt_at_model_resolution(frame: Frame, p: DecodeParams, height: int, width: int) -> tuple[np.ndarray, np.ndarray | None]:
    """GT depth (H x W, metres, 0 = invalid) and intrinsics on the model's pixel grid."""
    if frame.depth is None:
        raise StageError(f"{frame.path}: the input has no GT depth for frame {frame.source_index}")
    if p.mode == "eval":
        from ghost_pipe.datasets.crop_resize import crop_resize_frame
        moved = crop_resize_frame(frame, width, height)
        return moved.depth, moved.intrinsic
    w, h = frame.depth.shape[1], frame.depth.shape[0]
    new_w, new_h = target_size(w, h, mode=p.mode, target=p.width)
    # Centre-aligned nearest neighbour, the same pixel mapping as PIL's resize of the colour.
    depth = cv2.resize(frame.depth, (new_w, new_h), interpolation=cv2.INTER_NEAREST_EXACT)
    K = None
    if frame.intrinsic is not None:
        sx, sy = new_w / w, new_h / h
        K = frame.intrinsic.astype(np.float64).copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5      # pixel centres at integer coordinates
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    if p.mode == "crop" and new_h > height:
        top = (new_h - height) // 2
        depth = depth[top: top + height]
        if K is not None:
            K[1, 2] -= top
    elif p.mode == "pad":
        top, left = (height - new_h) // 2, (width - new_w) // 2
        padded = np.zeros((height, width), np.float32)
        padded[top: top + new_h, left: left + new_w] = depth
        depth = padded
        if K is not None:
            K[0, 2] += left
            K[1, 2] += top
    if depth.shape != (height, width):
        raise StageError(f"GT depth mapped to {depth.shape}, model frames are {(height, width)}")
    return depth, K


def _evaluated_rows(run_dir: Path, p: EvaluateParams) -> list[dict]:
    rows = read_stream_table(run_dir, ROW_COLUMNS).select(list(ROW_COLUMNS)).to_pylist()
    if p.max_frames and len(rows) > p.max_frames:
        rows = [rows[i] for i in np.linspace(0, len(rows) - 1, p.max_frames, dtype=int)]
    return rows


def _pose_metrics(run_dir: Path, source, max_frames: int) -> dict | None:
    """Relative rotation error of the predicted cameras against the GT poses, over up to `max_frames` frames
    spread evenly over the run (those with a GT pose); None when fewer than two have one."""
    from ghost_pipe.stages.metrics.pose import relative_rotation_errors
    rows = read_stream_table(run_dir, ROW_COLUMNS).select(list(ROW_COLUMNS)).to_pylist()
    if len(rows) > max_frames:
        rows = [rows[i] for i in np.linspace(0, len(rows) - 1, max_frames, dtype=int)]
    gt, kept = [], []
    for r in rows:
        pose = source[r["source_frame_index"]].cam_from_world
        if pose is not None and np.all(np.isfinite(pose)):
            gt.append(np.asarray(pose, dtype=np.float64)[:3, :3])
            kept.append(r)
    if len(kept) < 2:
        return None
    pred = _pred(run_dir, kept, "cam_from_world")[:, :3, :3].astype(np.float64)
    errors = relative_rotation_errors(torch.from_numpy(pred), torch.from_numpy(np.stack(gt)))
    return {"rre_deg": errors["all_pairs"], "rre_consecutive_deg": errors["consecutive"], "frames": len(kept)}


def _trajectory_metrics(run_dir: Path, source, max_frames: int) -> dict:
    """ATE / RPE of the run's cameras (the refined ones when refine corrected the run, and then the stream's
    as `trajectory_before_refine`) against the GT poses, over up to `max_frames` frames spread evenly."""
    from ghost_pipe.stages.metrics.trajectory import trajectory_errors
    table = read_stream_table(run_dir, ["source_frame_index", "cam_from_world", "world_from_cam"])
    picks = np.arange(len(table))
    if len(picks) > max_frames:
        picks = np.linspace(0, len(picks) - 1, max_frames, dtype=int)
    gt, kept = [], []
    sources = table.column("source_frame_index").to_pylist()
    for i in picks:
        pose = source[sources[i]].cam_from_world
        if pose is not None and np.all(np.isfinite(pose)):
            gt.append(np.linalg.inv(np.asarray(pose, dtype=np.float64)))
            kept.append(i)
    if len(kept) < 3:
        return {}
    gt = np.stack(gt)
    out = {}
    latest = refine_outputs.load(run_dir)
    versions = [("trajectory", "refine")]
    if latest is not None and latest.stage == "refine":
        versions.append(("trajectory_before_refine", "track"))
    if refine_outputs.tracked(run_dir):
        versions.append(("trajectory_head", "stream"))      # the camera head's own, beside the tracked ones
    for key, upto in versions:
        used = refine_outputs.load(run_dir, upto)
        world_from_cam = refine_outputs.cameras(run_dir, table, upto=upto)[1][kept]
        if np.all(np.isfinite(world_from_cam)):
            out[key] = {**trajectory_errors(world_from_cam, gt), "refined": used is not None and used.stage == "refine",
                        "cameras": "head" if used is None else "tracked" if used.stage == "track" else "refined"}
    return out


def _frames_of(run_dir: Path, rows: list[dict], arrays: tuple[str, ...]):
    return iter_frames(run_dir, arrays, frames=[r["frame_index"] for r in rows])


def _pred(run_dir: Path, rows: list[dict], name: str) -> np.ndarray:
    return np.stack([np.asarray(f.arrays[name], dtype=np.float32) for f in _frames_of(run_dir, rows, (name,))])


class _Progress:
    """The stage's progress, step by step (a pass over the frames, the depth scale fit, ICP, the normals, the
    nearest-neighbour queries): a tqdm bar per step, `on_progress("evaluate", done, total, phase=step)` (the
    job's heartbeat, `ghost-pipe status`), an `evaluate_step` event when a step starts; and a stop check at
    every call, so a cancel or checkpoint request is met within a chunk of work."""

    def __init__(self, ctx: StageContext) -> None:
        self.ctx = ctx
        self.step: str | None = None
        self.bar = None

    def __call__(self, step: str, done: int, total: int) -> None:
        self.ctx.check_stop()
        if step != self.step:
            self.close()
            self.step = step
            self.ctx.emit("evaluate_step", step=step, total=total)
            self.bar = self.ctx.progress(total=total, desc=f"evaluate: {step}", unit="")
        self.bar.update(done - self.bar.n)
        self.ctx.on_progress("evaluate", done, total, phase=step)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def run_evaluate(ctx: StageContext, input_path: str | Path, kind: str, decode: DecodeParams,
                 p: EvaluateParams, extra: dict | None = None, *, source_kind: str | None = None) -> dict:
    """Write metrics.json; returns the metrics (or a `skipped` reason when there is nothing to evaluate).

    `source_kind` names the GT's dataset kind when it is not the one the run was decoded from (`ghost-pipe
    eval` of a run made from, say, an image folder of a benchmark sequence); by default the decoded kind."""
    p.validate()
    started = time.perf_counter()
    p = replace(p, source=refine_outputs.points_source(ctx.run_dir, p.source))
    frames_meta = pq.read_schema(ctx.path(FRAMES_TABLE)).metadata or {}
    kind = source_kind or frames_meta.get(b"source_kind", kind.encode()).decode()
    if not wants_evaluation(p, kind):
        ctx.path(METRICS_JSON).unlink(missing_ok=True)
        return {"skipped": f"input kind {kind!r} has no ground truth" if p.run == "auto" else "evaluate.run = off"}
    if kind not in GT_KINDS:
        raise StageError(f"[evaluate] run = on, but input kind {kind!r} has no ground truth")
    try:
        source, kind = open_source(input_path, kind)
    except DatasetError as exc:
        raise StageError(str(exc)) from None
    rows = _evaluated_rows(ctx.run_dir, p)
    table = pq.read_table(ctx.path(FRAMES_TABLE), columns=["height_px", "width_px"])
    height, width = table.column("height_px")[0].as_py(), table.column("width_px")[0].as_py()
    metrics: dict = {"kind": kind, "frames_evaluated": len(rows), "decode_mode": decode.mode, "source": p.source,
                     "model_resolution": [width, height], **(extra or {})}
    ctx.emit("evaluate_start", kind=kind, frames=len(rows))
    progress = _Progress(ctx)
    try:
        if kind == "long3d":
            metrics.update(_long3d(ctx, source, rows, p, progress))
        else:
            if not isinstance(source, IndexedFrameSource):
                raise StageError(f"{input_path}: cannot read GT frames of kind {kind!r} by index")
            metrics.update(_per_pixel(ctx, input_path, source, kind, rows, decode, p, height, width, progress))
            if p.pose_max_frames:
                pose = _pose_metrics(ctx.run_dir, source, p.pose_max_frames)
                if pose:
                    metrics["pose"] = pose
            if p.trajectory_max_frames:
                metrics.update(_trajectory_metrics(ctx.run_dir, source, p.trajectory_max_frames))
    except ValueError as exc:
        raise StageError(f"evaluation failed: {exc}") from None
    finally:
        progress.close()
    if known_camera(ctx.run_dir) is not None:        # absent without known intrinsics: older files hold
        metrics["intrinsics"] = "known" if p.source == "depth" else "not used (source = points)"
    # What the figures above were computed with, where it is not what the job asked for: the substitutions
    # of the stages whose outputs evaluate reads (registry: refine and what it reads). Fuse's and mesh's
    # change nothing measured here (evaluate reads neither fused.ply nor mesh.ply), and recording them would
    # make evaluate read those stages: their manifests, the report and `ghost-pipe results` show them.
    substituted = run_substitutions(ctx.run_dir, ("decode", "stream", "refine"))
    if substituted:
        metrics["substitutions"] = substituted
    write_json_atomic(ctx.path(METRICS_JSON), metrics)
    # Beside the metrics, not in metrics.json: a file of the run's results stays the same bytes run to run.
    return {**metrics, "throughput": throughput(started, frames=len(rows))}


def _per_pixel(ctx: StageContext, input_path, source: IndexedFrameSource, kind: str, rows: list[dict],
               decode: DecodeParams, p: EvaluateParams, height: int, width: int, progress: _Progress) -> dict:
    """Depth metrics, and for 7-Scenes / NRGBD the reconstruction metrics, of inputs with per-frame GT depth.

    One pass reads each frame's GT and predicted depth: the valid depth pixel pairs and (for the point maps)
    the GT depth on the model's grid go to scratch files, the intrinsics and poses stay in RAM (a few numbers
    a frame); the depth fit and the alignment then read the scratch files in chunks, and the predicted point
    maps from the stream's arrays, one frame at a time."""
    from ghost_pipe.stages.metrics import (align_reconstruction_frames, depth_metrics_of_pairs, gt_point_map,
                                           reconstruction_metrics, valid_pairs)
    out: dict = {}
    points_wanted = kind in RECONSTRUCTION_KINDS
    pixels = height * width
    with ScratchRows(ctx.run_dir, [("pred", "<f4"), ("gt", "<f4")]) as depth_pairs, \
            ScratchRows(ctx.run_dir, "<f4") as gt_depths:
        gt_K, gt_pose = [], []
        gt_resolution = None
        for i, (r, pred) in enumerate(zip(rows, _frames_of(ctx.run_dir, rows, ("depth",)))):
            progress("ground truth", i, len(rows))
            frame = source[r["source_frame_index"]]
            depth, K = gt_at_model_resolution(frame, decode, height, width)
            if gt_resolution is None:
                gt_h, gt_w = frame.depth.shape
                pure_resize = decode.mode == "crop" and target_size(gt_w, gt_h, "crop", decode.width)[1] <= decode.width
                # Bonn protocol: predictions are resized to the GT size; exact when decode only resized.
                gt_resolution = "source" if pure_resize else "model"
            pred_depth, gt_depth = valid_pairs(pred.arrays["depth"], frame.depth if gt_resolution == "source" else depth)
            pairs = np.empty(len(gt_depth), depth_pairs.dtype)
            pairs["pred"], pairs["gt"] = pred_depth, gt_depth
            depth_pairs.append(pairs)
            if points_wanted:
                gt_depths.append(np.asarray(depth, dtype=np.float32).reshape(-1))
                gt_K.append(K)
                gt_pose.append(frame.cam_from_world)
        progress("ground truth", len(rows), len(rows))

        def depth_chunks():
            for chunk in depth_pairs.chunks(DEPTH_CHUNK):
                yield chunk["pred"].astype(np.float64), chunk["gt"].astype(np.float64)

        out["depth"] = depth_metrics_of_pairs(depth_chunks, progress=progress)
        out["depth"]["gt_resolution"] = gt_resolution
        depth_pairs.close()
        if not points_wanted:
            return out
        if any(K is None for K in gt_K) or any(T is None for T in gt_pose):
            raise StageError(f"{input_path}: GT poses or intrinsics missing")

        def frame_pass(step: str) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
            """(pred, gt, valid) of each evaluated frame: the points the fuse stage would take, the GT's."""
            for i, frame in enumerate(_frames_of(ctx.run_dir, rows, arrays_for(p.source))):
                progress(step, i, len(rows))
                depth = gt_depths.read(i * pixels, pixels).reshape(height, width)
                gt_points, valid = gt_point_map(depth, gt_K[i], gt_pose[i], gt_pose[0])
                pred_points = frame.world_points(p.source)[0].reshape(height, width, 3).astype(np.float32)
                yield pred_points, gt_points, valid
            progress(step, len(rows), len(rows))

        aligned = align_reconstruction_frames(frame_pass, max_points=p.max_points, progress=progress)
    if aligned.sampled_from:
        ctx.warn(f"evaluate: {aligned.sampled_from['pred']:,} point pairs in the crop, a uniform random sample of "
                 f"[evaluate] max_points = {p.max_points:,} (seed {SAMPLE_SEED}) measured; max_points = 0 "
                 "measures them all, as the protocol does")
    out["reconstruction"] = reconstruction_metrics(aligned.pred, aligned.gt, progress=progress)
    out["alignment"] = aligned.parameters()
    return out


def _long3d(ctx: StageContext, source, rows: list[dict], p: EvaluateParams, progress: _Progress) -> dict:
    from ghost_pipe.stages.metrics import align_long3d, chamfer_long3d, reconstruction_metrics
    from ghost_pipe.stages.metrics.streamed import UniformSample
    # The GT map (tens of millions of points in Long3D) is sampled as it is read: GHOST's random sample of
    # long3d_max_points (section 2b), drawn by a seeded bottom-k sample instead of np.random.choice.
    gt_sample = UniformSample(p.long3d_max_points, SAMPLE_SEED)
    declared = source.gt_point_count()
    read = 0
    progress("ground truth cloud", 0, declared)
    for block in source.gt_point_blocks():
        gt_sample.add(block)
        read += len(block)
        progress("ground truth cloud", read, declared)
    gt = gt_sample.rows()
    if gt is None or len(gt) == 0:
        raise StageError("Long3D input has no GT cloud")
    per_frame = max(1, math.ceil(p.long3d_max_points / max(len(rows), 1)))
    rng = np.random.default_rng(42)
    chunks = []
    finite_points = 0
    for i, frame in enumerate(_frames_of(ctx.run_dir, rows, arrays_for(p.source))):
        progress("predicted points", i, len(rows))
        pts = frame.world_points(p.source)[0]
        pts = pts[np.isfinite(pts).all(axis=1)]
        finite_points += len(pts)
        if len(pts) > per_frame:   # bounded memory: a per-frame share of the evaluator's 1.2 M sample
            pts = pts[np.sort(rng.choice(len(pts), per_frame, replace=False))]
        chunks.append(pts)
    progress("predicted points", len(rows), len(rows))
    aligned = align_long3d(np.concatenate(chunks), gt, max_points=p.long3d_max_points, progress=progress)
    del chunks
    sampled = {"pred": finite_points} if finite_points > len(aligned.pred) else {}
    if gt_sample.sampled:
        sampled["gt"] = gt_sample.seen
    aligned.sampled_from = sampled
    out = {"reconstruction": reconstruction_metrics(aligned.pred, aligned.gt, progress=progress),
           "alignment": aligned.parameters()}
    progress("chamfer", 0, 1)
    out["reconstruction"]["chamfer"] = chamfer_long3d(aligned.pred, aligned.gt)
    progress("chamfer", 1, 1)
    return out
