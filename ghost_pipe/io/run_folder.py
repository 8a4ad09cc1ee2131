"""The run folder's layout: every file and folder name a job writes, defined once.

    <root>/<job>/job.toml               the resolved spec (`ghost-pipe resume` reads it)
                 events.jsonl           one JSON event per line, appended
                 state.json             state, stage, error (jobs/state.py); cancel.request asks a run to stop
                 lock, lock.json        the OS lock and its heartbeat (jobs/lock.py)
                 manifests/<stage>.json what a finished stage wrote, with its key (jobs/runner.py)
                 frames/frames.parquet  decoded frames (PNG beside it)
                 stream/chunk-00000/    per-frame arrays of chunk 0 (.npy)
                 stream/parts|retention|signals/part-00000.parquet
                 snapshots/snap-00000/  the streaming state after chunk 0
                 track/                 cameras from the model's depth: intrinsics, edges, tracked cameras
                 refine/                loop closure: per-frame Sim(3) corrections, refined cameras, loops
                 fused.ply  mesh.ply  metrics.json  report/  export/<format>/
                 demo_summary.json      `ghost-pipe demo`'s figures
                 progress.json, task.json  a stage running as a Ray task: its progress, the driver's token

Names of jobs and bench matrices share one pattern: letters, digits, '.', '_' and '-', starting with a
letter or digit, at most 100 characters (a folder name on every file system).
"""

from __future__ import annotations

import re

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
NAME_RULE = "1-100 letters, digits, '.', '_' or '-', starting with a letter or digit"

JOB_FILE = "job.toml"
EVENTS_FILE = "events.jsonl"
STATE_FILE = "state.json"
CANCEL_FILE = "cancel.request"
# A request to checkpoint now and stop (SIGUSR1: Slurm's warning before a time limit or a preemption): the stream
# saves its unfinished chunk as a partial snapshot, the job ends `interrupted`, and resume loses nothing.
CHECKPOINT_FILE = "checkpoint.request"
LOCK_FILE = "lock"
HOLDER_FILE = "lock.json"
MANIFEST_DIR = "manifests"
CHECKPOINT_RECORD = "manifests/checkpoint.json"   # the weights' SHA-256, cached by size and mtime

FRAMES_DIR = "frames"
FRAMES_TABLE = "frames/frames.parquet"
STREAM_DIR = "stream"
PART_DIRS = ("parts", "retention", "signals")     # under stream/: one Parquet part per chunk in each
PARTS_DIR = "stream/parts"
RETENTION_DIR = "stream/retention"
SIGNALS_DIR = "stream/signals"
SNAPSHOT_DIR = "snapshots"
TRACK_DIR = "track"
TRACK_CORRECTIONS = "track/corrections.npy"       # [n, 4, 4] float64 Sim(3) stream world -> tracked world per frame
TRACK_CAMERAS = "track/cam_from_world.npy"        # [n, 4, 4] float64 tracked cameras (rigid)
TRACK_FRAMES = "track/frames.parquet"             # one row per frame: its edge, the checks, its camera
TRACK_SUMMARY = "track/track.json"                # intrinsics (calibration), the source decision, failed frames
REFINE_DIR = "refine"
REFINE_CORRECTIONS = "refine/corrections.npy"     # [n, 4, 4] float64 Sim(3) [[s R, t], [0, 1]] per frame
REFINE_CAMERAS = "refine/cam_from_world.npy"      # [n, 4, 4] float64 refined cameras (rigid)
REFINE_FRAMES = "refine/frames.parquet"           # one row per frame: its correction and refined camera
REFINE_LOOPS = "refine/loops.parquet"             # every loop candidate tried: accepted or why not
REFINE_SUMMARY = "refine/refine.json"
REFINE_POSE_GRAPH = "refine/pose_graph.json"        # the graph optimised: nodes, edges, sigmas, kernel (pose_graph.py)
FUSED_PLY = "fused.ply"
MESH_PLY = "mesh.ply"
METRICS_JSON = "metrics.json"
REPORT_DIR = "report"
EXPORT_DIR = "export"
DEMO_SUMMARY = "demo_summary.json"
PROGRESS_FILE = "progress.json"
BENCH_RESULTS = "results.parquet"                 # in a bench's folder, beside its cells (experiments/bench_results.py)
TASK_FILE = "task.json"

# Folders where a killed writer can leave `.NAME.tmp-PID` behind (removed under the job's lock).
TEMP_FOLDERS = ("", MANIFEST_DIR, STREAM_DIR, SNAPSHOT_DIR, PARTS_DIR, RETENTION_DIR, SIGNALS_DIR, FRAMES_DIR)


def manifest_file(stage: str) -> str:
    return f"{MANIFEST_DIR}/{stage}.json"


def chunk_name(index: int) -> str:
    return f"chunk-{index:05d}"


def chunk_dir(index: int) -> str:
    return f"{STREAM_DIR}/{chunk_name(index)}"


def part_name(index: int) -> str:
    return f"part-{index:05d}.parquet"


PART_PATTERN = "part-NNNNN.parquet"               # part_name(N) as the docs write it


def is_temporary(name: str) -> bool:
    """A writer's temporary file or folder (`.NAME.tmp-PID`, io/atomic.py)."""
    return name.startswith(".") and ".tmp-" in name
