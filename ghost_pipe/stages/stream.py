"""Stream stage: decoded frames through StreamVGGT one step at a time, in chunks, resumable.

    stream/chunk-00000/depth.npy        [n, H, W]     camera z-depth (model units)
                       depth_conf.npy   [n, H, W]
                       points.npy       [n, H, W, 3]  world points (point head), world = frame 0's camera
                       points_conf.npy  [n, H, W]
                       cam_from_world.npy [n, 4, 4] float64, intrinsic.npy [n, 3, 3] float64 (pixels)
                       descriptor.npy   [n, 128] float32  retrieval descriptor (stages/retrieval.py: the
                                        patch tokens pooled; the oracle's: its image's), for refine's loops
    stream/parts/part-00000.parquet     one row per frame (schema: ghost_pipe.io.parquet_schemas)
    stream/retention/part-00000.parquet what each global layer retains after chunk 0, by source-frame bin
    stream/signals/part-00000.parquet   GHOST's per-frame signals (for any policy: what GHOST would use)
    snapshots/snap-00000/               the full streaming state after chunk 0 (ghost_pipe.io.snapshot)

Order per chunk: arrays (temporary folder, renamed), then its Parquet parts, then the snapshot. A snapshot
therefore implies its chunk's outputs; a kill anywhere leaves at most a chunk to recompute. Those writes run
on a background thread (io/background_writer.py), in that order, while the stepping thread computes the next
frames; each frame's outputs reach it as host copies (stages/host_frames.py: pinned buffers filled without a
sync on CUDA), and the state a snapshot saves is copied at the chunk's end, before the next step changes
it. Resume loads the newest valid snapshot made with the same stage key, deletes outputs of later chunks,
and continues; the model is deterministic and the state round-trips bit-exactly, so the outputs equal an
uninterrupted run's.
A checkpoint request (`ctx.checkpoint_requested`: SIGUSR1, a scheduler's warning before a preemption or a time
limit) saves the unfinished chunk's frames and state as a partial snapshot (stages/stream_partial.py) before
the stage stops, so that resume continues from the last finished frame instead of the chunk's start.
"""

from __future__ import annotations

import math
import os
import shutil
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow.parquet as pq
import torch

from ghost_pipe.datasets.calibration import unmap_intrinsics
from ghost_pipe.eviction.retention import retention_record
from ghost_pipe.eviction import policy_state
from ghost_pipe.eviction.signals import SignalTable, compute_frame_signals
from ghost_pipe.io.atomic import commit_dir
from ghost_pipe.io.background_writer import new_writer
from ghost_pipe.io import step_times
from ghost_pipe.io.npy_rows import NpyRowWriter
from ghost_pipe.io.resident_memory import resident_bytes
from ghost_pipe.io.parquet_schemas import (ORACLE_SCALE_UNITS, RETENTION_SCHEMA, SIGNALS_SCHEMA, SOURCE_MAP_COLUMNS,
                                           STREAM_SCHEMA, make_table, write_table_atomic)
from ghost_pipe.io.snapshot import latest_valid_snapshot, prune_snapshots, write_snapshot
from ghost_pipe.model.pose_encoding import rotation_to_quat
from ghost_pipe.stages.context import CheckpointStop, StageContext, StageError
from ghost_pipe.stages.camera_check import run_unusable_cameras
from ghost_pipe.io.run_folder import (FRAMES_TABLE, PART_DIRS, PARTS_DIR, RETENTION_DIR, SIGNALS_DIR, SNAPSHOT_DIR,
                                      STREAM_DIR, chunk_dir, chunk_name, is_temporary, part_name)
from ghost_pipe.stages.decoded_frames import load_frame
from ghost_pipe.stages.host_frames import HostFrame, HostFrames, StepTimer
from ghost_pipe.stages.params import check_choices, param
from ghost_pipe.stages.predictor import ModelParams, load_predictor
from ghost_pipe.stages.retrieval import DESCRIPTOR_DIM, token_descriptor
from ghost_pipe.stages.stream_outputs import DESCRIPTOR_ARRAY, FRAME_ARRAYS, POSE_ARRAYS
from ghost_pipe.stages.stream_partial import (PartialChunk, discard_partials, load_partial, partial_name, save_partial,
                                              take_partial)

RETENTION_BINS = 64
MIN_RECORDED_FRAMES = 8     # sessions shorter than this leave no step-time record (one-off costs dominate)


@dataclass(frozen=True)
class StreamParams:
    chunk_size: int = param(256, "frames per chunk: each chunk writes its arrays, its Parquet parts and a "
                                 "snapshot (resume starts there)")
    policy: str = param("full", "eviction policy of the KV cache (full keeps everything; the eviction "
                                "registry's names)")
    budget: int = param(0, "total KV positions over all global layers (B_total); 0 with policy full")
    allocation: str = param(
        "", "how the budget is split over layers: uniform, cosine, dynamic (keysim), a profile path; "
            "\"\" = the policy's default")
    # Camera-head cache: anchor + newest N frames; 0 keeps all (the official code). The default changes nothing
    # up to 2,048 frames and bounds longer runs (256 KiB a frame for vggt-1b: 2.3 GiB at 9,545 frames unbounded);
    # its measured cost on a 3,000-frame run: eviction/profiles/camera_cache_cost.json (bench_camera_cache.py).
    camera_frames: int = param(2048, "camera-head cache: the anchor + the newest N frames; 0 keeps all "
                                     "(the official code)")
    policy_params: dict = param({}, "[stream.policy_params]: extra keyword arguments of the policy (weights, tau)")
    array_dtype: Literal["float32", "float16"] = param(
        "float32", "the per-frame maps on disk: float32 (exact) or float16 (half the disk)")
    keep_snapshots: int = param(2, "snapshots kept in snapshots/ (the newest), for resume")

    def validate(self) -> None:
        from ghost_pipe.eviction import policy_names
        check_choices(self, "stream")
        if self.policy not in policy_names():
            raise ValueError(f"[stream] policy {self.policy!r} is unknown; known: {', '.join(policy_names())}")
        if self.policy == "full" and self.policy_params:
            raise ValueError("[stream.policy_params] given, but policy \"full\" takes no parameters")
        if self.camera_frames < 0:
            raise ValueError("[stream] camera_frames must be >= 0 (0 keeps every frame)")
        if self.policy != "full" and self.budget <= 0:
            raise ValueError(f"[stream] policy {self.policy!r} needs a budget > 0 (KV positions)")
        if self.chunk_size < 1 or self.keep_snapshots < 1:
            raise ValueError("[stream] chunk_size and keep_snapshots must be >= 1")


def state_kwargs(p: StreamParams, image_size: tuple[int, int] | None = None) -> dict:
    """`ghost_pipe.eviction.policy_state` keyword arguments for the job's eviction settings (none: the full cache)."""
    kwargs: dict[str, Any] = {}
    if p.policy != "full":
        kwargs.update(policy=p.policy, budget=p.budget, allocation=p.allocation or None, **p.policy_params)
    if p.camera_frames:
        kwargs["camera_cache"] = p.camera_frames
    if kwargs and image_size is not None:
        kwargs["image_size"] = image_size
    return kwargs


def stream_state(model, p: StreamParams, image_size: tuple[int, int] | None = None):
    """A fresh streaming state with the job's eviction settings."""
    if not model.has_kv_cache:
        return model.new_state()          # the oracle: no cache, nothing to bind (its spec requires "full")
    kwargs = state_kwargs(p, image_size)
    try:
        return policy_state(model, **kwargs)
    except TypeError as exc:
        raise StageError(f"eviction policy {p.policy!r} with {dict(p.policy_params)} is not available "
                         f"in this build ({exc})") from None
    except ValueError as exc:
        raise StageError(f"eviction settings rejected: {exc}") from None


def _mib(n: int | None) -> float | None:
    return None if n is None else round(n / 2**20, 1)


def _kv_tokens(state) -> int:
    layers = getattr(getattr(state, "cache", None), "layers", None)
    if layers is None:
        return -1
    return int(sum(getattr(layer, "length", 0) for layer in layers))


def _chunk_complete(stream_dir: Path, index: int) -> bool:
    cdir = stream_dir / chunk_name(index)
    return (all((cdir / f"{name}.npy").is_file() for name in FRAME_ARRAYS + POSE_ARRAYS + (DESCRIPTOR_ARRAY,))
            and all((stream_dir / sub / part_name(index)).is_file() for sub in PART_DIRS))


def _clear_after(stream_dir: Path, last_kept: int) -> None:
    """Delete chunk folders and parts of chunks > last_kept, and temporary leftovers of killed writes."""
    if not stream_dir.is_dir():
        return
    for child in list(stream_dir.iterdir()):
        if is_temporary(child.name):
            shutil.rmtree(child, ignore_errors=True) if child.is_dir() else child.unlink()
        elif child.name.startswith("chunk-") and int(child.name[6:]) > last_kept:
            shutil.rmtree(child)
    for sub in PART_DIRS:
        parts = stream_dir / sub
        if not parts.is_dir():
            continue
        for child in list(parts.iterdir()):
            if child.name.startswith("."):
                child.unlink()
            elif child.name.startswith("part-") and int(child.name[5:10]) > last_kept:
                child.unlink()


def _policy_signals(state, out):
    """The frame's signals as the ghost policy stored them (FrameSignals), or None for a policy without a
    signal table (the writer then computes them from the host copies)."""
    table = state.signals
    if isinstance(table, SignalTable) and out.frame_index in table:
        return table[out.frame_index]
    return None


def _signal_row(frame, prev_pose_enc: torch.Tensor | None) -> dict:
    """A HostFrame's GHOST signals as a row of SIGNALS_SCHEMA: those the ghost policy stored, else computed by
    the same function from the same outputs (a pure function of them and the previous frame's pose)."""
    sig = frame.signals
    if sig is None:
        computed = compute_frame_signals(frame, prev_pose_enc)
        sig = {"s_cam": computed.s_cam, "s_geo": computed.s_geo, "s_sal": computed.s_sal,
               "conf_depth": computed.conf_depth, "conf_points": computed.conf_points}
    H, W = frame.depth.shape
    return {"frame_index": frame.frame_index, "s_cam": sig["s_cam"], "s_geo": sig["s_geo"],
            "grid_h": H // frame.patch_size, "grid_w": W // frame.patch_size,
            **{name: sig[name].float().tolist() for name in ("s_sal", "conf_depth", "conf_points")}}


def _last_pose_enc(stream_dir: Path, chunk: int) -> torch.Tensor:
    """pose_enc of the last frame of `chunk` (stored exactly: float32), for the next frame's s_cam on resume."""
    rows = pq.read_table(stream_dir / Path(PARTS_DIR).name / part_name(chunk), columns=["frame_index", "pose_enc"])
    last = rows.sort_by("frame_index").column("pose_enc")[-1].as_py()
    return torch.tensor(last, dtype=torch.float32)


def source_intrinsics(K: torch.Tensor, frame: dict) -> dict:
    """Model-resolution intrinsics K taken to the whole source frame through the inverse of frames.parquet's
    src_* pixel map (datasets/calibration.unmap_intrinsics: the crop or pad undone)."""
    src = unmap_intrinsics(K.double().cpu().numpy(), *(frame[k] for k in SOURCE_MAP_COLUMNS))
    return {"fx_src_px": float(src[0, 0]), "fy_src_px": float(src[1, 1]),
            "cx_src_px": float(src[0, 2]), "cy_src_px": float(src[1, 2]),
            "src_width_px": frame["orig_width_px"], "src_height_px": frame["orig_height_px"]}


def _frame_row(out, frame: dict, chunk: int, row: int, step_ms: float, kv_bytes: int, kv_tokens: int) -> dict:
    ext = out.extrinsic.detach().double().cpu()
    cam_from_world = torch.eye(4, dtype=torch.float64)
    cam_from_world[:3, :4] = ext
    rot, trans = cam_from_world[:3, :3], cam_from_world[:3, 3]
    # The exact inverse: the predicted rotation is orthonormal only to float32 precision, so R^T is not.
    world_from_cam = torch.linalg.inv(cam_from_world)
    qx, qy, qz, qw = rotation_to_quat(rot).tolist()
    K = out.intrinsic.detach().double().cpu()
    depth = out.depth.detach().float().cpu().numpy()
    depth_conf = out.depth_conf.detach().float().cpu().numpy()
    pconf = out.points_conf.detach().float().cpu().numpy()
    p10, p50, p90 = np.percentile(pconf, [10, 50, 90])
    return {
        "frame_index": frame["frame_index"], "source_frame_index": frame["source_frame_index"],
        "timestamp_s": frame["timestamp_s"], "chunk_index": chunk, "row_in_chunk": row,
        "arrays_dir": chunk_dir(chunk),
        "cam_from_world_qw": qw, "cam_from_world_qx": qx, "cam_from_world_qy": qy, "cam_from_world_qz": qz,
        "cam_from_world_tx": float(trans[0]), "cam_from_world_ty": float(trans[1]), "cam_from_world_tz": float(trans[2]),
        "cam_from_world": cam_from_world.reshape(16).tolist(), "world_from_cam": world_from_cam.reshape(16).tolist(),
        "fx_px": float(K[0, 0]), "fy_px": float(K[1, 1]), "cx_px": float(K[0, 2]), "cy_px": float(K[1, 2]),
        "width_px": frame["width_px"], "height_px": frame["height_px"],
        **source_intrinsics(K, frame),
        "pose_enc": out.pose_enc.detach().float().cpu().tolist(),
        "depth_min": float(depth.min()), "depth_median": float(np.median(depth)), "depth_max": float(depth.max()),
        "depth_conf_median": float(np.median(depth_conf)),
        "points_conf_mean": float(pconf.mean()), "points_conf_median": float(p50),
        "points_conf_p10": float(p10), "points_conf_p90": float(p90),
        "kv_bytes": kv_bytes, "kv_tokens": kv_tokens, "step_ms": step_ms,
    }


def run_stream(ctx: StageContext, m: ModelParams, p: StreamParams, stage_key: str,
               table_meta: dict[str, Any] | None = None, oracle_input: tuple | None = None,
               write_queue: int | None = None) -> dict:
    """Stream every decoded frame; resumes from the newest valid snapshot made with `stage_key`.
    oracle_input: (input path, input kind, DecodeParams), read when `m.predictor` is "oracle".
    write_queue: tasks the background writer may hold before the stepping thread waits for it; 0 writes in
    the stepping thread (no overlap: the outputs are the same bytes either way); None: `default_write_queue`."""
    if p.chunk_size < 1:
        raise StageError(f"[stream] chunk_size must be >= 1, got {p.chunk_size}")
    dtype = {"float32": np.float32, "float16": np.float16}.get(p.array_dtype)
    if dtype is None:
        raise StageError(f"[stream] array_dtype must be float32 or float16, got {p.array_dtype!r}")
    frames = pq.read_table(ctx.path(FRAMES_TABLE)).to_pylist()
    threads = torch.get_num_threads()
    if m.threads:
        torch.set_num_threads(m.threads)
    try:
        return _StreamRun(ctx, m, p, stage_key, frames, dtype, oracle_input, write_queue).run(table_meta or {})
    finally:
        torch.set_num_threads(threads)


# Past this many parameters a CPU step is compute-bound and uses every core (bench_roofline.py: vggt-1b's
# 1.19 B at 518x392 is 3.1 TFLOP a step); `threads = 0` then keeps torch's default without a probe step.
LARGE_MODEL_PARAMETERS = 100_000_000


def default_write_queue(device) -> int:
    """4 (writes on the background thread) unless the steps run on the CPU with a torch thread on every core
    the process may use: then 0. Measured (tests/benchmarks/README.md, bench_stream_writer.py): with a core
    left free the writer takes 5 % off the stream, with none its thread slows torch's threads by more than it
    saves."""
    if torch.device(device).type != "cpu":
        return 4
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 4 if torch.get_num_threads() < cores else 0


class _StreamRun:
    """One session of the stream stage: resume (`_resume`), then per chunk the frames through the model
    (`_stream_chunk`), with the chunk's arrays, its Parquet parts (`_write_parts`) and its snapshot written by
    the background writer (io/background_writer.py) while the next frames compute.

    Threads: the stepping thread owns the model and the state; the writer thread owns the chunk's output files
    and rows (`_ChunkOutputs`), `prev_pose_enc` and `step_total`, which the stepping thread reads only after a
    `drain`. Events are emitted by the stepping thread alone (`_flush_events`), in the order the writer made them."""

    def __init__(self, ctx: StageContext, m: ModelParams, p: StreamParams, stage_key: str, frames: list[dict],
                 dtype, oracle_input: tuple | None, write_queue: int | None = None) -> None:
        self.ctx, self.m, self.p, self.stage_key, self.frames, self.dtype = ctx, m, p, stage_key, frames, dtype
        self.n = len(frames)
        self.n_chunks = math.ceil(self.n / p.chunk_size)
        self.size = (frames[0]["height_px"], frames[0]["width_px"])
        self.stream_dir, self.snap_dir = ctx.path(STREAM_DIR), ctx.path(SNAPSHOT_DIR)
        self.model = load_predictor(ctx.run_dir, m, oracle_input)
        self.state = stream_state(self.model, p, self.size)
        self.prev_pose_enc: torch.Tensor | None = None
        self.partial: PartialChunk | None = None      # the first chunk's frames a partial snapshot holds
        self.step_total = 0.0
        # Tasks the writer may hold (0: write in the stepping thread); None: chosen for the model's device.
        self.write_queue = default_write_queue(self.model.device) if write_queue is None else write_queue
        self.writer = None
        self.host: HostFrames | None = None
        self._events: deque[tuple[str, dict]] = deque()
        self._snapshot_queued = threading.Event()     # a state copy waits in the writer's queue
        self._stepping_thread = threading.current_thread()
        self._cleaning_up = False

    # ---- resume ------------------------------------------------------------------------------------------
    def _accept(self, meta: dict) -> str | None:
        if meta.get("stage_key") != self.stage_key:
            return "made with other inputs or parameters"
        c = meta.get("chunk_index", -1)
        if meta.get("frames_done") != min((c + 1) * self.p.chunk_size, self.n):
            return "frame count does not match the chunking"
        if not all(_chunk_complete(self.stream_dir, i) for i in range(c + 1)):
            return "outputs of its chunks are missing"
        return None

    def _skip_snapshot(self, path: Path, reason: str) -> None:
        self.ctx.warn(f"snapshot {path.name} not used: {reason}")
        self.ctx.emit("snapshot_skipped", snapshot=path.name, reason=reason)

    def _resume(self) -> int:
        """Load the newest usable snapshot into the state; clear what came after it. Returns the first chunk
        to compute (0: a fresh start, every earlier output removed)."""
        found = latest_valid_snapshot(self.snap_dir, accept=self._accept, warn=self._skip_snapshot)
        start_chunk = 0
        if found is not None:
            index, sd, meta = found
            try:
                self.state.load_state_dict(sd)
            except Exception as exc:  # noqa: BLE001 - a state from another model/preset: start over
                self._skip_snapshot(self.snap_dir / f"snap-{index:05d}", f"does not load into this model ({exc})")
                found = None
                self.state = stream_state(self.model, self.p, self.size)
            else:
                start_chunk = index + 1
                self.ctx.emit("resume", from_snapshot=f"snap-{index:05d}", frames_done=meta["frames_done"])
        if found is None:       # a fresh start: every earlier output goes, but for chunk 0's partial snapshot
            for folder in (self.stream_dir, self.snap_dir):
                for child in list(folder.iterdir()) if folder.is_dir() else []:
                    if child.name != partial_name(0):
                        shutil.rmtree(child) if child.is_dir() else child.unlink()
        _clear_after(self.stream_dir, start_chunk - 1)
        prune_snapshots(self.snap_dir, keep=self.p.keep_snapshots, above=start_chunk - 1)
        for sub in PART_DIRS:
            (self.stream_dir / sub).mkdir(parents=True, exist_ok=True)
        if start_chunk:
            self.prev_pose_enc = _last_pose_enc(self.stream_dir, start_chunk - 1)
        if start_chunk < self.n_chunks:
            self._resume_partial(start_chunk, found[1] if found is not None else None)
        return start_chunk

    def _resume_partial(self, c: int, full_state: dict | None) -> None:
        """Continue chunk `c` from its partial snapshot, when it has a usable one."""
        chunk_rows = len(self.frames[c * self.p.chunk_size: (c + 1) * self.p.chunk_size])
        partial = load_partial(self.stream_dir, self.snap_dir, c, self.stage_key, chunk_rows, self._skip_snapshot)
        if partial is None:
            return
        try:
            self.state.load_state_dict(partial.state)
        except Exception as exc:  # noqa: BLE001 - as for a full snapshot: not this model's; use the full one
            self._skip_snapshot(self.snap_dir / partial_name(c), f"does not load into this model ({exc})")
            discard_partials(self.stream_dir, self.snap_dir)
            self.state = stream_state(self.model, self.p, self.size)
            if full_state is not None:
                self.state.load_state_dict(full_state)
            return
        self.partial = partial
        self.prev_pose_enc = torch.tensor(partial.rows[-1]["pose_enc"], dtype=torch.float32)
        self.ctx.emit("resume", from_snapshot=partial_name(c), partial=True,
                      frames_done=c * self.p.chunk_size + partial.count)

    # ---- one chunk -----------------------------------------------------------------------------------------
    def _stream_chunk(self, c: int, bar, done: int) -> "_ChunkOutputs":
        """Frames of chunk `c` through the model, each frame's writes handed to the writer; the chunk's commit
        as stream/chunk-c/ queued after them. Returns the chunk's outputs (complete once the writer drains)."""
        ctx, state, model = self.ctx, self.state, self.model
        height, width = self.size
        chunk_frames = self.frames[c * self.p.chunk_size: (c + 1) * self.p.chunk_size]
        partial, self.partial = (self.partial if self.partial and self.partial.chunk == c else None), None
        outputs = _ChunkOutputs(self, c, chunk_frames, partial)
        self.writer.submit(outputs.open)
        try:
            for r in range(outputs.start, outputs.k):
                frame = chunk_frames[r]
                request = ctx.checkpoint_requested()
                if request:
                    ctx.emit("checkpoint_request", stage="stream", frame=done + r, **request)
                    self._drain()
                    if r:
                        self._save_partial(outputs, done)
                    raise CheckpointStop()     # at a chunk's start the last full snapshot holds it all
                ctx.check_stop()
                image = load_frame(ctx.path(frame["image_path"]))
                if tuple(image.shape[1:]) != (height, width):
                    raise StageError(f"{frame['image_path']}: size {tuple(image.shape[1:])} != {(height, width)}")
                own_descriptor = getattr(model, "retrieval_descriptor", None)     # the oracle's: from the image
                descriptor = own_descriptor(image) if own_descriptor is not None else None
                image = self.host.upload(image)
                timer = StepTimer(model.device)
                out = model.step(image, state)
                timer.stop()
                # Host-side figures of the state after the step (lengths and byte counts: no device sync).
                live = {"kv_bytes": state.kv_bytes(), "kv_tokens": _kv_tokens(state),
                        "camera_kv_bytes": state.camera_cache.nbytes, "kv_alloc_bytes": state.kv_alloc_bytes(),
                        "kv_layer_tokens": [layer.length for layer in state.cache.layers],
                        "descriptor": descriptor}
                host = self.host.take(out, _policy_signals(state, out))
                self.writer.submit(outputs.write_frame, host, r, timer, live)
                self._flush_events()
                bar.update(1)
                kv_mib = live["kv_bytes"] / 2**20
                bar.set_postfix_str(f"KV {kv_mib:,.1f} MiB, {live['kv_tokens']:,} tokens", refresh=False)
                ctx.on_progress("stream", done + r + 1, self.n, kv_mib=round(kv_mib, 2), kv_tokens=live["kv_tokens"])
            self.writer.submit(outputs.commit)
        except BaseException:
            self._drain(raise_errors=False)
            outputs.abort()
            raise
        return outputs

    def _save_partial(self, outputs: "_ChunkOutputs", done: int) -> None:
        """After a drain: the chunk's finished frames and the state after them as a partial snapshot."""
        t0 = time.perf_counter()
        c, count = outputs.c, len(outputs.rows)
        for writer in outputs.arrays.values():
            writer.suspend()
        snap = save_partial(self.stream_dir, self.snap_dir, c, outputs.tmp, outputs.rows, outputs.signal_rows,
                            *outputs.poses, self.state.state_dict(),
                            {"stage_key": self.stage_key, "frames_done": done + count})
        outputs.arrays.clear()
        frames_bytes = sum(f.stat().st_size for f in (self.stream_dir / partial_name(c)).iterdir())
        self.ctx.emit("snapshot", snapshot=snap.name, chunk=c, partial=True, frames_done=done + count,
                      bytes=sum(f.stat().st_size for f in snap.iterdir()) + frames_bytes,
                      write_s=round(time.perf_counter() - t0, 4), kv_bytes=self.state.kv_bytes())

    def _write_parts(self, outputs: "_ChunkOutputs", retention: dict, signals_source: str, meta: dict[str, Any],
                     t_chunk: float, done: int) -> None:
        """(Writer thread) the chunk's three Parquet parts: stream rows, retention, signals."""
        c, rows = outputs.c, outputs.rows
        columns = {name: [row[name] for row in rows] for name in STREAM_SCHEMA.names}
        write_table_atomic(make_table(columns, STREAM_SCHEMA, {**meta, "chunk_index": c}),
                           self.ctx.path(PARTS_DIR, part_name(c)))
        write_table_atomic(make_table(retention, RETENTION_SCHEMA,
                                      {**meta, "chunk_index": c, "num_bins": RETENTION_BINS}),
                           self.ctx.path(RETENTION_DIR, part_name(c)))
        columns = {name: [row[name] for row in outputs.signal_rows] for name in SIGNALS_SCHEMA.names}
        write_table_atomic(make_table(columns, SIGNALS_SCHEMA,
                                      {**meta, "chunk_index": c, "signals_source": signals_source}),
                           self.ctx.path(SIGNALS_DIR, part_name(c)))
        self._event("chunk_done", chunk=c, frames_done=done, frames_total=self.n,
                    seconds=round(time.perf_counter() - t_chunk, 4), rss_mib=_mib(resident_bytes()))

    def _snapshot(self, c: int, done: int, state_dict: dict, kv: dict, t_chunk: float) -> None:
        """(Writer thread) the state after chunk `c`, taken by the stepping thread (`state_dict()` copies)."""
        t_snap = time.perf_counter()
        snap = write_snapshot(self.snap_dir, c, state_dict,
                              {"stage_key": self.stage_key, "chunk_index": c, "frames_done": done})
        snap_s = time.perf_counter() - t_snap
        prune_snapshots(self.snap_dir, keep=self.p.keep_snapshots)
        snap_bytes = sum(f.stat().st_size for f in snap.iterdir())
        self._snapshot_queued.clear()
        self._event("snapshot", snapshot=snap.name, chunk=c, frames_done=done, bytes=snap_bytes,
                    write_s=round(snap_s, 4), chunk_s=round(t_snap - t_chunk, 4), **kv)

    def _end_chunk(self, outputs: "_ChunkOutputs", meta: dict[str, Any], t_chunk: float, done: int) -> None:
        """Queue the chunk's parts and snapshot behind its commit. What depends on the state (the retention
        record, the state itself) is taken now, before the next step changes it."""
        # A pure function of the state after the chunk: a resumed run writes the same bytes.
        retention = retention_record(self.state, RETENTION_BINS)
        source = "policy" if isinstance(self.state.signals, SignalTable) else "computed (not used by this policy)"
        self.writer.submit(self._write_parts, outputs, retention, source, meta, t_chunk, done)
        kv = {"kv_bytes": self.state.kv_bytes(), "kv_alloc_bytes": self.state.kv_alloc_bytes()}
        if self._snapshot_queued.is_set():
            self._drain()       # one state copy in flight at most (short chunks could queue several)
        self._snapshot_queued.set()
        self.writer.submit(self._snapshot, outputs.c, done, self.state.state_dict(), kv, t_chunk)

    # ---- events and the writer -------------------------------------------------------------------------------
    def _event(self, event: str, **fields: Any) -> None:
        """An event of a writer task: emitted by the stepping thread (ctx.emit talks to the runner over one
        pipe, which two threads must not share), and the task waits until it is. Events keep their meaning
        for whoever reads them, or kills the run at one (GHOST_PIPE_FAULT): `chunk_done` is written before its
        snapshot is."""
        if threading.current_thread() is self._stepping_thread:
            self.ctx.emit(event, **fields)
            return
        emitted = threading.Event()
        self._events.append((event, fields, emitted))
        emitted.wait()

    def _flush_events(self) -> None:
        """(Stepping thread) emit the events writer tasks handed over: between steps, and while it waits for
        the writer. After a failure (`cleaning_up`), errors of the emit are dropped so the writer can finish."""
        while self._events:
            event, fields, emitted = self._events.popleft()
            try:
                self.ctx.emit(event, **fields)
            except BaseException:
                if not self._cleaning_up:
                    raise
            finally:
                emitted.set()

    def _drain(self, raise_errors: bool = True) -> None:
        """Wait for the writer's queued tasks (emitting their events meanwhile)."""
        if not raise_errors:
            self._cleaning_up = True
        try:
            self.writer.drain()
        except BaseException:
            if raise_errors:
                raise
        finally:
            self._flush_events()

    # ---- the session -----------------------------------------------------------------------------------------
    def _choose_cpu_threads(self) -> None:
        """`[model] threads = 0` on a CPU: the faster of one thread and torch's default for this model and
        frame size on this machine (stages/cpu_threads.py), set for the session and said in an event."""
        if self.m.threads or self.m.predictor != "model" or self.model.device.type != "cpu" or not self.n:
            return
        if sum(t.numel() for t in self.model.parameters()) > LARGE_MODEL_PARAMETERS:
            return                  # compute-bound (vggt-1b: 3 TFLOP a step): torch's default, no probe step
        from ghost_pipe.stages.cpu_threads import choose_threads
        shape = {"preset": self.m.preset, "height": self.size[0], "width": self.size[1],
                 "compute_dtype": self.model.compute_dtype}
        image: list[torch.Tensor] = []           # the first frame, read only when a probe runs (not when cached)

        def step() -> None:                      # a throwaway state: the run's own is untouched
            if not image:
                image.append(load_frame(self.ctx.path(self.frames[0]["image_path"])))    # on the CPU: no upload
            self.model.step(image[0], stream_state(self.model, self.p, self.size))

        choice = choose_threads(shape, step)
        torch.set_num_threads(choice["threads"])
        self.ctx.emit("cpu_threads", threads=choice["threads"], how=choice["how"], seconds=choice["seconds"])

    def run(self, table_meta: dict[str, Any]) -> dict:
        m, p, n, ctx = self.m, self.p, self.n, self.ctx
        start_chunk = self._resume()
        self._choose_cpu_threads()
        device = str(self.model.device)
        meta = {"model_preset": m.preset, "policy": p.policy, "budget": p.budget,
                "allocation": p.allocation or "default", "camera_frames": p.camera_frames,
                "device": device, "array_dtype": p.array_dtype, "cpu_threads": torch.get_num_threads(),
                "compute_dtype": self.model.compute_dtype,
                # The oracle streams the input's ground truth: its geometry is in metres, not the model's units.
                **({"predictor": "oracle", "scale_units": ORACLE_SCALE_UNITS} if m.predictor == "oracle" else {}),
                **table_meta}
        done = start_chunk * p.chunk_size
        carried = self.partial.count if self.partial else 0     # frames an earlier session did in this chunk
        session_start = time.perf_counter()
        bar = ctx.progress(total=n, desc="stream", initial=done + carried)
        self.writer = new_writer(self.write_queue, name="stream-writer", on_wait=self._flush_events)
        self.host = HostFrames(self.model.device, slots=self.write_queue + 2, check=self._writer_check)
        try:
            for c in range(start_chunk, self.n_chunks):
                t_chunk = time.perf_counter()
                outputs = self._stream_chunk(c, bar, done)
                done += outputs.k
                self._end_chunk(outputs, meta, t_chunk, done)
            self._drain()
        finally:
            self._drain(raise_errors=False)
            self.writer.close()
            bar.close()
        session_frames = done - start_chunk * p.chunk_size - carried
        elapsed = time.perf_counter() - session_start
        if m.predictor == "model" and session_frames >= MIN_RECORDED_FRAMES and self.step_total > 0:
            # What a step cost here, for `plan`'s ETA of the next job of this shape (io/step_times.py).
            step_times.record({"cpu": step_times.cpu_model(), "device": device.split(":")[0], "preset": m.preset,
                               "height": self.size[0], "width": self.size[1], "policy": p.policy,
                               "budget": p.budget, "threads": torch.get_num_threads(),
                               "compute_dtype": self.model.compute_dtype},
                              self.step_total / session_frames, session_frames)
        # With known intrinsics (stages/intrinsics.py) only the predicted poses matter downstream.
        bad = sorted(run_unusable_cameras(ctx.run_dir, upto="stream"))     # the one rule (camera_check.py)
        if bad:
            # Said where it first appears; fuse drops such points, and exports that carry cameras refuse them.
            from ghost_pipe.model.builtin import builtin_weights_run
            # The likely cause, for the weights that ran: the built-in demo model's field of view is known to
            # collapse on some frames of a long stream (README, "The built-in demo model").
            cause = ("the built-in demo model's field of view collapses on some frames"
                     if builtin_weights_run(m.preset, m.checkpoint) is not None
                     else "wrong checkpoint, or untrained weights?")
            # The track stage next puts its own cameras and intrinsics in their place when it tracks (the
            # default); only a run that keeps the camera head's carries them into the exports.
            ctx.warn(f"{len(bad)} of {n} frames have an unusable camera-head camera (first: frame {bad[0]}; "
                     f"{cause}): the track stage's cameras replace them; where it keeps the head's, exports with "
                     "cameras refuse them unless --skip-bad-frames")
            ctx.emit("unusable_cameras", frames=len(bad), first_frames=bad[:10], cause=cause)
        return {"frames": n, "chunks": self.n_chunks, "resumed_from_chunk": start_chunk if start_chunk else None,
                "unusable_camera_frames": len(bad),
                "frames_this_session": session_frames,
                "session_fps": round(session_frames / elapsed, 3) if elapsed > 0 and session_frames else None,
                "model_fps": round(session_frames / self.step_total, 3) if self.step_total > 0 else None,
                "write_queue": self.write_queue,
                "kv_bytes_final": self.state.kv_bytes(), "device": device,
                "height": self.size[0], "width": self.size[1]}

    def _writer_check(self) -> None:
        """(Stepping thread, waiting for a host slot) emit handed-over events; raise the writer's error."""
        self._flush_events()
        if self.writer.failed:
            self.writer.drain()


class _ChunkOutputs:
    """Chunk `c`'s outputs as the writer thread makes them: its temporary folder and map files, its poses,
    stream rows and signal rows. Every method but `abort` runs on the writer thread."""

    def __init__(self, run: _StreamRun, c: int, frames: list[dict], partial: PartialChunk | None) -> None:
        self.run, self.c, self.frames, self.partial = run, c, frames, partial
        self.k = len(frames)
        self.start = partial.count if partial else 0
        self.tmp = run.stream_dir / f".{chunk_name(c)}.tmp-{os.getpid()}"
        self.poses = np.zeros((self.k, 4, 4)), np.zeros((self.k, 3, 3))
        self.rows: list[dict] = list(partial.rows) if partial else []
        self.signal_rows: list[dict] = list(partial.signal_rows) if partial else []
        self.arrays: dict[str, NpyRowWriter] = {}

    def open(self) -> None:
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        if self.partial:
            # The partial snapshot's frames become this chunk's first rows; a kill from here on resumes from
            # the full snapshot instead.
            take_partial(self.partial, self.run.snap_dir, self.tmp)
            self.poses[0][:self.start], self.poses[1][:self.start] = self.partial.cam_from_world, self.partial.intrinsic
        else:
            self.tmp.mkdir()
        height, width = self.run.size
        shapes = {"depth": (height, width), "depth_conf": (height, width),
                  "points": (height, width, 3), "points_conf": (height, width)}
        # Rows appended with plain writes: a chunk never needs to fit in RAM, and a full disk is an
        # OSError (ENOSPC) the runner reports, not the SIGBUS a memory-mapped store would raise.
        self.arrays = {name: NpyRowWriter(self.tmp / f"{name}.npy", self.run.dtype, self.k, shape, written=self.start)
                       for name, shape in shapes.items()}
        # float32 whatever array_dtype is: 512 bytes a frame, and cosine similarities want the precision.
        self.arrays[DESCRIPTOR_ARRAY] = NpyRowWriter(self.tmp / f"{DESCRIPTOR_ARRAY}.npy", np.float32, self.k,
                                                     (DESCRIPTOR_DIM,), written=self.start)

    def write_frame(self, host: HostFrame, r: int, timer: StepTimer, live: dict) -> None:
        run = self.run
        try:
            host.ready()
            step_ms = timer.milliseconds()
            run.step_total += step_ms / 1000.0
            for name in FRAME_ARRAYS:
                self.arrays[name].write(getattr(host, name).float().numpy())
            descriptor = live["descriptor"]
            self.arrays[DESCRIPTOR_ARRAY].write(token_descriptor(host.patch_tokens) if descriptor is None
                                                else descriptor)
            row = _frame_row(host, self.frames[r], self.c, r, step_ms, live["kv_bytes"], live["kv_tokens"])
            row.update(camera_kv_bytes=live["camera_kv_bytes"], kv_alloc_bytes=live["kv_alloc_bytes"],
                       kv_layer_tokens=live["kv_layer_tokens"])
            self.signal_rows.append(_signal_row(host, run.prev_pose_enc))
            run.prev_pose_enc = host.pose_enc.float().clone()
            self.poses[0][r] = np.asarray(row["cam_from_world"]).reshape(4, 4)
            self.poses[1][r] = host.intrinsic.double().numpy()
            self.rows.append(row)
        finally:
            run.host.give_back(host)

    def commit(self) -> None:
        for writer in self.arrays.values():
            writer.close()
        self.arrays.clear()
        np.save(self.tmp / "cam_from_world.npy", self.poses[0])
        np.save(self.tmp / "intrinsic.npy", self.poses[1])
        commit_dir(self.tmp, self.run.stream_dir / chunk_name(self.c))

    def abort(self) -> None:
        """(Stepping thread, after a drain) close the map files and delete the unfinished chunk's folder."""
        for writer in self.arrays.values():
            writer.abort()
        self.arrays.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)
