"""Everything the report draws, read once from a run folder (and, for GT poses, from the job's input).

Nothing here recomputes the model: the stream stage's Parquet parts and arrays hold what the figures need
(per-frame KV bytes and positions per layer, the per-chunk retention record, GHOST's per-frame signals).
Columns that older run folders lack are None, and the figure that needs them is skipped with a note.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from ghost_pipe.io.parquet_schemas import ORACLE_SCALE_UNITS, read_metadata
from ghost_pipe.io.run_folder import (FRAMES_TABLE, JOB_FILE, METRICS_JSON, PARTS_DIR, RETENTION_DIR,
                                      SIGNALS_DIR, STATE_FILE, manifest_file)
from ghost_pipe.model.builtin import describe_weights
from ghost_pipe.stages.context import StageError
from ghost_pipe.stages.registry import STAGE_NAMES
from ghost_pipe.stages.stream_outputs import read_stream_table

GT_POSE_KINDS = ("7scenes", "nrgbd", "bonn")   # inputs whose readers give a GT camera per frame
ORACLE_PREDICTOR = "oracle"
# What a figure of the cache says instead on an oracle run (stages/oracle.py: no model, so nothing is cached).
NO_KV_CACHE = "an oracle run (the input's ground truth in place of a model) has no KV cache"
MAX_GT_FRAMES = 400                           # GT poses read for the trajectory (each read decodes a frame)


class ReportError(StageError):
    """A run folder the report cannot draw (no stream outputs yet): one line for the user."""


@dataclass
class RunData:
    run_dir: Path
    job: dict[str, Any]                       # job.toml (the resolved spec)
    job_text: str
    frames: dict[str, np.ndarray]             # frames.parquet columns (frame_index, source_frame_index, image_path)
    frames_meta: dict[str, str]
    stream: dict[str, np.ndarray]             # per-frame columns, ordered by frame; see `column`
    stream_meta: dict[str, str]               # file metadata of the first stream part (device, policy, ...)
    retention: dict[str, np.ndarray] | None   # RETENTION_SCHEMA columns of every chunk, or None
    signals_meta: dict[str, str]
    metrics: dict[str, Any] | None
    manifests: dict[str, dict[str, Any]]
    state: dict[str, Any]
    _signals: Any = field(default=None, repr=False)

    @property
    def num_frames(self) -> int:
        return len(self.stream["frame_index"])

    def column(self, name: str) -> np.ndarray | None:
        return self.stream.get(name)

    @property
    def policy(self) -> str:
        return str(self.job.get("stream", {}).get("policy", self.stream_meta.get("policy", "?")))

    @property
    def oracle(self) -> bool:
        """The oracle predictor streamed the input's ground truth: no model ran and nothing was cached."""
        predictor = self.job.get("model", {}).get("predictor") or self.stream_meta.get("predictor")
        return predictor == ORACLE_PREDICTOR

    @property
    def trained(self) -> bool:
        """The weights mean something (a checkpoint or the shipped ones); an oracle has no weights at all."""
        model = self.job.get("model", {})
        return describe_weights(model.get("preset", ""), model.get("checkpoint"))[1]

    @property
    def units(self) -> str:
        """The unit of depth and positions: metres for the oracle (the GT's), else the model's normalised scale."""
        return "metres" if self.stream_meta.get("scale_units") == ORACLE_SCALE_UNITS else "model units"

    def image_path(self, frame: int) -> Path:
        return self.run_dir / str(self.frames["image_path"][frame])

    def signals(self):
        """The signals table (pyarrow, ordered by frame) or None; read on first use (3 N_p floats per frame)."""
        if self._signals is None:
            path = self.run_dir / SIGNALS_DIR
            if not path.is_dir() or not any(path.glob("part-*.parquet")):
                return None
            self._signals = ds.dataset(path, format="parquet").to_table().sort_by("frame_index")
        return self._signals


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_run(run_dir: str | Path) -> RunData:
    run_dir = Path(run_dir)
    parts = sorted((run_dir / PARTS_DIR).glob("part-*.parquet")) if (run_dir / PARTS_DIR).is_dir() else []
    if not parts:
        raise ReportError(f"{run_dir}: no stream outputs ({PARTS_DIR}/part-*.parquet); run the stream stage first")
    job_text = (run_dir / JOB_FILE).read_text() if (run_dir / JOB_FILE).is_file() else ""
    try:
        job = tomllib.loads(job_text) if job_text else {}
    except tomllib.TOMLDecodeError as exc:
        raise ReportError(f"{run_dir / 'job.toml'}: cannot parse ({exc})") from None
    table = read_stream_table(run_dir)
    stream = {}
    for name in table.column_names:
        col = table.column(name)
        nested = pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type)
        stream[name] = np.asarray(col.to_pylist()) if nested else col.to_numpy()
    frames_table = pq.read_table(run_dir / FRAMES_TABLE)
    frames = {n: np.asarray(frames_table.column(n).to_pylist())
              for n in ("frame_index", "source_frame_index", "image_path")}
    retention = None
    if (run_dir / RETENTION_DIR).is_dir() and any((run_dir / RETENTION_DIR).glob("part-*.parquet")):
        rt = ds.dataset(run_dir / RETENTION_DIR, format="parquet").to_table().sort_by(
            [("frames_seen", "ascending"), ("layer", "ascending"), ("bin", "ascending")])
        retention = {n: rt.column(n).to_numpy() for n in rt.column_names}
    signal_parts = sorted((run_dir / SIGNALS_DIR).glob("part-*.parquet")) if (run_dir / SIGNALS_DIR).is_dir() else []
    manifests = {s: m for s in STAGE_NAMES if (m := _read_json(run_dir / manifest_file(s))) is not None}
    return RunData(
        run_dir=run_dir, job=job, job_text=job_text, frames=frames, frames_meta=read_metadata(run_dir / FRAMES_TABLE),
        stream=stream, stream_meta=read_metadata(parts[0]), retention=retention,
        signals_meta=read_metadata(signal_parts[0]) if signal_parts else {},
        metrics=_read_json(run_dir / METRICS_JSON), manifests=manifests,
        state=_read_json(run_dir / STATE_FILE) or {},
    )


def gt_camera_centres(run: RunData) -> tuple[np.ndarray, np.ndarray] | str:
    """(processed frame indices, GT camera centres [n, 3] in the dataset's world) for up to MAX_GT_FRAMES frames
    spread over the run, or the reason there are none."""
    from ghost_pipe.datasets.frame import DatasetError, IndexedFrameSource
    from ghost_pipe.stages.inputs import open_source

    kind = run.frames_meta.get("source_kind", "")
    if kind not in GT_POSE_KINDS:
        return f"input kind {kind or 'unknown'!r} has no GT camera poses"
    path = run.frames_meta.get("source_path", "")
    try:
        source, _ = open_source(path, kind)
    except (DatasetError, ValueError, OSError) as exc:
        return f"GT not readable ({exc})"
    if not isinstance(source, IndexedFrameSource):
        return f"input kind {kind!r} cannot be read by frame"
    n = run.num_frames
    chosen = np.unique(np.linspace(0, n - 1, min(n, MAX_GT_FRAMES)).round().astype(int))
    source_index = run.stream["source_frame_index"]
    frames, centres = [], []
    try:
        for i in chosen:
            pose = source[int(source_index[i])].cam_from_world
            if pose is None or not np.isfinite(pose).all():
                continue
            frames.append(int(i))
            centres.append(np.linalg.inv(pose)[:3, 3])
    except (DatasetError, IndexError, OSError) as exc:
        return f"GT not readable ({exc})"
    if len(frames) < 2:
        return "fewer than two frames have a GT pose"
    return np.asarray(frames), np.asarray(centres)
