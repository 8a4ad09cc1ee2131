"""`ghost-pipe eval`: the evaluate stage on a finished run folder, against a named sequence's ground truth.

The GT is the run's own input (its job.toml) unless a dataset kind, root and sequence are given: a run made
from an image folder or a copy of a benchmark sequence, or one whose input moved, is then evaluated against
the benchmark's files. Before anything is computed the run's decoded frames are compared with that
sequence's frames under the run's preprocessing: a run of another sequence is refused instead of getting
meaningless metrics. The metrics are the evaluate stage's (`ghost_pipe.stages.evaluate`), written to
the run's metrics.json atomically, under the job's lock (never while the job runs).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from ghost_pipe.io.run_folder import FRAMES_TABLE, JOB_FILE, METRICS_JSON, PARTS_DIR, manifest_file
from ghost_pipe.jobs.spec import JobSpec, JobSpecError, load_job

STREAM_MANIFEST = manifest_file("stream")
# Mean |difference| (on [0, 1] colour) above which a decoded frame is not the sequence's frame. The same
# source under the same preprocessing gives 0; a re-encoded video of it a few grey levels; another scene ~0.2.
FRAME_MISMATCH = 0.05
CHECKED_FRAMES = 3


class EvalInputError(JobSpecError):
    """A run or GT that cannot be evaluated (no GT, wrong sequence, unfinished run): one line, exit code 2."""


def evaluation_extra(spec: JobSpec) -> dict[str, Any]:
    """The job fields metrics.json carries besides the metrics (as the pipeline's evaluate stage writes them)."""
    from ghost_pipe.stages.evaluate import job_fields
    return job_fields(spec.params("model"), spec.params("stream"))


def _frames_meta(run_dir: Path) -> dict[str, str]:
    import pyarrow.parquet as pq

    meta = pq.read_schema(run_dir / FRAMES_TABLE).metadata or {}
    return {k.decode(): v.decode() for k, v in meta.items()}


def resolve_gt(run_dir: Path, spec: JobSpec, dataset: str | None, root: str | Path | None,
               sequence: str | None) -> tuple[Path, str]:
    """(GT input path, its dataset kind): the named sequence, else the run's own input."""
    from ghost_pipe.datasets.frame import DatasetError
    from ghost_pipe.datasets.registry import list_sequences
    from ghost_pipe.stages.inputs import GT_KINDS, detect_kind
    if (root is None) != (sequence is None):
        raise EvalInputError("give --root and --sequence together (the sequence is a folder under the root)")
    recorded = _frames_meta(run_dir).get("source_kind") or spec.input_kind
    if root is not None:
        root = Path(root)
        if not root.is_dir():
            raise EvalInputError(f"{root}: dataset root does not exist")
        path = root / sequence
        if not path.exists():
            try:
                names = [p.relative_to(root).as_posix() for p in list_sequences(dataset or recorded, root)]
            except (DatasetError, ValueError):
                # Not a benchmark root (a scene folder, say): its folders are what --sequence can name.
                names = sorted(p.name for p in root.iterdir() if p.is_dir())
            known = f" (known: {', '.join(names[:8])}{', ...' if len(names) > 8 else ''})" if names else ""
            raise EvalInputError(f"{path}: no sequence {sequence!r} under {root}{known}")
        try:
            kind = dataset or detect_kind(path)
        except DatasetError as exc:
            raise EvalInputError(str(exc)) from None
    else:
        path = spec.input_path
        kind = dataset or (recorded if recorded != "auto" else spec.input_kind)
        if not path.exists():
            raise EvalInputError(f"{run_dir}: its input {path} does not exist any more; name the GT with "
                                 "--dataset KIND --root PATH --sequence NAME")
    if kind not in GT_KINDS:
        raise EvalInputError(f"{run_dir}: input {path} is of kind {kind!r}, which has no ground truth; "
                             "name a benchmark sequence with --dataset KIND --root PATH --sequence NAME")
    return path, kind


def check_same_frames(run_dir: Path, spec: JobSpec, source, gt_path: Path) -> None:
    """Refuse a GT sequence that is not the one the run streamed: frame count, then the pixels of the first,
    middle and last decoded frames against the sequence's frames under the run's preprocessing."""
    import pyarrow.parquet as pq

    from ghost_pipe.stages.inputs import preprocess
    from ghost_pipe.stages.decoded_frames import load_frame
    rows = pq.read_table(run_dir / FRAMES_TABLE, columns=["source_frame_index", "image_path"]).to_pylist()
    if not rows:
        raise EvalInputError(f"{run_dir}: the run has no decoded frames")
    last = max(r["source_frame_index"] for r in rows)
    if last >= len(source):
        raise EvalInputError(f"{gt_path}: has {len(source)} frames but the run used source frame {last}: "
                             "not the sequence this run was made from")
    decode = spec.params("decode")
    picks = sorted({0, len(rows) // 2, len(rows) - 1})[:CHECKED_FRAMES]
    for i in picks:
        row = rows[i]
        decoded = load_frame(run_dir / row["image_path"]).numpy()
        expected = preprocess(source[row["source_frame_index"]], decode).numpy()
        if decoded.shape != expected.shape:
            raise EvalInputError(f"{gt_path}: frame {row['source_frame_index']} preprocesses to "
                                 f"{expected.shape[2]}x{expected.shape[1]}, the run's frames are "
                                 f"{decoded.shape[2]}x{decoded.shape[1]}: not the sequence this run was made from")
        diff = float(np.abs(decoded - expected).mean())
        if diff > FRAME_MISMATCH:
            raise EvalInputError(f"{gt_path}: frame {row['source_frame_index']} differs from the run's decoded "
                                 f"frame (mean |difference| {diff:.3f} of 1): not the sequence this run was made from")


def evaluate_run(run_dir: str | Path, dataset: str | None = None, root: str | Path | None = None,
                 sequence: str | None = None, *, show_progress: bool | None = None) -> dict[str, Any]:
    """Evaluate a finished run folder; writes `<run>/metrics.json` and returns the metrics.

    Raises EvalInputError (bad run or GT), JobLockedError (the job is running), StageError (evaluation failed)."""
    from ghost_pipe.datasets.frame import DatasetError
    from ghost_pipe.io.events import EventLog
    from ghost_pipe.jobs.lock import JobLock
    from ghost_pipe.stages.context import StageContext
    from ghost_pipe.stages.inputs import open_source
    from ghost_pipe.stages.evaluate import run_evaluate

    run_dir = Path(run_dir)
    if not (run_dir / JOB_FILE).is_file():
        raise EvalInputError(f"{run_dir}: not a ghost-pipe run folder (no {JOB_FILE})")
    spec = load_job(run_dir / JOB_FILE)
    manifest = run_dir / STREAM_MANIFEST
    if not manifest.is_file() or not (run_dir / FRAMES_TABLE).is_file() or not (run_dir / PARTS_DIR).is_dir():
        raise EvalInputError(f"{run_dir}: the run has not finished its stream stage; "
                             f"`ghost-pipe resume {run_dir}` first")
    gt_path, kind = resolve_gt(run_dir, spec, dataset, root, sequence)
    try:
        source, kind = open_source(gt_path, kind)
    except DatasetError as exc:
        raise EvalInputError(str(exc)) from None
    check_same_frames(run_dir, spec, source, gt_path)
    extra = evaluation_extra(spec)
    if gt_path.resolve() != spec.input_path.resolve():
        extra["ground_truth"] = {"kind": kind, "path": str(gt_path)}
    # Asked for explicitly: evaluate even where the job says run = "off".
    params = dataclasses.replace(spec.params("evaluate"), run="on")
    events = EventLog(run_dir, spec.name)
    with JobLock(run_dir):
        ctx = StageContext(run_dir, emit=events.emit, show_progress=show_progress)
        events.emit("eval_start", ground_truth=str(gt_path), kind=kind)
        metrics = run_evaluate(ctx, gt_path, kind, spec.params("decode"), params, extra, source_kind=kind)
        events.emit("eval_done", metrics=str(run_dir / METRICS_JSON))
    return metrics


def metrics_lines(metrics: dict[str, Any]) -> list[str]:
    """The metrics as a small table (3 decimals, as the evaluators print them)."""
    lines = [f"{'metric':<12} {'mean':>10} {'median':>10}"]
    recon = metrics.get("reconstruction") or {}
    for label, key in (("Acc ↓", "acc"), ("Comp ↓", "comp"), ("NC ↑", "nc")):
        if key in recon:
            lines.append(f"{label:<12} {recon[key]:>10.3f} {recon[key + '_med']:>10.3f}")
    if "chamfer" in recon:
        lines.append(f"{'CD ↓':<12} {recon['chamfer']:>10.3f} {'':>10}")
    depth = metrics.get("depth") or {}
    if "abs_rel" in depth:
        lines.append(f"{'AbsRel ↓':<12} {depth['abs_rel']:>10.3f} {'':>10}")
        lines.append(f"{'δ<1.25 ↑':<12} {depth['delta_1_25']:>10.3f} {'':>10}")
    return lines


def summary_line(metrics: dict[str, Any]) -> str:
    gt = metrics.get("ground_truth")
    where = f" against {gt['path']}" if gt else ""
    return (f"{metrics.get('kind')}: {metrics.get('frames_evaluated')} frames evaluated at "
            f"{'x'.join(str(v) for v in metrics.get('model_resolution', []))}{where}")


__all__ = ["EvalInputError", "evaluate_run", "evaluation_extra", "metrics_lines", "summary_line"]
