"""Reading the stream's outputs with the cameras the track and refine stages made: the one reader of track/ and
refine/ for refine itself, fuse, mesh, evaluate, export and the report (and of the intrinsics those cameras go
with, in each frame's arrays: stages/intrinsics.py).

Both stages write a Sim(3) per frame taking the stream's world to theirs (track/corrections.npy when its
cameras are the tracked ones, refine/corrections.npy the total, tracking's included). With one, every frame's
world points are moved by its C_t (x' = s R x + t), its depth scaled by s (the camera frame scales with the
world, so the camera stays rigid) and its camera is the stage's; with neither (the head's cameras kept, refine
off or a run too short to loop) the stream's frames come through untouched.

`upto` picks the cameras: "refine" (the latest: refine's, else track's, else the stream's), "track" (before
refine: track's, else the stream's) or "stream" (the camera head's own, for comparison).

    load(run, upto)                     the Refinement (the corrections and cameras), or None
    iter_frames(run, arrays, ...)       as stream_outputs.iter_frames, corrected, with the intrinsics to use
    cameras(run, table, upto)           cam_from_world and world_from_cam [n, 4, 4] of the table's frames
    points_source(run, requested)       "points" or "depth": what [fuse] / [evaluate] source = "auto" means
    read_loops(run)                     refine/loops.parquet's rows (every candidate, accepted or why not)
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ghost_pipe.io.run_folder import REFINE_CAMERAS, REFINE_CORRECTIONS, REFINE_LOOPS, TRACK_CAMERAS, TRACK_CORRECTIONS
from ghost_pipe.stages import intrinsics, sim3
from ghost_pipe.stages import stream_outputs
from ghost_pipe.stages.stream_outputs import ARRAYS, StreamFrame


UPTO = ("stream", "track", "refine")


@dataclass(frozen=True)
class Refinement:
    corrections: np.ndarray        # [n, 4, 4] Sim(3) per frame, frame order: the stream's world -> the stage's
    cam_from_world: np.ndarray     # [n, 4, 4] the stage's cameras (rigid)
    stage: str = "refine"          # "track" or "refine": whose they are

    def scale(self, frame: int) -> float:
        return sim3.parts(self.corrections[frame])[0]


def load(run_dir: str | Path, upto: str = "refine") -> Refinement | None:
    """The cameras of the latest stage up to `upto` that wrote any (module docstring), or None."""
    if upto not in UPTO:
        raise ValueError(f"upto must be one of {UPTO}, got {upto!r}")
    run_dir = Path(run_dir)
    if upto == "refine" and (run_dir / REFINE_CORRECTIONS).is_file():
        return Refinement(np.load(run_dir / REFINE_CORRECTIONS), np.load(run_dir / REFINE_CAMERAS), "refine")
    if upto != "stream" and (run_dir / TRACK_CORRECTIONS).is_file():
        return Refinement(np.load(run_dir / TRACK_CORRECTIONS), np.load(run_dir / TRACK_CAMERAS), "track")
    return None


def tracked(run_dir: str | Path) -> bool:
    """Whether the run's cameras are the track stage's (not the camera head's)."""
    return (Path(run_dir) / TRACK_CORRECTIONS).is_file()


def points_source(run_dir: str | Path, requested: str) -> str:
    """What a stage's `source = "auto"` reads: the depth unprojected with the cameras and intrinsics when the
    cameras are tracked (the point head's world points are in the head's world and carry its camera errors),
    else the point head's points (StreamVGGT's demo); an explicit choice as it is."""
    if requested != "auto":
        return requested
    return "depth" if tracked(run_dir) else "points"


def read_loops(run_dir: str | Path) -> list[dict]:
    """The loop candidates refine measured (REFINE_LOOPS_SCHEMA rows), [] when refine did not run."""
    path = Path(run_dir) / REFINE_LOOPS
    if not path.is_file():
        return []
    import pyarrow.parquet as pq
    return pq.read_table(path).to_pylist()


def corrected(frame: StreamFrame, refinement: Refinement) -> StreamFrame:
    """The frame with its points moved, its depth scaled and its camera replaced (float32 maps, as stored)."""
    t = frame.frame_index
    c = refinement.corrections[t]
    arrays = dict(frame.arrays)
    if "points" in arrays:
        arrays["points"] = sim3.apply(c, np.asarray(arrays["points"], dtype=np.float64)).astype(np.float32)
    if "depth" in arrays:
        arrays["depth"] = (np.asarray(arrays["depth"], dtype=np.float64) * refinement.scale(t)).astype(np.float32)
    if "cam_from_world" in arrays:
        arrays["cam_from_world"] = refinement.cam_from_world[t]
    return StreamFrame(frame.row, arrays)


def iter_frames(run_dir: str | Path, arrays: Iterable[str] = ARRAYS, *, frames: Iterable[int] | None = None,
                columns: Iterable[str] = (), table=None, upto: str = "refine") -> Iterator[StreamFrame]:
    """stream_outputs.iter_frames with the cameras the later stages use (`upto`, module docstring), and the
    intrinsics that go with them (stages/intrinsics.py: the job's known ones, or tracking's self-calibrated
    pinhole with tracked cameras) in place of the predicted ones."""
    arrays = tuple(arrays)
    refinement = load(run_dir, upto)
    known = None
    if "intrinsic" in arrays:
        known = (intrinsics.model_intrinsics(run_dir) if refinement is not None
                 else intrinsics.known_model_intrinsics(run_dir))
    for frame in stream_outputs.iter_frames(run_dir, arrays, frames=frames, columns=columns, table=table):
        if known is not None:
            frame = StreamFrame(frame.row, {**frame.arrays, "intrinsic": known[frame.frame_index]})
        yield frame if refinement is None else corrected(frame, refinement)


def cameras(run_dir: str | Path, table, upto: str = "refine") -> tuple[np.ndarray, np.ndarray]:
    """(cam_from_world, world_from_cam) [n, 4, 4] of the stream table's rows: the track or refine stage's
    cameras (`upto`) when there are any, else the table's own columns."""
    n = len(table)
    refinement = load(run_dir, upto)
    if refinement is None:
        cam = np.asarray(table.column("cam_from_world").to_pylist(), dtype=np.float64).reshape(n, 4, 4)
        world = np.asarray(table.column("world_from_cam").to_pylist(), dtype=np.float64).reshape(n, 4, 4)
        return cam, world
    frames = table.column("frame_index").to_numpy()
    cam = refinement.cam_from_world[frames]
    return cam, np.linalg.inv(cam)
