"""The camera intrinsics the stages after the model use, frame by frame: the job's known camera when it gave
one ([input] intrinsics or intrinsics_file), else the track stage's self-calibrated pinhole when the run's
cameras are the tracked ones (track/track.json, stages/track.py), else the stream stage's prediction. The one
place that choice is made.

The known camera is recorded at the source resolution by decode (frames.parquet's file metadata
KNOWN_INTRINSICS_META) beside each frame's source -> model pixel map (its src_* columns), so on the model's
grid it is that camera through the map (datasets/calibration.map_intrinsics): exact, a scale and an offset.
A per-frame table (a zooming video) is recorded as each decoded frame's own camera; frame i's goes through
frame i's map the same way.
The poses stay the model's (or the refine stage's); only the intrinsics are replaced.

    known_camera(run)              the known camera as decode recorded it, or None
    is_per_frame(camera)           whether it is a per-frame table's (one camera per frame)
    known_source_matrix(camera, i) frame i's known K at the source resolution
    known_model_intrinsics(run)    {frame index: K on the model's grid} of the known camera, or None
    calibrated_camera(run)         the track stage's calibration record when its cameras are used, or None
    model_intrinsics(run)          {frame index: K on the model's grid}: known, else calibrated, else None
    frame_intrinsics(run, table)   FrameIntrinsics of the stream table's rows: the ones to use
    predicted_intrinsics(table)    the model's own, from the stream table's columns

Who reads them: refine_outputs.iter_frames puts the known K in each frame's `intrinsic` array, so fuse and
evaluate with source = "depth", the TSDF mesh and the viewer's frustums use it; the exports take
`frame_intrinsics`; the report compares `known_camera` with `predicted_intrinsics`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ghost_pipe.datasets.calibration import map_intrinsics
from ghost_pipe.io.parquet_schemas import KNOWN_INTRINSICS_META, SOURCE_MAP_COLUMNS, read_metadata
from ghost_pipe.io.run_folder import FRAMES_TABLE, TRACK_SUMMARY

# The stream table's columns `predicted_intrinsics` reads.
PREDICTED_COLUMNS = ("fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px",
                     "fx_src_px", "fy_src_px", "cx_src_px", "cy_src_px", "src_width_px", "src_height_px")


@dataclass(frozen=True)
class FrameIntrinsics:
    """Per frame (the stream table's row order): K on the model's grid and at the source resolution, with
    the image sizes (width, height) of each; `known` says whose they are."""

    known: bool
    K: np.ndarray                       # [n, 3, 3] model resolution, pixel centres at integers
    sizes: list[tuple[int, int]]
    K_src: np.ndarray                   # [n, 3, 3] source resolution
    src_sizes: list[tuple[int, int]]
    calibrated: bool = False            # the track stage's self-calibrated pinhole (not known, not predicted)

    @property
    def source(self) -> str:
        return "known" if self.known else "calibrated" if self.calibrated else "predicted"


def known_camera(run_dir: str | Path) -> dict | None:
    """{fx, fy, cx, cy, width, height, origin} at the source resolution, as decode recorded it (a per-frame
    table's: {per_frame: {fx: [...], fy, cx, cy}, width, height, origin}, lists in frame_index order); None when
    the job gave no intrinsics (or the run was decoded before they existed)."""
    path = Path(run_dir) / FRAMES_TABLE
    if not path.is_file():
        return None
    text = read_metadata(path).get(KNOWN_INTRINSICS_META)
    return json.loads(text) if text else None


def _matrix(camera: dict) -> np.ndarray:
    return np.array([[camera["fx"], 0.0, camera["cx"]], [0.0, camera["fy"], camera["cy"]], [0.0, 0.0, 1.0]])


def is_per_frame(camera: dict) -> bool:
    return "per_frame" in camera


def known_source_matrix(camera: dict, frame_index: int) -> np.ndarray:
    """Frame `frame_index`'s known camera (3 x 3, source resolution): the one camera, or its row of a per-frame
    table."""
    if not is_per_frame(camera):
        return _matrix(camera)
    return _matrix({k: values[frame_index] for k, values in camera["per_frame"].items()})


def _frames_rows(run_dir: Path) -> dict[int, dict]:
    import pyarrow.parquet as pq
    columns = ["frame_index", "width_px", "height_px", "orig_width_px", "orig_height_px", *SOURCE_MAP_COLUMNS]
    return {r["frame_index"]: r for r in pq.read_table(run_dir / FRAMES_TABLE, columns=columns).to_pylist()}


def known_model_intrinsics(run_dir: str | Path) -> dict[int, np.ndarray] | None:
    """{frame index: the known camera on the model's grid (3 x 3 float64)} over the decoded frames, or None."""
    camera = known_camera(run_dir)
    if camera is None:
        return None
    return {i: map_intrinsics(known_source_matrix(camera, i), *(r[c] for c in SOURCE_MAP_COLUMNS))
            for i, r in _frames_rows(Path(run_dir)).items()}


def calibrated_camera(run_dir: str | Path) -> dict | None:
    """The track stage's self-calibration record (track.json's intrinsics: focal_px, K, K_source, curve, ...)
    when the run's cameras are the tracked ones and the job gave no camera; None otherwise."""
    path = Path(run_dir) / TRACK_SUMMARY
    if not path.is_file():
        return None
    summary = json.loads(path.read_text())
    camera = summary.get("intrinsics") or {}
    if summary.get("source") != "odometry" or camera.get("method") == "known" or "K" not in camera:
        return None
    return camera


def model_intrinsics(run_dir: str | Path) -> dict[int, np.ndarray] | None:
    """{frame index: K on the model's grid} of the camera the later stages use in place of the predicted one:
    the known camera, else the self-calibrated one; None when neither (the predicted intrinsics stand)."""
    known = known_model_intrinsics(run_dir)
    if known is not None:
        return known
    camera = calibrated_camera(run_dir)
    if camera is None:
        return None
    K = np.asarray(camera["K"], dtype=np.float64)
    return {i: K for i in _frames_rows(Path(run_dir))}


def _stack(fx, fy, cx, cy) -> np.ndarray:
    K = np.zeros((len(fx), 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fy, cx, cy, 1.0
    return K


def predicted_intrinsics(table) -> FrameIntrinsics:
    """The model's intrinsics of the stream table's rows (its fx_px ... and fx_src_px ... columns)."""
    col = {name: table.column(name).to_numpy() for name in PREDICTED_COLUMNS}
    return FrameIntrinsics(
        known=False, K=_stack(col["fx_px"], col["fy_px"], col["cx_px"], col["cy_px"]),
        sizes=list(zip(col["width_px"].tolist(), col["height_px"].tolist())),
        K_src=_stack(col["fx_src_px"], col["fy_src_px"], col["cx_src_px"], col["cy_src_px"]),
        src_sizes=list(zip(col["src_width_px"].tolist(), col["src_height_px"].tolist())))


def frame_intrinsics(run_dir: str | Path, table) -> FrameIntrinsics:
    """The intrinsics to use for the stream table's rows: the known camera, each frame's own for a per-frame
    table (on the model's grid through each frame's pixel map; at the source resolution exactly as given) when
    the job has one, else the predicted."""
    camera = known_camera(run_dir)
    if camera is None:
        calibrated = calibrated_camera(run_dir)
        if calibrated is None:
            return predicted_intrinsics(table)
        n = len(table)
        rows = _frames_rows(Path(run_dir))
        frames = [rows[i] for i in table.column("frame_index").to_pylist()]
        return FrameIntrinsics(
            known=False, calibrated=True, K=np.repeat(np.asarray(calibrated["K"])[None], n, axis=0),
            sizes=[(r["width_px"], r["height_px"]) for r in frames],
            K_src=np.repeat(np.asarray(calibrated["K_source"])[None], n, axis=0),
            src_sizes=[(r["orig_width_px"], r["orig_height_px"]) for r in frames])
    rows = _frames_rows(Path(run_dir))
    indices = table.column("frame_index").to_pylist()
    frames = [rows[i] for i in indices]
    K_src = (np.stack([known_source_matrix(camera, i) for i in indices]) if indices else np.zeros((0, 3, 3)))
    return FrameIntrinsics(
        known=True, K=np.stack([map_intrinsics(K, *(r[c] for c in SOURCE_MAP_COLUMNS)) for K, r in zip(K_src, frames)])
        if frames else np.zeros((0, 3, 3)),
        sizes=[(r["width_px"], r["height_px"]) for r in frames],
        K_src=K_src,
        src_sizes=[(r["orig_width_px"], r["orig_height_px"]) for r in frames])


__all__ = ["FrameIntrinsics", "PREDICTED_COLUMNS", "calibrated_camera", "frame_intrinsics", "is_per_frame",
           "known_camera", "known_model_intrinsics", "known_source_matrix", "model_intrinsics", "predicted_intrinsics"]
