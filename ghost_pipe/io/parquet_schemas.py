"""The Parquet tables of a run folder: `frames/frames.parquet` (decode) and, from the stream stage, one part
per chunk of each of `stream/parts/` (one row per frame), `stream/retention/` (what each global layer retains at
the chunk's end, by source-frame bin) and `stream/signals/` (GHOST's per-frame signals); read a folder's parts
together with `pyarrow.dataset`. The refine stage adds `refine/frames.parquet` and `refine/loops.parquet`.

Every column carries a one-line description (what it is, its unit, its frame of reference) as Arrow field
metadata, declared here once beside its type: the files describe themselves, and `ghost-pipe schema` (with the
README's table reference) prints the same text from these schemas (`describe_tables`).

Conventions (USERS_AND_CONVENTIONS.md s.4): one world frame, the first processed frame's camera, OpenCV axes;
poses camera-from-world as a Hamilton quaternion (w, x, y, z) + translation and as row-major 4 x 4; intrinsics
in pixels at model resolution with the image size beside them; units in column names; file-level metadata
states the world frame and `scale_units`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ghost_pipe.io.atomic import commit_file
from ghost_pipe.io.run_folder import (BENCH_RESULTS, FRAMES_TABLE, PART_PATTERN, PARTS_DIR, REFINE_FRAMES, REFINE_LOOPS,
                                      RETENTION_DIR, SIGNALS_DIR, TRACK_FRAMES)

SCHEMA_VERSION = "1"
WORLD_FRAME = "camera of the first processed frame (frame_index 0); OpenCV axes: x right, y down, z forward"
POSE_CONVENTION = ("cam_from_world (world -> camera): X_cam = R X_world + t; quaternion Hamilton (qw, qx, qy, qz), "
                   "qw >= 0; 4x4 matrices row-major")
INTRINSICS_UNITS = ("pixels at model resolution (width_px x height_px); pixel (u, v) = (column, row) has its "
                    "centre at integer coordinates")
SCALE_UNITS = "normalized"
ORACLE_SCALE_UNITS = "metres"        # an oracle run (the input's ground truth, before any [oracle] drift)

DESCRIPTION = "description"         # each column's field-metadata key: what it is, its unit, its frame


def column(name: str, type_: pa.DataType, description: str, nullable: bool = True) -> pa.Field:
    """A column with its one-line description in the Arrow field metadata, which Parquet keeps: readers get it
    back with `pq.read_schema(path).field(name).metadata[b"description"]`."""
    return pa.field(name, type_, nullable=nullable, metadata={DESCRIPTION: description})


def _col(name: str, type_: pa.DataType, description: str) -> pa.Field:
    """A column that always has a value (most of the run's tables)."""
    return column(name, type_, description, nullable=False)


def field_description(field: pa.Field) -> str:
    """A column's description ("" where it has none)."""
    return (field.metadata or {}).get(DESCRIPTION.encode(), b"").decode()


_F64 = pa.float64()
_F32 = pa.float32()
_I64 = pa.int64()
_I32 = pa.int32()
_UNITS = "world units (file metadata scale_units)"

FRAMES_SCHEMA = pa.schema([
    _col("frame_index", _I64, "0.. over the decoded (processed) frames; the key every per-frame table joins on"),
    _col("source_frame_index", _I64, "the frame's index in the input video or image list"),
    column("timestamp_s", _F64, "container presentation time (PTS) of the frame, seconds; null for image inputs"),
    _col("image_path", pa.string(), "the frame at model resolution (lossless PNG), relative to the run folder"),
    _col("width_px", _I32, "model input width, pixels"),
    _col("height_px", _I32, "model input height, pixels"),
    _col("orig_width_px", _I32, "source frame width, pixels"),
    _col("orig_height_px", _I32, "source frame height, pixels"),
    _col("src_scale_x", _F64, "source pixel -> model pixel, x: u_model = src_scale_x * u_source + src_offset_x "
                              "(pixel centres at integers): the preprocessing's resize"),
    _col("src_scale_y", _F64, "source pixel -> model pixel, y: v_model = src_scale_y * v_source + src_offset_y"),
    _col("src_offset_x", _F64, "model pixels added after the x scale: the crop (negative) or pad (positive)"),
    _col("src_offset_y", _F64, "model pixels added after the y scale: the crop (negative) or pad (positive)"),
])
SOURCE_MAP_COLUMNS = ("src_scale_x", "src_scale_y", "src_offset_x", "src_offset_y")
# frames.parquet's file metadata key of the known camera ([input] intrinsics or intrinsics_file), present only
# when the job gives one: JSON {fx, fy, cx, cy: pixels at the source resolution, centres at integers; width,
# height: the source frames'; origin: where it was read}; for a per-frame table (a zoom) {per_frame: {fx: [...],
# fy, cx, cy: one value per decoded frame, in frame_index order}, width, height, origin} instead of the four
# numbers. The model-grid camera is it (frame i's) through each frame's src_* map.
KNOWN_INTRINSICS_META = "known_intrinsics"

_QUATERNION = {"qw": "w (>= 0)", "qx": "x", "qy": "y", "qz": "z"}
STREAM_SCHEMA = pa.schema([
    _col("frame_index", _I64, "0.. over the processed frames (frames.parquet's frame_index)"),
    _col("source_frame_index", _I64, "the frame's index in the input video or image list"),
    column("timestamp_s", _F64, "container presentation time (PTS) of the frame, seconds; null for image inputs"),
    _col("chunk_index", _I32, "the stream chunk the frame was written in"),
    _col("row_in_chunk", _I32, "the frame's row in its chunk's .npy arrays"),
    _col("arrays_dir", pa.string(), "folder of the chunk's per-frame arrays (depth.npy, points.npy, ...), "
                                    "relative to the run folder"),
    *[_col(f"cam_from_world_{c}", _F64, f"rotation of cam_from_world (world -> camera), Hamilton unit quaternion "
                                        f"component {part}; qw qx qy qz is COLMAP images.txt's order")
      for c, part in _QUATERNION.items()],
    *[_col(f"cam_from_world_t{c}", _F64, f"translation of cam_from_world, {c}: X_cam = R X_world + t; {_UNITS}")
      for c in "xyz"],
    _col("cam_from_world", pa.list_(_F64, 16), "world -> camera 4 x 4 [[R, t], [0, 1]], row-major; the world is "
                                               "frame 0's camera, OpenCV axes (x right, y down, z forward)"),
    _col("world_from_cam", pa.list_(_F64, 16), "camera -> world 4 x 4 (the camera's pose), row-major: the exact "
                                               "inverse of cam_from_world"),
    _col("fx_px", _F64, "focal length along x, pixels at model resolution"),
    _col("fy_px", _F64, "focal length along y, pixels at model resolution"),
    _col("cx_px", _F64, "principal point x, pixels at model resolution (pixel centres at integers)"),
    _col("cy_px", _F64, "principal point y, pixels at model resolution (pixel centres at integers)"),
    _col("width_px", _I32, "model input width, pixels"),
    _col("height_px", _I32, "model input height, pixels"),
    _col("fx_src_px", _F64, "fx at the source frame's resolution (through frames.parquet's src_* map), pixels: "
                            "to project into the original frames"),
    _col("fy_src_px", _F64, "fy at the source frame's resolution, pixels"),
    _col("cx_src_px", _F64, "cx at the source frame's resolution, pixels (pixel centres at integers)"),
    _col("cy_src_px", _F64, "cy at the source frame's resolution, pixels (pixel centres at integers)"),
    _col("src_width_px", _I32, "source frame width, pixels"),
    _col("src_height_px", _I32, "source frame height, pixels"),
    _col("pose_enc", pa.list_(_F32, 9), "the camera head's absT_quaR_FoV: cam_from_world translation (3), rotation "
                                        "quaternion x y z w (4), vertical and horizontal field of view (radians)"),
    _col("depth_min", _F32, f"smallest predicted depth of the frame (depth head, along the camera's z), {_UNITS}"),
    _col("depth_median", _F32, f"median predicted depth of the frame, {_UNITS}"),
    _col("depth_max", _F32, f"largest predicted depth of the frame, {_UNITS}"),
    _col("depth_conf_median", _F32, "median depth confidence over the frame's pixels (1 + exp(logit) >= 1; "
                                    "higher is surer)"),
    _col("points_conf_mean", _F32, "mean point-map confidence over the frame's pixels (1 + exp(logit) >= 1)"),
    _col("points_conf_median", _F32, "median point-map confidence over the frame's pixels"),
    _col("points_conf_p10", _F32, "10th percentile of the point-map confidence over the frame's pixels"),
    _col("points_conf_p90", _F32, "90th percentile of the point-map confidence over the frame's pixels"),
    _col("kv_bytes", _I64, "bytes of KV cache held after this step, all caches (the camera head's included)"),
    _col("kv_alloc_bytes", _I64, "bytes of KV cache allocated after this step (held + spare capacity), all caches"),
    _col("kv_tokens", _I64, "positions held by the global-attention layers after this step, summed over the "
                            "layers; -1 unknown"),
    _col("camera_kv_bytes", _I64, "of kv_bytes: the camera head's trunk cache"),
    _col("kv_layer_tokens", pa.list_(_I64), "positions held by each global-attention layer after this step, "
                                            "in layer order"),
    _col("step_ms", _F64, "wall time of the model step, milliseconds, I/O excluded: the one column that differs "
                          "between two identical runs"),
])

# A pure function of the state at a chunk's end: ghost_pipe.eviction.retention.retention_record.
RETENTION_SCHEMA = pa.schema([
    _col("frames_seen", _I64, "frames streamed when the record was taken (at the end of the chunk)"),
    _col("layer", _I32, "global-attention layer, 0-based"),
    _col("bin", _I32, "source-frame bin, 0..: frames [0, frames_seen) split into at most num_bins (file "
                      "metadata) equal ranges"),
    _col("frame_start", _I64, "first frame_index of the bin"),
    _col("frame_end", _I64, "end of the bin's frames, exclusive"),
    _col("retained", _I64, "positions the layer holds from the bin's frames, counted over all heads"),
    _col("share", _F64, "retained / all the layer's positions (counted alike): a fraction in [0, 1]"),
    _col("layer_positions", _I64, "positions the layer holds (per head)"),
    _col("budget", _I64, "the layer's KV budget, positions; -1 unbounded"),
])

# ghost_pipe.eviction.signals.FrameSignals, with the paper's formulas in that module.
SIGNALS_SCHEMA = pa.schema([
    _col("frame_index", _I64, "0.. over the processed frames"),
    _col("s_cam", _F32, "GHOST pose change to the previous frame: |t - t_prev| + 1 - |q . q_prev| of the camera "
                        "head's pose encoding; 0 for frame 0"),
    _col("s_geo", _F32, "GHOST geometric signal: variance over the pixels of the depth-gradient magnitude "
                        "(forward differences, world units per pixel)"),
    _col("grid_h", _I32, "rows of the patch grid (model height / patch size)"),
    _col("grid_w", _I32, "columns of the patch grid (model width / patch size)"),
    _col("s_sal", pa.list_(_F32), "per-patch feature saliency (gradient magnitude of the patch encoder's "
                                  "normalised tokens over the grid), grid_h * grid_w values, row-major"),
    _col("conf_depth", pa.list_(_F32), "per-patch depth confidence mapped to [0, 1] (1 - 1/conf), mean over "
                                       "the patch's pixels, row-major"),
    _col("conf_points", pa.list_(_F32), "per-patch point-map confidence mapped to [0, 1] (1 - 1/conf), mean "
                                        "over the patch's pixels, row-major"),
])


# The refined world is the stream's world moved by each frame's Sim(3) correction; it is the stream's world at
# frame 0 (the gauge).
REFINE_FRAMES_SCHEMA = pa.schema([
    _col("frame_index", _I64, "0.. over the processed frames"),
    _col("keyframe", pa.bool_(), "a node of the pose graph (else its correction is interpolated between the "
                                 "keyframes around it)"),
    _col("correction", pa.list_(_F64, 16), "Sim(3) from the stream's world to the refined world, [[s R, t], "
                                           "[0, 1]] row-major: x_refined = s R x_stream + t"),
    _col("correction_scale", _F64, "s of the correction"),
    _col("correction_rotation_deg", _F64, "rotation angle of the correction's R, degrees"),
    _col("correction_translation", _F64, "length of the correction's t, stream world units"),
    _col("cam_from_world", pa.list_(_F64, 16), "the refined camera: refined world -> camera 4 x 4 (rigid), "
                                               "row-major"),
])

# The tracked world is frame 0's camera in frame 0's depth units (the stream's world at frame 0).
TRACK_FRAMES_SCHEMA = pa.schema([
    _col("frame_index", _I64, "0.. over the processed frames"),
    _col("keyframe", _I64, "the keyframe this frame was aligned to (frame_index; itself for frame 0)"),
    _col("edge_ok", pa.bool_(), "the alignment passed every check (else the frame took a fallback pose)"),
    _col("reason", pa.string(), "\"ok\", or the check the edge failed"),
    _col("fallback", pa.string(), "\"\" (tracked), \"head\" (the camera head's relative pose) or \"constant "
                                  "velocity\""),
    column("overlap", _F64, "share of the keyframe's valid pixels seen in the frame after alignment; null where not measured (frame 0)", nullable=True),
    column("residual", _F64, "mean absolute intensity difference (0-1) after alignment; null where not measured (frame 0)", nullable=True),
    column("head_residual", _F64, "the same for the camera head's own relative pose and intrinsics; null if none", nullable=True),
    column("depth_ratio", _F64, "median ratio of the frame's depth to the keyframe's warped depth (the Sim(3) "
                                "edge's scale); null where not measured", nullable=True),
    column("depth_agreement", _F64, "share of the seen pixels whose depths agree within 10 % after the ratio; null where not measured (frame 0)", nullable=True),
    _col("depth_scale", _F64, "factor taking the frame's predicted depth into frame 0's units"),
    _col("cam_from_world", pa.list_(_F64, 16), "the tracked camera: tracked world -> camera 4 x 4 (rigid), "
                                               "row-major"),
])

REFINE_LOOPS_SCHEMA = pa.schema([
    _col("query_frame", _I64, "the loop's earlier keyframe i (frame_index)"),
    _col("match_frame", _I64, "the loop's later keyframe j (frame_index)"),
    _col("similarity", _F64, "cosine similarity of i's and j's centred retrieval descriptors; NaN for a "
                             "forced pair"),
    _col("forced", pa.bool_(), "from [refine] forced_pairs, not found by retrieval"),
    _col("accepted", pa.bool_(), "passed verification and joined the pose graph"),
    _col("reason", pa.string(), "\"accepted\", or why the loop was rejected"),
    _col("inlier_ratio_query", _F64, "weighted share of the fresh run's points around i within "
                                     "inlier_distance x scene scale of the stream's after alignment; NaN unmeasured"),
    _col("inlier_ratio_match", _F64, "the same around j"),
    _col("residual_query", _F64, "weighted median alignment residual around i / scene scale; NaN unmeasured"),
    _col("residual_match", _F64, "the same around j"),
    _col("overlap", _F64, "co-visibility of frames i and j in the fresh run, in [0, 1]; NaN unmeasured"),
    _col("loop_rotation_deg", _F64, "rotation angle of the loop's measured correction C_j^-1 C_i, degrees; "
                                    "NaN unmeasured"),
    _col("loop_translation", _F64, "length of that correction's translation / scene scale; NaN unmeasured"),
    _col("loop_scale", _F64, "scale of that correction; NaN unmeasured"),
    _col("window_frames", pa.list_(_I64), "frame_index of each frame of the fresh run, in the order streamed"),
])


# `ghost-pipe results --format parquet` (jobs/results.py): one row per job across a run root; a job that has not
# got as far as a column leaves it null.
_S = pa.string()
RESULTS_SCHEMA = pa.schema([
    column("job", _S, "job name (its run folder under the root)"),
    column("state", _S, "queued / running / interrupted / done / failed / cancelled"),
    column("input", _S, "the input's path"),
    column("frames", _I64, "frames streamed"),
    column("wall_s", _F64, "seconds the finished stages took, summed (each stage's finishing session)"),
    column("model_fps", _F64, "model frames a second (the stream's last session)"),
    column("kv_peak_mib", _F64, "most KV cache held after any step, MiB"),
    column("acc_m", _F64, "accuracy: mean distance prediction -> GT, metres (lower is better)"),
    column("comp_m", _F64, "completeness: mean distance GT -> prediction, metres (lower is better)"),
    column("nc", _F64, "normal consistency (higher is better)"),
    column("abs_rel", _F64, "depth absolute relative error (lower is better)"),
    column("ate_m", _F64, "absolute trajectory error, RMSE after Sim(3) alignment, metres (lower is better)"),
    column("unusable_cameras", _I64, "frames whose camera (the one later stages use) no tool can use, which the "
                                     "exports and the viewer leave out (stages/camera_check.py)"),
    column("fused_ply", _S, "absolute path of the fused point cloud"),
    column("mesh_ply", _S, "absolute path of the mesh"),
    column("metrics_json", _S, "absolute path of metrics.json: every metric"),
    column("substitutions", _S, "parameters a stage could not honour and replaced, \"; \"-separated "
                                "(stage: key requested replaced by used (why)); null: none"),
])

# A bench's results.parquet (experiments/bench_results.py): one row per cell (scope "sequence") and one per method x budget
# (scope "mean"); the metric columns are metrics.json's figures (EVALUATION.md's definitions), empty where the
# dataset does not measure them or the cell failed.
_MEAN = "mean rows: the unweighted mean over the sequences that finished"
_WEIGHTED = "mean rows: weighted by valid_pixels"
BENCH_RESULTS_SCHEMA = pa.schema([
    column("scope", _S, "\"sequence\": one cell; \"mean\": one method and budget over the sequences"),
    column("row", _S, "the method's label: its row in results.md"),
    column("method", _S, "the method's name in the matrix ([methods.NAME], or the policy's)"),
    column("policy", _S, "eviction policy"),
    column("allocation", _S, "layer budget allocation (\"default\": the policy's own)"),
    column("params", _S, "the method's policy parameters, JSON"),
    column("budget", _I64, "total KV budget, positions over all global layers; null: unbounded"),
    column("sequence", _S, "the cell's sequence; null in mean rows"),
    column("cell", _S, "the cell's run folder under the bench folder; null in mean rows"),
    column("status", _S, "done, failed or pending; mean rows: done, or K/N sequences"),
    column("n_sequences", _I32, "sequences the row covers that finished (a cell: 1 or 0)"),
    column("frames", _I64, "frames streamed; mean rows: summed"),
    column("acc", _F64, f"accuracy: mean distance predicted -> nearest GT point, metres (lower is better); {_MEAN}"),
    column("acc_med", _F64, f"accuracy, median of the same distances, metres (lower is better); {_MEAN}"),
    column("comp", _F64, f"completeness: mean distance GT -> nearest predicted point, metres (lower is better); "
                         f"{_MEAN}"),
    column("comp_med", _F64, f"completeness, median of the same distances, metres (lower is better); {_MEAN}"),
    column("nc", _F64, f"normal consistency, mean |n_pred . n_GT| of nearest neighbours (higher is better); {_MEAN}"),
    column("nc_med", _F64, f"normal consistency, medians (higher is better); {_MEAN}"),
    column("chamfer", _F64, f"Long3D Chamfer distance, metres (lower is better); {_MEAN}"),
    column("abs_rel", _F64, f"depth AbsRel: mean |d - d_GT| / d_GT after the sequence's scale (lower is better); "
                            f"{_WEIGHTED}"),
    column("delta_1_25", _F64, f"share of depth pixels with max(d / d_GT, d_GT / d) < 1.25 (higher is better); "
                               f"{_WEIGHTED}"),
    column("valid_pixels", _I64, "GT depth pixels the depth figures average over; mean rows: summed"),
    column("rre_deg", _F64, f"mean relative rotation error over pairs of frames, degrees (lower is better); {_MEAN}"),
    column("kv_bytes_peak", _I64, "most KV cache held after any step (the stream table's kv_bytes), bytes; mean "
                                  "rows: the largest"),
    column("kv_gib", _F64, f"kv_bytes_peak / 2^30, GiB; {_MEAN}"),
    column("fps", _F64, f"model frames per second: frames / sum(step_ms) of the stream table; {_MEAN}"),
])


@dataclass(frozen=True)
class ParquetTable:
    """One kind of Parquet file the pipeline writes: where, by whom, what a row is, and its schema (whose
    columns carry their descriptions). `ghost-pipe schema` and the README's table reference print these."""

    name: str
    folder: str          # RUN, BENCH or "" (a path the user gives)
    path: str            # in `folder`; NNNNN: a chunk's five-digit index
    written_by: str
    rows: str            # what one row is, and how the files go together
    schema: pa.Schema

    @property
    def location(self) -> str:
        return f"{self.folder}/{self.path}" if self.folder else self.path


RUN = "<run>"            # a job's run folder (outputs/<job> by default)
BENCH = "<bench>"        # a bench's output folder

_PARTS = "one part per chunk; read a folder's parts together with pyarrow.dataset"
RUN_TABLES: tuple[ParquetTable, ...] = (
    ParquetTable("frames", RUN, FRAMES_TABLE, "the decode stage", "one row per decoded frame", FRAMES_SCHEMA),
    ParquetTable("stream", RUN, f"{PARTS_DIR}/{PART_PATTERN}", "the stream stage",
                 f"one row per streamed frame, {_PARTS} (a chunk cut short by a checkpoint request keeps its "
                 "rows in stream/partial-NNNNN/rows.parquet until resume finishes it)", STREAM_SCHEMA),
    ParquetTable("retention", RUN, f"{RETENTION_DIR}/{PART_PATTERN}", "the stream stage",
                 "what each global layer's cache retains at the end of a chunk: one row per (layer, source-frame "
                 f"bin), {_PARTS}", RETENTION_SCHEMA),
    ParquetTable("signals", RUN, f"{SIGNALS_DIR}/{PART_PATTERN}", "the stream stage",
                 "GHOST's per-frame signals, one row per frame: those the ghost policy stored, or the same functions "
                 f"of the same outputs for other policies (file metadata signals_source), {_PARTS}", SIGNALS_SCHEMA),
    ParquetTable("track-frames", RUN, TRACK_FRAMES, "the track stage",
                 "one row per frame: its edge to its keyframe, the checks' figures, its tracked camera",
                 TRACK_FRAMES_SCHEMA),
    ParquetTable("refine-frames", RUN, REFINE_FRAMES, "the refine stage (absent when refine did not run)",
                 "one row per frame: its Sim(3) correction and refined camera", REFINE_FRAMES_SCHEMA),
    ParquetTable("refine-loops", RUN, REFINE_LOOPS, "the refine stage (absent when refine did not run)",
                 "one row per loop candidate measured, accepted or not (reason says why)", REFINE_LOOPS_SCHEMA),
)
# Every table the pipeline writes: the run folder's, then those of the commands that gather runs.
TABLES: tuple[ParquetTable, ...] = RUN_TABLES + (
    ParquetTable("bench-results", BENCH, BENCH_RESULTS, "`ghost-pipe bench`",
                 "one row per cell and one per method and budget (the means), beside results.md",
                 BENCH_RESULTS_SCHEMA),
    ParquetTable("results", "", "FILE", "`ghost-pipe results --format parquet --out FILE`",
                 "one row per job under a run root", RESULTS_SCHEMA),
)
TABLE_NAMES: tuple[str, ...] = tuple(t.name for t in TABLES)


def get_table(name: str) -> ParquetTable:
    for table in TABLES:
        if table.name == name:
            return table
    raise KeyError(f"unknown table {name!r}; known: {', '.join(TABLE_NAMES)}")

def file_metadata(extra: dict[str, Any] | None = None) -> dict[str, str]:
    """The key-value metadata every table of a run carries (values are strings; non-strings as JSON)."""
    meta: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "world_frame": WORLD_FRAME,
        "pose_convention": POSE_CONVENTION,
        "intrinsics_units": INTRINSICS_UNITS,
        "scale_units": SCALE_UNITS,
    }
    meta.update(extra or {})
    return {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in meta.items()}


def make_table(columns: dict[str, list | Any], schema: pa.Schema, metadata: dict[str, Any] | None = None) -> pa.Table:
    missing = set(schema.names) - set(columns)
    extra = set(columns) - set(schema.names)
    if missing or extra:
        raise ValueError(f"columns do not match the schema: missing {sorted(missing)}, unexpected {sorted(extra)}")
    table = pa.table({name: pa.array(columns[name], type=schema.field(name).type) for name in schema.names},
                     schema=schema)
    return table.replace_schema_metadata(file_metadata(metadata))


def write_table_atomic(table: pa.Table, path: str | Path) -> None:
    """Parquet (zstd) under a temporary name, fsynced, renamed: a part is either whole or absent."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(table, tmp, compression="zstd")
    commit_file(tmp, path)


def read_metadata(path_or_table: str | Path | pa.Table) -> dict[str, str]:
    schema = path_or_table.schema if isinstance(path_or_table, pa.Table) else pq.read_schema(path_or_table)
    return {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}


def type_name(type_: pa.DataType) -> str:
    """An Arrow type as the reference writes it: float64 (not double), list<float64>[16] for a fixed-size list."""
    if pa.types.is_fixed_size_list(type_):
        return f"list<{type_name(type_.value_type)}>[{type_.list_size}]"
    if pa.types.is_list(type_):
        return f"list<{type_name(type_.value_type)}>"
    return {"double": "float64", "float": "float32", "halffloat": "float16"}.get(str(type_), str(type_))


def _type_cell(field: pa.Field) -> str:
    return type_name(field.type) + (", nullable" if field.nullable else "")


REFERENCE_INTRO = (f"{RUN} is a job's run folder (outputs/<job> by default), {BENCH} a bench's output folder; "
                   "NNNNN is a chunk's index. Each column's description is in the file too, as Arrow field "
                   "metadata: pq.read_schema(path).field(name).metadata[b\"description\"].")


def describe_tables(tables: tuple[ParquetTable, ...] | list[ParquetTable], fmt: str = "text") -> str:
    """The reference of `tables`: each one's path, writer, rows and columns (type, description), as plain
    text for a terminal or as Markdown (the README's section)."""
    if fmt not in ("text", "markdown"):
        raise ValueError(f"unknown format {fmt!r}: text or markdown")
    lines: list[str] = []
    if fmt == "markdown":
        lines += [REFERENCE_INTRO.replace(RUN, f"`{RUN}`").replace(BENCH, f"`{BENCH}`")
                  .replace("pq.read_schema(path).field(name).metadata[b\"description\"]",
                           "`pq.read_schema(path).field(name).metadata[b\"description\"]`"), ""]
        for t in tables:
            lines += [f"#### `{t.name}`: `{t.location}`", "",
                      f"{t.rows[0].upper()}{t.rows[1:]}; written by {t.written_by}.", "",
                      "| column | type | description |", "|---|---|---|"]
            lines += [f"| `{f.name}` | {_type_cell(f)} | {field_description(f).replace('|', chr(92) + '|')} |"
                      for f in t.schema]
            lines.append("")
        return "\n".join(lines).rstrip("\n") + "\n"
    lines += [REFERENCE_INTRO, ""]
    for t in tables:
        lines += [f"{t.name}  {t.location}", f"  {t.rows}; written by {t.written_by}."]
        name_w = max(len(f.name) for f in t.schema)
        type_w = max(len(_type_cell(f)) for f in t.schema)
        lines += [f"  {f.name:<{name_w}}  {_type_cell(f):<{type_w}}  {field_description(f)}" for f in t.schema]
        lines.append("")
    return "\n".join(lines).rstrip("\n") + "\n"
