"""A chunk cut short by a checkpoint request (a preemption or time-limit warning): a partial snapshot, so that
resume loses none of the frames the chunk had finished.

    stream/partial-00007/     the chunk's finished frames: the four map .npy files as the stream writes them
                              (headers declaring the whole chunk, `rows` rows written), cam_from_world.npy and
                              intrinsic.npy of those rows, rows.parquet and signals.parquet (their table rows)
    snapshots/partial-00007/  the streaming state after those frames (ghost_pipe.io.snapshot's format); its
                              metadata: stage_key, chunk_index, rows, frames_done

Written in that order (the frames' folder renamed into place, then the snapshot), so a partial snapshot implies
its frames. Resume uses one only for the chunk right after the newest full snapshot and with the same stage key;
otherwise both folders are deleted. The resumed chunk appends to the same files, so the finished chunk is byte
for byte the one an uninterrupted run writes (the model is deterministic and the state round-trips exactly).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow.parquet as pq

from ghost_pipe.io.atomic import fsync_dir, fsync_file
from ghost_pipe.io.npy_rows import complete_rows
from ghost_pipe.io.parquet_schemas import SIGNALS_SCHEMA, STREAM_SCHEMA, make_table
from ghost_pipe.io.snapshot import SnapshotError, read_snapshot, write_snapshot
from ghost_pipe.stages.stream_outputs import DESCRIPTOR_ARRAY, FRAME_ARRAYS

PREFIX = "partial-"
ROWS_FILE = "rows.parquet"
SIGNALS_FILE = "signals.parquet"


def partial_name(chunk: int) -> str:
    return f"{PREFIX}{chunk:05d}"


@dataclass
class PartialChunk:
    """The finished frames of chunk `chunk` and the state after them, as a resumed stream continues them."""

    chunk: int
    rows: list[dict[str, Any]]
    signal_rows: list[dict[str, Any]]
    cam_from_world: np.ndarray      # [rows, 4, 4] float64
    intrinsic: np.ndarray           # [rows, 3, 3] float64
    state: dict[str, Any]
    folder: Path                    # stream/partial-<chunk>: the map files to continue

    @property
    def count(self) -> int:
        return len(self.rows)


def _table_rows(path: Path) -> list[dict[str, Any]]:
    return pq.read_table(path).to_pylist()


def save_partial(stream_dir: Path, snap_dir: Path, chunk: int, tmp: Path, rows: list[dict], signal_rows: list[dict],
                 cam_from_world: np.ndarray, intrinsic: np.ndarray, state: dict[str, Any],
                 meta: dict[str, Any]) -> Path:
    """Commit the chunk's temporary folder `tmp` (map files already suspended) as its partial frames, then the
    state as its partial snapshot. Returns the snapshot's folder."""
    count = len(rows)
    np.save(tmp / "cam_from_world.npy", cam_from_world[:count])
    np.save(tmp / "intrinsic.npy", intrinsic[:count])
    # Parquet holds the rows' floats exactly (NaN and infinities included, which JSON would not).
    pq.write_table(make_table({n: [r[n] for r in rows] for n in STREAM_SCHEMA.names}, STREAM_SCHEMA), tmp / ROWS_FILE)
    pq.write_table(make_table({n: [r[n] for r in signal_rows] for n in SIGNALS_SCHEMA.names}, SIGNALS_SCHEMA),
                   tmp / SIGNALS_FILE)
    for child in tmp.iterdir():
        fsync_file(child)
    fsync_dir(tmp)
    final = stream_dir / partial_name(chunk)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    fsync_dir(stream_dir)
    return write_snapshot(snap_dir, chunk, state, {**meta, "chunk_index": chunk, "rows": count},
                          name=partial_name(chunk))


def take_partial(partial: PartialChunk, snap_dir: Path, tmp: Path) -> None:
    """Turn a loaded partial snapshot back into the chunk's temporary folder `tmp` (its map files, to be
    continued): the snapshot is deleted first, since it is what implies the frames."""
    shutil.rmtree(snap_dir / partial_name(partial.chunk))
    os.replace(partial.folder, tmp)
    for name in ("cam_from_world.npy", "intrinsic.npy", ROWS_FILE, SIGNALS_FILE):
        (tmp / name).unlink()


def discard_partials(stream_dir: Path, snap_dir: Path, keep: str | None = None) -> None:
    """Delete every partial snapshot and partial frames' folder but `keep` (a partial_name), snapshots first:
    they are what implies the frames."""
    for folder in (snap_dir, stream_dir):
        if folder.is_dir():
            for child in folder.iterdir():
                if child.name.startswith(PREFIX) and child.name != keep and child.is_dir():
                    shutil.rmtree(child, ignore_errors=True)


def load_partial(stream_dir: Path, snap_dir: Path, chunk: int, stage_key: str, chunk_rows: int,
                 warn: Callable[[Path, str], None]) -> PartialChunk | None:
    """The partial snapshot of `chunk` when it is usable, else None (and `warn` says why, if one was there).
    Partial snapshots of other chunks are never usable: only `chunk`'s is kept."""
    snap = snap_dir / partial_name(chunk)
    folder = stream_dir / partial_name(chunk)
    found: PartialChunk | None = None
    if snap.is_dir():
        try:
            state, meta = read_snapshot(snap)
            count = int(meta.get("rows", -1))
            if meta.get("stage_key") != stage_key:
                raise SnapshotError("made with other inputs or parameters")
            if meta.get("chunk_index") != chunk or not 0 < count < chunk_rows:
                raise SnapshotError(f"holds {count} rows of chunk {meta.get('chunk_index')}, not of chunk {chunk}")
            missing = [n for n in (*[f"{a}.npy" for a in FRAME_ARRAYS + (DESCRIPTOR_ARRAY,)], "cam_from_world.npy", "intrinsic.npy",
                                   ROWS_FILE, SIGNALS_FILE) if not (folder / n).is_file()]
            if missing:
                raise SnapshotError(f"its frames are missing ({', '.join(missing)})")
            torn = [a for a in FRAME_ARRAYS + (DESCRIPTOR_ARRAY,) if complete_rows(folder / f"{a}.npy") < count]
            if torn:
                raise SnapshotError(f"its frames are torn ({', '.join(torn)} shorter than {count} rows)")
            rows, signal_rows = _table_rows(folder / ROWS_FILE), _table_rows(folder / SIGNALS_FILE)
            cam_from_world, intrinsic = np.load(folder / "cam_from_world.npy"), np.load(folder / "intrinsic.npy")
            if not len(rows) == len(signal_rows) == len(cam_from_world) == len(intrinsic) == count:
                raise SnapshotError(f"its frames hold {len(rows)} rows, the snapshot {count}")
            found = PartialChunk(chunk, rows, signal_rows, cam_from_world, intrinsic, state, folder)
        except (SnapshotError, OSError, ValueError) as exc:
            warn(snap, str(exc))
    # Partial snapshots of other chunks are stale, and this chunk's too when it is not usable.
    discard_partials(stream_dir, snap_dir, keep=partial_name(chunk) if found else None)
    return found


__all__ = ["PartialChunk", "discard_partials", "load_partial", "partial_name", "save_partial", "take_partial"]
