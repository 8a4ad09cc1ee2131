"""Refine stage: loop closure and a Sim(3) pose graph between stream and fuse, for long and circular paths.

A bounded cache forgets, so a long stream drifts: rotation, translation and scale wander, loops do not
close, walls come out doubled. This stage finds where the path comes back, measures each return with a fresh
short run of the predictor, and spreads the correction over the path:

1. Keyframes every `keyframe_interval` frames (and the last frame) are the graph's nodes.
2. Candidates: pairs of keyframes at least `exclusion_frames` apart whose retrieval descriptors (recorded
   by the stream stage from the model's own tokens, stages/retrieval.py), centred on the run's mean
   descriptor (what every frame of the run shares says nothing about where it is), have a cosine
   similarity of at least `similarity`; the `top_k` best per keyframe, the best first, a pair within
   `suppression_frames` of one already taken on both sides skipped, at most `max_loops`. `forced_pairs` adds
   pairs by hand.
3. Each candidate (i, j): one fresh run (empty state) of the predictor on a window of frames around i and
   then around j. Around i, its point maps are aligned to the stream's on the same pixels by a weighted
   Sim(3) (Umeyama's optimal scale; confidence weights; IRLS with a Huber delta of `huber_delta` x the
   scene scale, so the setting means the same in metres and in normalised units): S_i; likewise S_j. The
   fresh run puts both windows in one world, so C_j^-1 C_i = S_j S_i^-1 for the corrections C of the
   stream's world at i and j (pose_graph.py).
4. Verification before use: the weighted share of points within `inlier_distance` and their weighted median
   residual, on both sides; and the co-visibility of frames i and j in the fresh run (the share of each
   one's points that the other camera sees at the depth it measured), without which a fresh run of two
   unrelated places is only two separate reconstructions. A rejected loop is kept with its reason.
5. Pose graph (pose_graph.py, gtsam) over the cameras before refine (the track stage's when it made them,
   refine_outputs.py, else the stream's): odometry edges between consecutive keyframes at their relative
   pose with a standard deviation growing with the square root of the frames between them (x
   FALLBACK_SIGMA_FACTOR over a frame whose track edge fell back to the camera head), the accepted loops
   with a Huber kernel, a gauge prior on frame 0; Levenberg-Marquardt from the identity.
6. Every frame's correction interpolated between its two keyframes (geodesic in rotation, log-linear in
   scale); its refined camera from the camera before refine and the correction, re-orthonormalised.

Outputs, written to a temporary folder and renamed (a kill leaves the old folder or none; the stage then
re-runs whole, deterministically, so a resumed run writes the same bytes):
    refine/corrections.npy   [n, 4, 4] float64    Sim(3) per frame: refined = s R x_stream + t (the stream's world
                                                  to the refined one: tracking's correction included)
    refine/cam_from_world.npy [n, 4, 4] float64   refined cameras
    refine/frames.parquet    the same, one row per frame (io/parquet_schemas.py REFINE_FRAMES_SCHEMA)
    refine/loops.parquet     every candidate measured, accepted or why not (REFINE_LOOPS_SCHEMA)
    refine/refine.json       counts and the optimisation's record
Nothing is written when refine is disabled or the run is shorter than `min_frames`: the later stages then
read the stream as before (refine_outputs.py is their one reader).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ghost_pipe.io.atomic import commit_dir
from ghost_pipe.io.parquet_schemas import REFINE_FRAMES_SCHEMA, REFINE_LOOPS_SCHEMA, make_table
from ghost_pipe.io.run_folder import FRAMES_TABLE, REFINE_DIR, TRACK_FRAMES
from ghost_pipe.stages import sim3
from ghost_pipe.stages.context import StageContext, StageError, throughput
from ghost_pipe.stages.params import param
from ghost_pipe.stages.pose_graph import Edge, Sigmas, graph_record, optimise
from ghost_pipe.stages.refine_outputs import iter_frames, load, points_source, tracked
from ghost_pipe.stages.stream_outputs import arrays_for, read_descriptors, read_stream_table, scene_scale


@dataclass(frozen=True)
class RefineParams:
    enabled: bool = param(True, "run loop closure (false: the stream's cameras are left as streamed)")
    min_frames: int = param(300, "shorter runs are left as streamed (a loop needs a path that comes back)")
    keyframe_interval: int = param(10, "frames between the pose graph's nodes")
    exclusion_frames: int = param(150, "a loop joins frames at least this far apart (VGGT-Long: 10)")
    similarity: float = param(0.6, "least cosine similarity of two frames' centred descriptors for a candidate")
    top_k: int = param(3, "candidates kept per keyframe, best first")
    suppression_frames: int = param(30, "a candidate this close (both ends) to a taken one is skipped")
    max_loops: int = param(32, "candidates measured at most: each costs 2 x `window` predictor steps")
    forced_pairs: str = param("", "extra candidates \"I-J,I-J\" by frame index (snapped to keyframes)")
    window: int = param(5, "frames of a fresh run around each end of a loop")
    window_step: int = param(2, "frames between the window's frames")
    pixel_stride: int = param(4, "every n-th pixel row and column is aligned")
    huber_delta: float = param(0.01, "IRLS Huber delta of the alignments, x the scene scale")
    inlier_distance: float = param(0.03, "a point within this (x the scene scale) after alignment is an inlier")
    min_inlier_ratio: float = param(0.6, "least weighted inlier share on each side of a loop")
    max_residual: float = param(0.02, "most weighted median residual (x the scene scale) on each side of a loop")
    min_overlap: float = param(0.2, "least co-visibility of the loop's two frames in the fresh run")
    odometry_rotation_deg: float = param(1.0, "odometry rotation standard deviation per 100 frames "
                                              "(sqrt-scaled), degrees")
    odometry_translation: float = param(0.02, "odometry translation standard deviation per 100 frames, "
                                              "x the scene scale")
    odometry_scale: float = param(0.01, "odometry log-scale standard deviation per 100 frames")
    loop_rotation_deg: float = param(0.1, "loop edge rotation standard deviation (Huber-kernelled), degrees")
    loop_translation: float = param(0.002, "loop edge translation standard deviation, x the scene scale")
    loop_scale: float = param(0.002, "loop edge log-scale standard deviation")
    max_iterations: int = param(100, "Levenberg-Marquardt iterations of the pose graph at most")

    def validate(self) -> None:
        if self.min_frames < 2 or self.keyframe_interval < 1 or self.window < 1 or self.window_step < 1:
            raise ValueError("[refine] min_frames must be >= 2, keyframe_interval, window and window_step >= 1")
        if self.exclusion_frames < 1 or self.top_k < 1 or self.max_loops < 0 or self.suppression_frames < 0:
            raise ValueError("[refine] exclusion_frames and top_k must be >= 1, max_loops and suppression_frames >= 0")
        if self.pixel_stride < 1 or self.max_iterations < 1:
            raise ValueError("[refine] pixel_stride and max_iterations must be >= 1")
        if not -1.0 <= self.similarity <= 1.0:
            raise ValueError(f"[refine] similarity must be a cosine in [-1, 1], got {self.similarity}")
        if min(self.huber_delta, self.inlier_distance, self.max_residual) <= 0:
            raise ValueError("[refine] huber_delta, inlier_distance and max_residual must be > 0")
        if not (0 <= self.min_inlier_ratio <= 1 and 0 <= self.min_overlap <= 1):
            raise ValueError("[refine] min_inlier_ratio and min_overlap must be in [0, 1]")
        sigmas = (self.odometry_rotation_deg, self.odometry_translation, self.odometry_scale,
                  self.loop_rotation_deg, self.loop_translation, self.loop_scale)
        if min(sigmas) <= 0:
            raise ValueError("[refine] odometry_* and loop_* standard deviations must be > 0")
        parse_pairs(self.forced_pairs)

    def wants(self, frames: int) -> str | None:
        """None when refine runs on a run of `frames` frames, else why not."""
        if not self.enabled:
            return "[refine] enabled = false"
        if frames < self.min_frames:
            return f"{frames} frames, fewer than [refine] min_frames = {self.min_frames}"
        return None


def parse_pairs(text: str) -> list[tuple[int, int]]:
    pairs = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        try:
            a, b = (int(x) for x in item.split("-"))
        except ValueError:
            raise ValueError(f"[refine] forced_pairs: {item!r} is not I-J (frame indices)") from None
        if a == b or min(a, b) < 0:
            raise ValueError(f"[refine] forced_pairs: {item!r} must join two different frames (indices >= 0)")
        pairs.append((min(a, b), max(a, b)))
    return pairs


@dataclass
class Loop:
    query: int                        # keyframe frame indices, query < match
    match: int
    similarity: float
    forced: bool = False
    accepted: bool = False
    reason: str = "not measured"
    inliers: tuple[float, float] = (math.nan, math.nan)
    residuals: tuple[float, float] = (math.nan, math.nan)
    overlap: float = math.nan
    measurement: np.ndarray | None = None      # C_match^-1 C_query
    window_frames: list[int] = field(default_factory=list)


def keyframes_of(n: int, interval: int) -> list[int]:
    frames = list(range(0, n, interval))
    return frames if frames[-1] == n - 1 else frames + [n - 1]


def find_candidates(descriptors: np.ndarray, keyframes: list[int], p: RefineParams) -> list[Loop]:
    """Loop candidates by descriptor cosine similarity (module docstring, step 2), best first."""
    d = np.asarray(descriptors, dtype=np.float64)
    # Centred: on the synthetic room, the oracle's unrelated views fell from 0.87 to 0.51 (99th percentile)
    # while true revisits kept 0.90 (median); the demo model's tokens, 0.99 for everything raw, separate.
    d = d - d.mean(axis=0)
    d = d[keyframes] / np.maximum(np.linalg.norm(d[keyframes], axis=1, keepdims=True), 1e-12)
    frames = np.asarray(keyframes)
    sim = d @ d.T
    scored = []
    for a in range(len(frames)):
        later = np.nonzero((frames - frames[a] >= p.exclusion_frames) & (sim[a] >= p.similarity))[0]
        best = later[np.argsort(-sim[a, later], kind="stable")][: p.top_k]
        scored += [(float(sim[a, b]), int(frames[a]), int(frames[b])) for b in best]
    scored.sort(key=lambda x: (-x[0], x[1], x[2]))
    taken: list[Loop] = []
    for score, i, j in scored:
        if len(taken) >= p.max_loops:
            break
        if any(abs(i - t.query) <= p.suppression_frames and abs(j - t.match) <= p.suppression_frames for t in taken):
            continue
        taken.append(Loop(i, j, score))
    return taken


def window_frames(centre: int, n: int, p: RefineParams) -> list[int]:
    offsets = (np.arange(p.window) - p.window // 2) * p.window_step
    return sorted(set(int(f) for f in np.clip(centre + offsets, 0, n - 1)))


class _WindowRunner:
    """A fresh run of the job's predictor on a list of frames: the oracle's drift-free answer, or the model
    stepped from an empty state (full cache). Each frame: points, conf, depth, K, cam_from_world."""

    def __init__(self, ctx: StageContext, model_params, oracle_input: tuple | None) -> None:
        self.ctx = ctx
        rows = pq.read_table(ctx.path(FRAMES_TABLE), columns=["frame_index", "image_path"]).to_pylist()
        self.paths = {row["frame_index"]: row["image_path"] for row in rows}
        from ghost_pipe.stages.predictor import load_predictor
        # Its window runs answer as a fresh run does: the oracle without the [oracle] drift.
        predictor = load_predictor(ctx.run_dir, model_params, oracle_input, drift=False)
        self.oracle, self.model = (predictor, None) if not predictor.has_kv_cache else (None, predictor)

    def run(self, frames: list[int]) -> list[dict]:
        if self.oracle is not None:
            return self.oracle.window_outputs(frames)
        import torch
        from ghost_pipe.stages.decoded_frames import load_frame
        from ghost_pipe.eviction import policy_state
        state = policy_state(self.model)        # empty, the full cache, no eviction: a fresh run
        out = []
        with torch.no_grad():
            for f in frames:
                step = self.model.step(load_frame(self.ctx.path(self.paths[f])).to(self.model.device), state)
                cam = np.eye(4)
                cam[:3, :4] = step.extrinsic.detach().double().cpu().numpy()
                out.append({"points": step.points.detach().float().cpu().numpy().astype(np.float64),
                            "conf": step.points_conf.detach().float().cpu().numpy().astype(np.float64),
                            "depth": step.depth.detach().float().cpu().numpy().astype(np.float64),
                            "K": step.intrinsic.detach().double().cpu().numpy(), "cam_from_world": cam})
        return out


def _pixels(a: np.ndarray, stride: int) -> np.ndarray:
    return a[::stride, ::stride]


def _align_side(run: list[dict], stream: dict[int, dict], frames: list[int], p: RefineParams,
                scale: float) -> tuple[sim3.RobustFit | None, float, float, str]:
    """Sim(3) of the fresh run's points onto the stream's on the same pixels of `frames`: (fit, weighted
    inlier share, weighted median residual / scale, "" or why it failed)."""
    src, dst, w = [], [], []
    for r, f in zip(run, frames):
        s_pts = _pixels(np.asarray(stream[f]["points"], dtype=np.float64), p.pixel_stride).reshape(-1, 3)
        s_conf = _pixels(np.asarray(stream[f]["points_conf"], dtype=np.float64), p.pixel_stride).reshape(-1)
        r_pts = _pixels(r["points"], p.pixel_stride).reshape(-1, 3)
        r_conf = _pixels(r["conf"], p.pixel_stride).reshape(-1)
        # Confidences are 1 + exp(x) (>= 1): what is above 1 is the evidence, on both sides.
        weight = np.clip(s_conf - 1.0, 0, None) * np.clip(r_conf - 1.0, 0, None)
        ok = np.isfinite(s_pts).all(1) & np.isfinite(r_pts).all(1) & (weight > 0)
        src.append(r_pts[ok]), dst.append(s_pts[ok]), w.append(weight[ok])
    src, dst, w = np.concatenate(src), np.concatenate(dst), np.concatenate(w)
    if len(src) < 16:
        return None, math.nan, math.nan, f"{len(src)} valid points to align"
    try:
        fit = sim3.robust_sim3(src, dst, w, p.huber_delta * scale)
    except ValueError as exc:
        return None, math.nan, math.nan, str(exc)
    inlier = float(w[fit.residuals <= p.inlier_distance * scale].sum() / w.sum())
    order = np.argsort(fit.residuals, kind="stable")
    cumulative = np.cumsum(w[order])
    median = float(fit.residuals[order][np.searchsorted(cumulative, cumulative[-1] / 2)]) / scale
    return fit, inlier, median, ""


def _covisible(a: dict, b: dict, stride: int) -> float:
    """Share of frame a's valid points (every stride-th pixel) that camera b sees in its image, in front, at
    the depth b measured there (within 5 %)."""
    pts = _pixels(a["points"], stride).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        return 0.0
    cam = pts @ b["cam_from_world"][:3, :3].T + b["cam_from_world"][:3, 3]
    z = cam[:, 2]
    h, w = b["depth"].shape
    K = b["K"]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(K[0, 0] * cam[:, 0] / z + K[0, 2])
        v = np.rint(K[1, 1] * cam[:, 1] / z + K[1, 2])
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    depth = np.zeros(len(z))
    depth[inside] = b["depth"][v[inside].astype(int), u[inside].astype(int)]
    seen = inside & (depth > 0) & (np.abs(z - depth) <= 0.05 * np.maximum(depth, 1e-12))
    return float(seen.mean())


def measure_loop(loop: Loop, runner: _WindowRunner, run_dir: Path, n: int, p: RefineParams, scale: float) -> Loop:
    """Fill in `loop`'s measurement and verdict (module docstring, steps 3 and 4)."""
    around_i, around_j = window_frames(loop.query, n, p), window_frames(loop.match, n, p)
    frames = around_i + [f for f in around_j if f not in around_i]
    loop.window_frames = frames
    if len(frames) < len(around_i) + len(around_j):
        loop.reason = "the two windows overlap"
        return loop
    run = runner.run(frames)
    # The run's points before refine, in the world of the cameras refine corrects: tracking's (depth through the
    # tracked cameras) or the stream's (the point head's).
    source = points_source(run_dir, "auto")
    stream = {}
    for fr in iter_frames(run_dir, arrays_for(source), frames=frames, upto="track"):
        points, conf = fr.world_points(source)
        h, w = fr.arrays["depth" if source == "depth" else "points_conf"].shape[:2]
        stream[fr.frame_index] = {"points": points.reshape(h, w, 3), "points_conf": conf.reshape(h, w)}
    fit_i, inl_i, res_i, why_i = _align_side(run[: len(around_i)], stream, around_i, p, scale)
    fit_j, inl_j, res_j, why_j = _align_side(run[len(around_i):], stream, around_j, p, scale)
    loop.inliers, loop.residuals = (inl_i, inl_j), (res_i, res_j)
    if fit_i is None or fit_j is None:
        loop.reason = f"alignment failed around frame {loop.query if fit_i is None else loop.match}: {why_i or why_j}"
        return loop
    centre_i, centre_j = frames.index(loop.query), frames.index(loop.match)
    loop.overlap = min(_covisible(run[centre_i], run[centre_j], p.pixel_stride),
                       _covisible(run[centre_j], run[centre_i], p.pixel_stride))
    loop.measurement = fit_j.transform @ sim3.inverse(fit_i.transform)
    for side, inl, res in ((loop.query, inl_i, res_i), (loop.match, inl_j, res_j)):
        if inl < p.min_inlier_ratio:
            loop.reason = f"inlier ratio {inl:.3f} < {p.min_inlier_ratio} around frame {side}"
            return loop
        if res > p.max_residual:
            loop.reason = f"median residual {res:.4f} > {p.max_residual} (x scene scale) around frame {side}"
            return loop
    if loop.overlap < p.min_overlap:
        loop.reason = (f"frames {loop.query} and {loop.match} share {loop.overlap:.3f} of their view in the fresh "
                       f"run (< {p.min_overlap}): not the same place")
        return loop
    loop.accepted, loop.reason = True, "accepted"
    return loop


# An odometry edge over a frame whose track edge failed (the camera head's relative pose stands in for the
# alignment) is this many times less certain: the loops and the neighbouring edges then decide it.
FALLBACK_SIGMA_FACTOR = 10.0


def _fallback_frames(run_dir: Path) -> set[int]:
    """The frames whose track edge fell back (track/frames.parquet), empty without tracked cameras."""
    if not tracked(run_dir):
        return set()
    rows = pq.read_table(Path(run_dir) / TRACK_FRAMES, columns=["frame_index", "edge_ok"]).to_pylist()
    return {r["frame_index"] for r in rows if not r["edge_ok"]}


def _edges(keyframes: list[int], poses: np.ndarray, loops: list[Loop], p: RefineParams, scale: float,
           fallback: set[int] = frozenset()) -> list[Edge]:
    """Odometry and loop edges over the keyframes' camera-to-world poses `poses` (pose_graph.py); an odometry
    edge spanning a `fallback` frame FALLBACK_SIGMA_FACTOR times less certain."""
    node = {f: k for k, f in enumerate(keyframes)}
    odometry = Sigmas(math.radians(p.odometry_rotation_deg), p.odometry_translation * scale, p.odometry_scale)

    def sigma(k: int) -> np.ndarray:
        a, b = keyframes[k], keyframes[k + 1]
        factor = FALLBACK_SIGMA_FACTOR if any(f in fallback for f in range(a + 1, b + 1)) else 1.0
        return odometry.vector(math.sqrt((b - a) / 100.0)) * factor

    edges = [Edge(k, k + 1, np.linalg.inv(poses[k]) @ poses[k + 1], sigma(k), False)
             for k in range(len(keyframes) - 1)]
    closing = Sigmas(math.radians(p.loop_rotation_deg), p.loop_translation * scale, p.loop_scale).vector()
    for lp in loops:
        if lp.accepted:
            # C_j^-1 C_i = M with C = Q P^-1: Q_j^-1 Q_i = P_j^-1 M P_i, an edge from node j to node i.
            i, j = node[lp.query], node[lp.match]
            edges.append(Edge(j, i, np.linalg.inv(poses[j]) @ lp.measurement @ poses[i], closing, True))
    return edges


def frame_corrections(keyframes: list[int], nodes: np.ndarray, n: int) -> np.ndarray:
    """Every frame's Sim(3), interpolated between the keyframes around it."""
    out = np.empty((n, 4, 4))
    for k in range(len(keyframes) - 1):
        a, b = keyframes[k], keyframes[k + 1]
        for t in range(a, b):
            out[t] = nodes[k] if t == a else sim3.interpolate(nodes[k], nodes[k + 1], (t - a) / (b - a))
    out[keyframes[-1]] = nodes[-1]
    return out


def _loop_columns(loops: list[Loop], scale: float) -> dict[str, list]:
    cols: dict[str, list] = {name: [] for name in REFINE_LOOPS_SCHEMA.names}
    for lp in loops:
        m = lp.measurement if lp.measurement is not None else None
        s, r, t = sim3.parts(m) if m is not None else (math.nan, None, None)
        cols["query_frame"].append(lp.query)
        cols["match_frame"].append(lp.match)
        cols["similarity"].append(lp.similarity)
        cols["forced"].append(lp.forced)
        cols["accepted"].append(lp.accepted)
        cols["reason"].append(lp.reason)
        cols["inlier_ratio_query"].append(lp.inliers[0])
        cols["inlier_ratio_match"].append(lp.inliers[1])
        cols["residual_query"].append(lp.residuals[0])
        cols["residual_match"].append(lp.residuals[1])
        cols["overlap"].append(lp.overlap)
        cols["loop_rotation_deg"].append(math.degrees(np.linalg.norm(sim3.so3_log(r))) if r is not None else math.nan)
        cols["loop_translation"].append(float(np.linalg.norm(t)) / scale if t is not None else math.nan)
        cols["loop_scale"].append(s)
        cols["window_frames"].append(lp.window_frames)
    return cols


def _frame_columns(corrections: np.ndarray, cameras: np.ndarray, keyframes: list[int]) -> dict[str, list]:
    key = set(keyframes)
    cols: dict[str, list] = {name: [] for name in REFINE_FRAMES_SCHEMA.names}
    for t, (c, cam) in enumerate(zip(corrections, cameras)):
        s, r, tr = sim3.parts(c)
        cols["frame_index"].append(t)
        cols["keyframe"].append(t in key)
        cols["correction"].append(c.reshape(16).tolist())
        cols["correction_scale"].append(s)
        cols["correction_rotation_deg"].append(math.degrees(float(np.linalg.norm(sim3.so3_log(r)))))
        cols["correction_translation"].append(float(np.linalg.norm(tr)))
        cols["cam_from_world"].append(cam.reshape(16).tolist())
    return cols


def run_refine(ctx: StageContext, p: RefineParams, model_params, oracle_input: tuple | None = None) -> dict:
    p.validate()
    started = time.perf_counter()
    table = read_stream_table(ctx.run_dir, ["frame_index", "depth_median"])
    n = len(table)
    skip = p.wants(n)
    if skip:
        return {"skipped": skip}
    frames = table.column("frame_index").to_numpy()
    if not np.array_equal(frames, np.arange(n)):
        raise StageError(f"the stream's frames are not 0..{n - 1} in order; re-run the stream stage")
    try:
        descriptors = read_descriptors(ctx.run_dir)
    except FileNotFoundError:
        raise StageError("the stream has no retrieval descriptors (made by an older ghost-pipe): "
                         "re-run it (`ghost-pipe run JOB --force stream`) or set [refine] enabled = false") from None
    scale = scene_scale(table)
    if not np.isfinite(scale) or scale <= 0:
        raise StageError(f"the stream's scene scale (median depth) is {scale}: nothing to refine")
    keyframes = keyframes_of(n, p.keyframe_interval)
    loops = find_candidates(descriptors, keyframes, p)
    for a, b in parse_pairs(p.forced_pairs):
        if b >= n:
            raise StageError(f"[refine] forced_pairs: {a}-{b} is past the run's last frame ({n - 1})")
        snap = [min(keyframes, key=lambda k: (abs(k - f), k)) for f in (a, b)]
        if snap[0] != snap[1]:
            loops.append(Loop(snap[0], snap[1], math.nan, forced=True))
    threads = None
    if loops and model_params.predictor != "oracle" and model_params.threads:
        import torch
        # As the stream: the same CPU thread count gives the same bits (a resumed refine then writes the same bytes).
        threads = torch.get_num_threads()
        torch.set_num_threads(model_params.threads)
    try:
        return _refine(ctx, p, model_params, oracle_input, table, n, descriptors, scale, loops, keyframes, started)
    finally:
        if threads is not None:
            import torch
            torch.set_num_threads(threads)


def _refine(ctx: StageContext, p: RefineParams, model_params, oracle_input, table, n: int, descriptors,
            scale: float, loops: list[Loop], keyframes: list[int], started: float) -> dict:
    runner = _WindowRunner(ctx, model_params, oracle_input) if loops else None
    ctx.emit("refine_start", frames=n, keyframes=len(keyframes), candidates=len(loops))
    bar = ctx.progress(total=len(loops), desc="refine")
    window_steps = 0
    try:
        for k, loop in enumerate(loops):
            ctx.check_stop()
            measure_loop(loop, runner, ctx.run_dir, n, p, scale)
            window_steps += len(loop.window_frames)
            ctx.emit("refine_loop", query=loop.query, match=loop.match, accepted=loop.accepted, reason=loop.reason)
            bar.update(1)
            ctx.on_progress("refine", k + 1, len(loops))
    finally:
        bar.close()
    accepted = [lp for lp in loops if lp.accepted]
    # The cameras refine corrects: the track stage's when it made any (refine_outputs.py), else the stream's.
    base = load(ctx.run_dir, "track")
    base_cams = (base.cam_from_world if base is not None
                 else np.concatenate([np.load(f) for f in _camera_files(ctx.run_dir)]))
    # Camera-to-world poses, made exactly rigid (a model's rotations are orthonormal to float32).
    poses = np.stack([sim3.inverse(sim3.matrix(1.0, sim3.orthonormalize(c[:3, :3]), c[:3, 3]))
                      for c in base_cams[keyframes]])
    fallback = _fallback_frames(ctx.run_dir)
    edges = _edges(keyframes, poses, loops, p, scale, fallback)
    refined, record = optimise(poses, edges, p.max_iterations)
    graph = graph_record(keyframes, poses, edges, refined, record, p.max_iterations)
    nodes = np.stack([q @ sim3.inverse(pose) for q, pose in zip(refined, poses)])
    corrections = frame_corrections(keyframes, nodes, n)
    cameras = np.stack([sim3.correct_camera(cam, c) for cam, c in zip(base_cams, corrections)])
    if base is not None:
        # What refine writes takes the stream's world to the refined one (refine_outputs.py): tracking's first.
        corrections = np.stack([c @ t for c, t in zip(corrections, base.corrections)])
    spans_fallback = [any(f in fallback for f in range(keyframes[k] + 1, keyframes[k + 1] + 1))
                      for k in range(len(keyframes) - 1)]
    summary = {"frames": n, "cameras": "tracked" if base is not None else "head",
               "odometry_edges_fallback": sum(spans_fallback),
               "keyframes": len(keyframes), "candidates": len(loops), "loops_accepted": len(accepted),
               "loops_rejected": len(loops) - len(accepted), "scene_scale": scale, **record,
               "max_correction_rotation_deg": max(math.degrees(float(np.linalg.norm(sim3.so3_log(sim3.parts(c)[1]))))
                                                  for c in corrections),
               "max_correction_log_scale": max(abs(math.log(sim3.parts(c)[0])) for c in corrections)}
    _write(ctx, corrections, cameras, keyframes, loops, scale, summary, graph)
    return {**summary, "window_steps": window_steps, "throughput": throughput(started, frames=n)}


def _camera_files(run_dir: Path) -> list[Path]:
    from ghost_pipe.io.run_folder import STREAM_DIR, chunk_name
    from ghost_pipe.stages.stream_outputs import chunk_indices
    return [Path(run_dir) / STREAM_DIR / chunk_name(c) / "cam_from_world.npy" for c in chunk_indices(run_dir)]


def _write(ctx: StageContext, corrections: np.ndarray, cameras: np.ndarray, keyframes: list[int],
           loops: list[Loop], scale: float, summary: dict, graph: dict) -> None:
    final = ctx.path(REFINE_DIR)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        np.save(tmp / "corrections.npy", corrections)
        np.save(tmp / "cam_from_world.npy", cameras)
        meta = {"stage": "refine", "scene_scale": scale}
        pq.write_table(make_table(_frame_columns(corrections, cameras, keyframes), REFINE_FRAMES_SCHEMA, meta),
                       tmp / "frames.parquet", compression="zstd")
        pq.write_table(make_table(_loop_columns(loops, scale), REFINE_LOOPS_SCHEMA, meta),
                       tmp / "loops.parquet", compression="zstd")
        (tmp / "refine.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
        (tmp / "pose_graph.json").write_text(json.dumps(graph, indent=1, allow_nan=False) + "\n")
        commit_dir(tmp, final)
    except BaseException:
        # A full disk or an interrupt: no half-written folder left beside the run (the runner reports it).
        shutil.rmtree(tmp, ignore_errors=True)
        raise
