"""Track stage: the cameras from the model's own geometry, between stream and refine.

A weak camera head (the built-in demo model's: 3.9 deg of error between consecutive frames where the camera
turns 0.9) makes a blob of a room, while the same model's depth, aligned frame to frame, tracks it
(spec/TRACKING.md). So the cameras come from the depth, and the head is one measurement among others:

1. Intrinsics: the job's known camera when it has one, used as it is; else one pinhole for the whole video,
   self-calibrated (stages/self_calibration.py: the focal whose photometric residual after aligning sampled
   frame pairs is least), in the source's pixels and seen through the decode's pixel map.
2. Frame to keyframe: each frame aligned to the current keyframe by Open3D's colour-term RGB-D odometry
   (stages/rgbd_alignment.py) on the model's depth (its `mask_share` least-confident pixels left out) and the
   decoded frames' intensity, initialised from the last motion. A new keyframe after `keyframe_frames`
   frames or `keyframe_rotation_deg` of rotation.
3. Sim(3), not rigid: the model's depth scale wanders from frame to frame, so every edge also measures the
   frame's depth scale against its keyframe's (the median depth ratio on the pixels both see after
   alignment) and the frame's depth is rescaled into the first frame's units (the world's: frame 0's camera
   and depth, as the stream's world).
4. Never silently wrong: every edge is checked (texture of both frames, the share of the keyframe's pixels the
   frame sees, the photometric residual, the depths' agreement, the depth ratio). A failed edge takes the
   camera head's relative pose from the keyframe (or the last motion where the head has none) and the frame is
   named in the outputs; after `2 x keyframe_frames` frames without a good edge the track re-anchors on the
   current frame.
5. `source`: "odometry" writes the tracked cameras; "head" keeps the head's cameras and intrinsics; "auto"
   measures the head on the same edges (its own relative pose and intrinsics, warped the same way) and keeps
   the head when it explains the frames about as well as the alignment does (the median ratio of its residual
   to the alignment's at most 1 + `head_margin`: an exact head, or the official checkpoint's on easy video),
   else the tracked cameras. What it decided and why is in track.json.

Outputs (a temporary folder renamed at the end; the stage re-runs whole and deterministically, one Open3D
thread, so a run killed and resumed writes the same bytes):
    track/frames.parquet     one row per frame: its edge, the checks' figures, fallback or not, its camera
    track/track.json         intrinsics (method, focal, the residual curve), the source decision, the frames
                             that fell back, counts
    track/corrections.npy    [n, 4, 4] Sim(3) stream world -> tracked world per frame (only when the cameras
                             are tracked): x' = s R x + t, depth x s, the camera replaced (refine_outputs.py)
    track/cam_from_world.npy [n, 4, 4] the tracked cameras (rigid; only with corrections.npy)
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pyarrow.parquet as pq

from ghost_pipe.io.atomic import commit_dir
from ghost_pipe.io.parquet_schemas import TRACK_FRAMES_SCHEMA, make_table
from ghost_pipe.io.run_folder import FRAMES_TABLE, TRACK_DIR
from ghost_pipe.stages import intrinsics, rgbd_alignment, self_calibration, sim3
from ghost_pipe.stages.camera_check import run_unusable_cameras
from ghost_pipe.stages.context import StageContext, StageError, throughput
from ghost_pipe.stages.decoded_frames import load_rgb
from ghost_pipe.stages.params import check_choices, param
from ghost_pipe.stages.rgbd_alignment import AlignFrame
from ghost_pipe.stages.stream_outputs import ROW_COLUMNS, iter_frames, read_stream_table, scale_units

SOURCES = ("auto", "odometry", "head")


@dataclass(frozen=True)
class TrackParams:
    source: Literal["auto", "odometry", "head"] = param(
        "auto", "the cameras: odometry (the model's depth aligned), head (the camera head's), auto (measured)")
    head_margin: float = param(0.1, "auto keeps the head when its median residual is at most 1 + this x the "
                                    "alignment's")
    mask_share: float = param(0.2, "share of each frame's least-confident depth pixels left out of the alignment")
    keyframe_frames: int = param(8, "a new keyframe after this many frames")
    keyframe_rotation_deg: float = param(6.0, "or after this much rotation from the keyframe, degrees")
    min_texture: float = param(0.05, "least share of a frame's pixels with an intensity gradient to align on")
    min_overlap: float = param(0.5, "least share of the keyframe's valid pixels the frame sees after alignment")
    max_residual: float = param(0.06, "most mean absolute intensity difference (0-1) after alignment")
    min_depth_agreement: float = param(0.5, "least share of the seen pixels whose depths agree within 10 %")
    max_depth_ratio: float = param(1.5, "most change of the depth scale from keyframe to frame (either way)")
    depth_scale: Literal["measured", "stream"] = param(
        "measured", "measured: each edge rescales the frame's depth by its median ratio to the keyframe's (Sim(3) "
                    "edges, chained); stream: the stream's depth scale as it is (rigid edges, nothing compounds)")
    calibration_pairs: int = param(8, "frame pairs the self-calibration aligns (spread over the video)")
    # Aligned from the identity: 4 frames on the demo (3.6 deg) found 301.2 px (true 310.1), 8 the same;
    # 8 fail on a faster path (the tests' oracle room: 215 px against 103), 12 fail on the demo.
    calibration_gap: int = param(4, "frames between the two frames of a calibration pair")
    threads: int = param(1, "Open3D threads (1: measured fastest at model resolution, and deterministic)")

    def validate(self) -> None:
        check_choices(self, "track")
        if not 0 <= self.mask_share < 1 or not 0 <= self.min_texture <= 1:
            raise ValueError("[track] mask_share must be in [0, 1) and min_texture in [0, 1]")
        if not (0 <= self.min_overlap <= 1 and 0 <= self.min_depth_agreement <= 1):
            raise ValueError("[track] min_overlap and min_depth_agreement must be in [0, 1]")
        if self.keyframe_frames < 1 or self.calibration_pairs < 1 or self.calibration_gap < 1 or self.threads < 1:
            raise ValueError("[track] keyframe_frames, calibration_pairs, calibration_gap and threads must be >= 1")
        if not (self.keyframe_rotation_deg > 0 and self.max_residual > 0 and self.head_margin >= 0
                and self.max_depth_ratio > 1):
            raise ValueError("[track] keyframe_rotation_deg and max_residual must be > 0, head_margin >= 0 and "
                             "max_depth_ratio > 1")


@dataclass
class Edge:
    """One frame's edge from its keyframe: what the alignment measured and what the frame's camera became."""

    frame: int
    keyframe: int
    ok: bool
    reason: str
    check: rgbd_alignment.EdgeCheck | None
    head_residual: float = math.nan
    fallback: str = ""              # "", "head" or "constant velocity"


def _scaled(motion: np.ndarray, factor: float) -> np.ndarray:
    out = motion.copy()
    out[:3, 3] *= factor
    return out


def _rigid(cam_from_world: np.ndarray) -> np.ndarray | None:
    if not np.all(np.isfinite(cam_from_world)):
        return None
    return sim3.matrix(1.0, sim3.orthonormalize(cam_from_world[:3, :3]), cam_from_world[:3, 3])


def edge_verdict(kf: AlignFrame, frame: AlignFrame, e: rgbd_alignment.EdgeCheck, p: TrackParams) -> str:
    """'' when the edge passes every check (module docstring, step 4), else why not."""
    for name, f in (("keyframe", kf), ("frame", frame)):
        if f.texture < p.min_texture:
            return f"{name} {f.index} has {f.texture:.3f} of its pixels textured (< {p.min_texture})"
    if e.overlap < p.min_overlap:
        return f"overlap {e.overlap:.3f} < {p.min_overlap}"
    if not e.residual <= p.max_residual:
        return f"residual {e.residual:.4f} > {p.max_residual}"
    if e.depth_agreement < p.min_depth_agreement:
        return f"depth agreement {e.depth_agreement:.3f} < {p.min_depth_agreement}"
    if not 1.0 / p.max_depth_ratio <= e.depth_ratio <= p.max_depth_ratio:
        return f"depth ratio {e.depth_ratio:.3f} outside [1/{p.max_depth_ratio}, {p.max_depth_ratio}]"
    return ""


class _TrackRun:
    """One pass over the run's frames (module docstring): reads one stream chunk at a time and holds the
    keyframe and the previous frame only, so its memory does not grow with the video."""

    def __init__(self, ctx: StageContext, p: TrackParams) -> None:
        self.ctx, self.p = ctx, p
        columns = dict.fromkeys([*ROW_COLUMNS, "cam_from_world", *intrinsics.PREDICTED_COLUMNS])
        self.table = read_stream_table(ctx.run_dir, list(columns))
        self.n = len(self.table)
        frames_rows = pq.read_table(ctx.path(FRAMES_TABLE)).to_pylist()
        self.frames_rows = {r["frame_index"]: r for r in frames_rows}
        self.head = np.asarray(self.table.column("cam_from_world").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
        self.head_K = intrinsics.predicted_intrinsics(self.table).K

    def align_frame(self, frame) -> AlignFrame:
        rgb = load_rgb(self.ctx.path(self.frames_rows[frame.frame_index]["image_path"]))
        return rgbd_alignment.align_frame(frame.frame_index, rgb, frame.arrays["depth"], frame.arrays["depth_conf"],
                                    self.p.mask_share)

    def grid(self) -> self_calibration.SourceGrid:
        r = self.frames_rows[0]
        return self_calibration.SourceGrid(r["orig_width_px"], r["orig_height_px"], r["src_scale_x"],
                                           r["src_scale_y"], r["src_offset_x"], r["src_offset_y"])

    def camera(self, bar) -> tuple[np.ndarray, dict]:
        """K on the model's grid for every frame's alignment, and its record (track.json's intrinsics)."""
        known = intrinsics.known_model_intrinsics(self.ctx.run_dir)
        if known is not None:
            # A per-frame table (a zoom) is aligned with the first frame's K: the later stages use each frame's.
            K = known[0]
            return K, {"method": "known", "origin": (intrinsics.known_camera(self.ctx.run_dir) or {}).get("origin"),
                       "K": K.tolist()}
        grid = self.grid()
        pair_frames = self_calibration.sample_pairs(self.n, self.p.calibration_pairs, self.p.calibration_gap)
        wanted = sorted({f for pair in pair_frames for f in pair})
        loaded = {f.frame_index: self.align_frame(f) for f in iter_frames(self.ctx.run_dir, ("depth", "depth_conf"),
                                                                          frames=wanted, table=self.table)}
        pairs = [(loaded[a], loaded[b]) for a, b in pair_frames]
        # The model's own median focal, in source pixels (its fx_src_px column), seeds the search.
        fx_src = self.table.column("fx_src_px").to_numpy()
        model_focal = float(np.median(fx_src[np.isfinite(fx_src)])) if np.isfinite(fx_src).any() else None
        cal = self_calibration.calibrate(pairs, grid, model_focal, on_step=lambda: bar.set_postfix_str("calibrating"))
        cal.pairs = pair_frames
        K = grid.model_matrix(cal.focal)
        source_K = grid.source_matrix(cal.focal)
        record = {**cal.record(), "K": K.tolist(), "K_source": source_K.tolist(),
                  "source_size": [grid.width, grid.height]}
        self.ctx.emit("track_calibrated", focal_px=cal.focal, fov_deg=cal.fov_deg, residual=cal.residual,
                      focals_tried=len(cal.curve), contrast=cal.contrast())
        if cal.contrast() < self_calibration.FLAT_CONTRAST:
            # Never silently wrong: a flat curve picks a focal the frames do not tell apart from others.
            self.ctx.warn(f"track: the self-calibrated focal ({cal.focal:.1f} px, {cal.fov_deg:.0f} deg across) is "
                          f"hardly better than twice or half of it (residual only {cal.contrast():+.0%} there): the "
                          "depth does not tell the focal, so the tracked cameras may be wrong; give the camera "
                          "with [input] intrinsics (docs/cameras.md)")
        return K, record

    def track(self, K: np.ndarray, bar) -> tuple[np.ndarray, np.ndarray, list[Edge]]:
        """track_frames over the run's frames, one stream chunk at a time."""
        def on_frame(t: int) -> None:
            bar.update(1)
            self.ctx.on_progress("track", t + 1, self.n)

        def frames():
            for frame in iter_frames(self.ctx.run_dir, ("depth", "depth_conf"), table=self.table):
                self.ctx.check_stop()
                yield self.align_frame(frame)

        return track_frames(frames(), K, self.head, self.head_K, self.p, on_frame)


def _head_motion(head: np.ndarray, a: int, b: int) -> np.ndarray | None:
    """The head's relative motion from frame a's camera to frame b's (X_b = H X_a), None if not finite."""
    pa, pb = _rigid(head[a]), _rigid(head[b])
    if pa is None or pb is None:
        return None
    return pb @ np.linalg.inv(pa)


def _velocity(poses: np.ndarray, t: int) -> np.ndarray:
    return poses[t - 1] @ np.linalg.inv(poses[t - 2]) if t >= 2 else np.eye(4)


def _align_checked(kf: AlignFrame, frame: AlignFrame, K: np.ndarray, p: TrackParams,
                   start: np.ndarray) -> tuple[np.ndarray, rgbd_alignment.EdgeCheck, str]:
    """Align `frame` to `kf` from `start`: (motion, its check, "" or why it fails the checks)."""
    motion, _info = rgbd_alignment.align(kf, frame, K, start)
    e = rgbd_alignment.check(kf, frame, K, motion)
    return motion, e, edge_verdict(kf, frame, e, p)


def track_frames(frames: Iterable[AlignFrame], K: np.ndarray, head: np.ndarray, head_K: np.ndarray, p: TrackParams,
                 on_frame: Callable[[int], None] = lambda t: None) -> tuple[np.ndarray, np.ndarray, list[Edge]]:
    """Frame-to-keyframe tracking (module docstring, steps 2-4) of `frames` (AlignFrames 0..n-1 in order, read
    one at a time) with camera K, the camera head's cameras `head` [n, 4, 4] (cam_from_world) and intrinsics
    `head_K` [n, 3, 3] for the fallbacks and the head's residual: the tracked cameras E_t (cam_from_world, world =
    frame 0's camera in frame 0's depth units), the frames' depth scales sigma_t into those units, and every
    frame's edge. Holds the keyframe and the current frame only."""
    n = len(head)
    poses = np.empty((n, 4, 4))
    sigmas = np.empty(n)
    edges: list[Edge] = []
    kf: AlignFrame | None = None
    kf_pose, kf_sigma, guess = np.eye(4), 1.0, np.eye(4)
    last_good, good_motion = 0, np.eye(4)     # the last frame that aligned, and its motion from the keyframe
    previous: AlignFrame | None = None
    for current in frames:
        t = current.index
        if kf is None:
            poses[t], sigmas[t], kf, previous = np.eye(4), 1.0, current, current
            edges.append(Edge(t, t, True, "first frame", None))
            on_frame(t)
            continue
        motion, e, why = _align_checked(kf, current, K, p, guess)
        if why:
            # A guess from a failed frame's fallback (a weak head's pose) can throw every later frame off:
            # try again from the last frame that aligned, then from the keyframe itself.
            for start in (good_motion, np.eye(4)):
                if not np.allclose(start, guess):
                    retry = _align_checked(kf, current, K, p, start)
                    if not retry[2] or retry[1].residual < e.residual:
                        motion, e, why = retry
                    if not why:
                        break
        if why and previous is not None and previous.index != kf.index and edges[-1].ok:
            # The view moved on too far from the keyframe (a fast turn): the previous frame, which aligned,
            # becomes the keyframe, and this frame is aligned to it from the last frame-to-frame motion.
            step = _scaled(poses[t - 1] @ np.linalg.inv(poses[t - 2]), 1.0 / sigmas[t - 1]) if t >= 2 else np.eye(4)
            rekeyed = _align_checked(previous, current, K, p, step)
            if not rekeyed[2]:
                kf, kf_pose, kf_sigma = previous, poses[t - 1], sigmas[t - 1]
                motion, e, why = rekeyed
        edge = Edge(t, kf.index, not why, why or "ok", e)
        head_motion = _head_motion(head, kf.index, t)
        if edge.ok:
            poses[t] = _scaled(motion, kf_sigma) @ kf_pose
            sigmas[t] = kf_sigma / e.depth_ratio if p.depth_scale == "measured" else 1.0
            if head_motion is not None:
                edge.head_residual = rgbd_alignment.check(kf, current, head_K[kf.index], head_motion).residual
            last_good, good_motion = t, motion
        else:
            if head_motion is not None:
                # The head's relative pose, in its world's units (about frame 0's depth units, as the world).
                poses[t], edge.fallback = head_motion @ kf_pose, "head"
            else:
                poses[t], edge.fallback = _velocity(poses, t) @ poses[t - 1], "constant velocity"
            sigmas[t] = sigmas[t - 1]
        edges.append(edge)
        turned = rgbd_alignment.rotation_deg(motion) >= p.keyframe_rotation_deg
        if edge.ok and (t - kf.index >= p.keyframe_frames or turned):
            # The next frame's guess from the new keyframe: the last frame-to-frame motion.
            step = poses[t] @ np.linalg.inv(poses[t - 1])
            kf, kf_pose, kf_sigma = current, poses[t], sigmas[t]
            guess = _scaled(step, 1.0 / sigmas[t]) if edges[-2].ok else np.eye(4)
            good_motion = np.eye(4)
        elif not edge.ok and t - last_good >= 2 * p.keyframe_frames:
            # Lost: re-anchor on this frame at its fallback pose rather than align to a keyframe long gone.
            kf, kf_pose, kf_sigma, guess, good_motion = current, poses[t], sigmas[t], np.eye(4), np.eye(4)
            last_good = t
        elif edge.ok:
            # This frame's motion from the keyframe, then the last frame-to-frame motion once more.
            step = poses[t] @ np.linalg.inv(poses[t - 1]) if edges[-2].ok else np.eye(4)
            guess = _scaled(step @ poses[t] @ np.linalg.inv(kf_pose), 1.0 / kf_sigma)
        else:
            guess = good_motion
        previous = current
        on_frame(t)
    return poses, sigmas, edges


def decide_source(p: TrackParams, edges: list[Edge]) -> tuple[str, str, float]:
    """(the cameras used: "odometry" or "head", why, the head's median residual ratio)."""
    ratios = [e.head_residual / e.check.residual for e in edges
              if e.ok and e.check is not None and math.isfinite(e.head_residual) and e.check.residual > 0]
    ratio = float(np.median(ratios)) if ratios else math.nan
    if p.source != "auto":
        return p.source, f"[track] source = \"{p.source}\"", ratio
    if not ratios:
        return "head", "no edge passed its checks: the camera head's cameras are kept", ratio
    if ratio <= 1.0 + p.head_margin:
        return "head", (f"the camera head explains the frames as well as the alignment (median residual ratio "
                        f"{ratio:.3f} <= {1 + p.head_margin:.2f}): its cameras are kept"), ratio
    return "odometry", (f"the camera head's residual is {ratio:.2f}x the alignment's (> {1 + p.head_margin:.2f}): "
                        f"the tracked cameras are used"), ratio


def run_track(ctx: StageContext, p: TrackParams) -> dict:
    p.validate()
    started = time.perf_counter()
    import open3d as o3d
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(p.threads)
    try:
        run = _TrackRun(ctx, p)
        if run.n < 2:
            raise StageError(f"the stream has {run.n} frame(s): tracking needs two or more")
        frames = run.table.column("frame_index").to_numpy()
        if not np.array_equal(frames, np.arange(run.n)):
            raise StageError(f"the stream's frames are not 0..{run.n - 1} in order; re-run the stream stage")
        ctx.emit("track_start", frames=run.n)
        bar = ctx.progress(total=run.n, desc="track")
        try:
            K, camera = run.camera(bar)
            poses, sigmas, edges = run.track(K, bar)
        finally:
            bar.close()
    finally:
        o3d.utility.set_max_threads(threads)
    source, why, ratio = decide_source(p, edges)
    failed = [e.frame for e in edges if not e.ok]
    corrections = None
    if source == "odometry":
        corrections = np.stack([_correction(poses[t], sigmas[t], run.head[t]) for t in range(run.n)])
    residuals = [e.check.residual for e in edges if e.ok and e.check is not None]
    summary = {"frames": run.n, "source": source, "source_requested": p.source, "source_reason": why,
               "head_residual_ratio": ratio, "intrinsics": camera,
               "edges_ok": run.n - 1 - len(failed), "edges_failed": len(failed), "failed_frames": failed,
               "fallbacks": {kind: sum(e.fallback == kind for e in edges) for kind in ("head", "constant velocity")},
               "keyframes": len({e.keyframe for e in edges}),
               "median_residual": float(np.median(residuals)) if residuals else math.nan,
               "depth_scale_range": [float(sigmas.min()), float(sigmas.max())]}
    _write(ctx, edges, poses, sigmas, corrections, summary)
    ctx.emit("track_done", source=source, edges_failed=len(failed), focal_px=camera.get("focal_px"))
    if source == "head":
        bad = sorted(run_unusable_cameras(ctx.run_dir, upto="track"))     # the one rule (camera_check.py)
        if bad:
            ctx.warn(f"track: {why}; {len(bad)} of them are unusable (first: frame {bad[0]}): exports with "
                     "cameras refuse those frames unless --skip-bad-frames")
    if failed:
        ctx.warn(f"track: {len(failed)} of {run.n} frames' edges failed their checks and took "
                 f"{'the camera head' if source == 'odometry' else 'no tracked'} pose (first: frame {failed[0]}; "
                 f"all in track/track.json)")
    return {**{k: v for k, v in summary.items() if k not in ("intrinsics", "failed_frames")},
            "focal_px": camera.get("focal_px"), "throughput": throughput(started, frames=run.n)}


def _correction(pose: np.ndarray, sigma: float, head: np.ndarray) -> np.ndarray:
    """C_t = E_t^-1 S(sigma_t) P_t: the Sim(3) taking the stream's world to the tracked one at frame t (a point
    X of the stream's world is P_t X in the head's camera, sigma_t P_t X in frame 0's units, E_t^-1 of that in
    the tracked world). A head pose that is not finite counts as the identity (its points are then only as good
    as the head made them)."""
    P = _rigid(head)
    P = np.eye(4) if P is None else P
    S = np.diag([sigma, sigma, sigma, 1.0])
    return np.linalg.inv(pose) @ S @ P


def _finite(value):
    """`value` with every NaN or infinity replaced by None (null): strict JSON, equal to itself when read back."""
    if isinstance(value, float):
        return _number(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _frame_columns(edges: list[Edge], poses: np.ndarray, sigmas: np.ndarray) -> dict[str, list]:
    cols: dict[str, list] = {name: [] for name in TRACK_FRAMES_SCHEMA.names}
    for e, pose, sigma in zip(edges, poses, sigmas):
        c = e.check
        cols["frame_index"].append(e.frame)
        cols["keyframe"].append(e.keyframe)
        cols["edge_ok"].append(e.ok)
        cols["reason"].append(e.reason)
        cols["fallback"].append(e.fallback)
        # Null, not NaN, where nothing was measured (frame 0, no head pose): a null compares equal to a null.
        cols["overlap"].append(_number(c.overlap) if c else None)
        cols["residual"].append(_number(c.residual) if c else None)
        cols["head_residual"].append(_number(e.head_residual))
        cols["depth_ratio"].append(_number(c.depth_ratio) if c else None)
        cols["depth_agreement"].append(_number(c.depth_agreement) if c else None)
        cols["depth_scale"].append(float(sigma))
        cols["cam_from_world"].append(pose.reshape(16).tolist())
    return cols


def _write(ctx: StageContext, edges: list[Edge], poses: np.ndarray, sigmas: np.ndarray,
           corrections: np.ndarray | None, summary: dict) -> None:
    final = ctx.path(TRACK_DIR)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        if corrections is not None:
            np.save(tmp / "corrections.npy", corrections)
            np.save(tmp / "cam_from_world.npy", poses)
        meta = {"stage": "track", "source": summary["source"], "scale_units": scale_units(ctx.run_dir)}
        pq.write_table(make_table(_frame_columns(edges, poses, sigmas), TRACK_FRAMES_SCHEMA, meta),
                       tmp / "frames.parquet", compression="zstd")
        (tmp / "track.json").write_text(json.dumps(_finite(summary), indent=2, sort_keys=True, allow_nan=False) + "\n")
        commit_dir(tmp, final)
    except BaseException:
        # A full disk or an interrupt: no half-written folder left beside the run (the runner reports it).
        shutil.rmtree(tmp, ignore_errors=True)
        raise
