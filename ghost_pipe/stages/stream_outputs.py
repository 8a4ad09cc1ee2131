"""Reading what the stream stage wrote: the one reader fuse, mesh, evaluate, export and the report share.

    read_stream_table(run)       every Parquet row (one per frame), ordered by frame
    read_descriptors(run)        every frame's retrieval descriptor, in frame order (for refine's loops)
    iter_frames(run, arrays=...) frame by frame, each frame's arrays as read-only views of its chunk's
                                 memory-mapped .npy files (one chunk open at a time: memory stays bounded
                                 however many frames the run has)
    StreamFrame.world_points(s)  the point head's world points, or the depth map unprojected (fuse.source)
    retention_profile(run, n)    the age of what the caches held at the end (mean age, share of the last n frames)
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ghost_pipe.io.parquet_schemas import SCALE_UNITS
from ghost_pipe.io.run_folder import FRAMES_TABLE, PARTS_DIR, RETENTION_DIR, STREAM_DIR, chunk_name

FRAME_ARRAYS = ("depth", "depth_conf", "points", "points_conf")    # [n, H, W(, 3)] float32 or float16
POSE_ARRAYS = ("cam_from_world", "intrinsic")                      # [n, 4, 4], [n, 3, 3] float64
ARRAYS = FRAME_ARRAYS + POSE_ARRAYS
DESCRIPTOR_ARRAY = "descriptor"                                     # [n, 128] float32 (stages/retrieval.py)
ROW_COLUMNS = ("frame_index", "source_frame_index", "chunk_index", "row_in_chunk")


def read_stream_table(run_dir: str | Path, columns: Iterable[str] | None = None):
    """All Parquet parts of a run's stream stage as one pyarrow Table, ordered by frame."""
    import pyarrow.dataset as ds
    table = ds.dataset(Path(run_dir) / PARTS_DIR, format="parquet").to_table(
        columns=None if columns is None else sorted(set(columns) | {"frame_index"}))
    return table.sort_by("frame_index")


def scale_units(run_dir: str | Path) -> str:
    """The world units of the run's stream (its parts' `scale_units` metadata: the model's normalised units, or
    metres for an oracle run), which every later output in that world (track, fuse, mesh) states alike."""
    import pyarrow.parquet as pq
    parts = sorted((Path(run_dir) / PARTS_DIR).glob("*.parquet"))
    meta = pq.read_schema(parts[0]).metadata or {} if parts else {}
    return meta.get(b"scale_units", SCALE_UNITS.encode()).decode()


def open_chunk(run_dir: str | Path, chunk: int, names: Iterable[str] = ARRAYS,
               mmap: bool = True) -> dict[str, np.ndarray]:
    """The arrays of one chunk, memory-mapped (read-only) by default."""
    cdir = Path(run_dir) / STREAM_DIR / chunk_name(chunk)
    return {name: np.load(cdir / f"{name}.npy", mmap_mode="r" if mmap else None) for name in names}


def read_descriptors(run_dir: str | Path) -> np.ndarray:
    """Every frame's retrieval descriptor [n, D] float32, in frame order (chunks are in frame order)."""
    return np.concatenate([np.load(Path(run_dir) / STREAM_DIR / chunk_name(c) / f"{DESCRIPTOR_ARRAY}.npy")
                           for c in chunk_indices(run_dir)])


def chunk_indices(run_dir: str | Path) -> list[int]:
    sdir = Path(run_dir) / STREAM_DIR
    return sorted(int(c.name[6:]) for c in sdir.iterdir() if c.is_dir() and c.name.startswith("chunk-"))


@dataclass(frozen=True)
class StreamFrame:
    """One streamed frame: its row (ROW_COLUMNS and any extra columns asked for) and its arrays."""

    row: dict
    arrays: dict[str, np.ndarray]

    @property
    def frame_index(self) -> int:
        return int(self.row["frame_index"])

    def world_points(self, source: str) -> tuple[np.ndarray, np.ndarray]:
        """World points [H*W, 3] and their confidence [H*W] (float64): the point head's (source "points"),
        or the depth map unprojected with the predicted camera ("depth"). The one place that choice is
        made, for fuse and evaluate alike; needs the arrays that source reads (`arrays_for(source)`)."""
        a = self.arrays
        if source == "depth":
            points = unproject_depth(a["depth"], a["cam_from_world"], a["intrinsic"])
            return points, np.asarray(a["depth_conf"], dtype=np.float64).reshape(-1)
        return (np.asarray(a["points"], dtype=np.float64).reshape(-1, 3),
                np.asarray(a["points_conf"], dtype=np.float64).reshape(-1))


def arrays_for(source: str) -> tuple[str, ...]:
    """The arrays `StreamFrame.world_points(source)` reads."""
    return ("depth", "depth_conf", "cam_from_world", "intrinsic") if source == "depth" else ("points", "points_conf")


def iter_frames(run_dir: str | Path, arrays: Iterable[str] = ARRAYS, *, frames: Iterable[int] | None = None,
                columns: Iterable[str] = (), table=None) -> Iterator[StreamFrame]:
    """The run's frames in frame order (or only `frames`, frame indices), with the named arrays of each.
    `columns`: extra Parquet columns to put in each row (e.g. "image_path" comes from frames.parquet, the
    rest from the stream table); `table`: an already read stream table, to avoid reading it twice."""
    names = tuple(arrays)
    unknown = set(names) - set(ARRAYS)
    if unknown:
        raise ValueError(f"unknown stream arrays {sorted(unknown)}; known: {', '.join(ARRAYS)}")
    extra = [c for c in columns if c != "image_path"]
    if table is None:
        table = read_stream_table(run_dir, ROW_COLUMNS + tuple(extra))
    rows = table.select(list(dict.fromkeys(ROW_COLUMNS + tuple(extra)))).to_pylist()
    if frames is not None:
        wanted = set(int(f) for f in frames)
        rows = [r for r in rows if r["frame_index"] in wanted]
    if "image_path" in columns:
        paths = image_paths(run_dir)
        for r in rows:
            r["image_path"] = paths[r["frame_index"]]
    open_index, open_arrays = None, {}
    for r in rows:
        if r["chunk_index"] != open_index:          # frames come in chunk order: one chunk open at a time
            open_index, open_arrays = r["chunk_index"], open_chunk(run_dir, r["chunk_index"], names)
        i = r["row_in_chunk"]
        yield StreamFrame(r, {name: open_arrays[name][i] for name in names})


def image_paths(run_dir: str | Path) -> dict[int, str]:
    """frame_index -> decoded PNG (relative to the run folder)."""
    import pyarrow.parquet as pq
    rows = pq.read_table(Path(run_dir) / FRAMES_TABLE, columns=["frame_index", "image_path"]).to_pylist()
    return {row["frame_index"]: row["image_path"] for row in rows}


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


def retention_profile(run_dir: str | Path, recent_frames: int) -> dict | None:
    """What the global layers' caches held at the end of the run, by age: the mean age (frames before the last
    frame, taken at each source-frame bin's centre) of the retained positions, and the share of them from bins
    that start within the last `recent_frames` frames. Aggregates over every layer and thousands of positions:
    they move little when single eviction choices flip (another CPU's rounding) and a lot when the scoring
    changes (a policy that forgets the past, or keeps the wrong tokens). None when the run has no record."""
    import pyarrow.dataset as ds
    path = Path(run_dir) / RETENTION_DIR
    if not path.is_dir():
        return None
    table = ds.dataset(path, format="parquet").to_table(
        columns=["frames_seen", "frame_start", "frame_end", "retained"])
    seen = table.column("frames_seen").to_numpy()
    if len(seen) == 0:
        return None
    last = int(seen.max())
    at_end = seen == last
    start = table.column("frame_start").to_numpy()[at_end]
    end = table.column("frame_end").to_numpy()[at_end]
    retained = table.column("retained").to_numpy()[at_end].astype(np.float64)
    total = retained.sum()
    if total <= 0:
        return None
    age = (last - 1) - (start + end - 1) / 2.0       # bins hold frames [start, end)
    return {"frames_seen": last, "mean_age_frames": float((age * retained).sum() / total),
            "recent_share": float(retained[start >= last - recent_frames].sum() / total),
            "recent_frames": int(recent_frames)}
