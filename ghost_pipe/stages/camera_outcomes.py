"""What the track and refine stages made of a run's cameras, in one sentence each: for the run's summary line,
the demo's summary and the report's summary table (one wording, read from the stages' own records).

    track_outcome(run_dir, true_focal_px)   whose cameras, the self-calibrated focal, the edges that fell back
    refine_outcome(run_dir, metrics)        loops found / accepted / rejected (why), ATE and RPE before and after
                                            refine; or why refine was skipped
"""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

from ghost_pipe.io.output_check import read_manifest
from ghost_pipe.io.run_folder import TRACK_SUMMARY
from ghost_pipe.stages.refine_outputs import read_loops


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def track_outcome(run_dir: str | Path, true_focal_px: float | None = None) -> str | None:
    """"tracked from the model's depth (auto: ...); focal 300.2 px self-calibrated (true 310.1 px: -3.2 %);
    every one of 239 edges passed its checks", or None when the track stage did not run."""
    track = _read_json(Path(run_dir) / TRACK_SUMMARY)
    if track is None:
        return None
    whose = "tracked from the model's depth" if track["source"] == "odometry" else "the camera head's"
    ratio = track.get("head_residual_ratio")
    why = (f"{track['source_requested']}: the camera head's residual {ratio:.2f}x the alignment's"
           if track["source_requested"] == "auto" and ratio is not None else track["source_reason"])
    line = f"{whose} ({why})"
    focal = (track.get("intrinsics") or {}).get("focal_px")
    if focal:
        line += f"; focal {focal:.1f} px self-calibrated"
        if true_focal_px:
            line += f" (true {true_focal_px:.1f} px: {100.0 * (focal / true_focal_px - 1.0):+.1f} %)"
    failed = track["failed_frames"]
    if failed:
        shown = ", ".join(map(str, failed[:8])) + (", ..." if len(failed) > 8 else "")
        line += f"; {len(failed)} of {track['frames']} frames' edges fell back to the camera head (frames {shown})"
    else:
        line += f"; every one of {track['frames'] - 1} edges passed its checks"
    return line


def _reason_kind(reason: str) -> str:
    """A rejection reason without its figures ("inlier ratio 0.21 < 0.3 around frame 40" -> "inlier ratio",
    "frames 3 and 40 share 0.120 of their view ...: not the same place" -> "not the same place"), so that
    reasons of one kind (stages/refine.py's verify_loop) are counted together."""
    if ": " in reason and re.search(r"\d", reason.rsplit(": ", 1)[1]) is None:
        return reason.rsplit(": ", 1)[1]
    head = re.split(r"\s[\d(<>]", reason, maxsplit=1)[0]
    return re.sub(r"\s+(around|at|near)?\s*frames?$", "", head).strip() or reason


def refine_outcome(run_dir: str | Path, metrics: dict | None = None) -> str | None:
    """"5 loop candidates: 3 accepted, 2 rejected (inlier ratio: 2); ATE 0.1210 -> 0.0412 m, RPE 0.84 -> 0.31
    deg", "skipped: 240 frames, fewer than [refine] min_frames = 300", or None when refine has not run."""
    manifest = read_manifest(Path(run_dir), "refine")
    if manifest is None:
        return None
    summary = manifest.get("summary") or {}
    if summary.get("skipped"):
        return f"skipped: {summary['skipped']}"
    loops = read_loops(run_dir)
    accepted = sum(bool(lp["accepted"]) for lp in loops)
    line = f"{len(loops)} loop candidate{'s' if len(loops) != 1 else ''}: {accepted} accepted"
    rejected = Counter(_reason_kind(lp["reason"]) for lp in loops if not lp["accepted"])
    if rejected:
        line += f", {sum(rejected.values())} rejected (" + ", ".join(f"{k}: {v}" for k, v in rejected.most_common()) + ")"
    before, after = ((metrics or {}).get(k) or {} for k in ("trajectory_before_refine", "trajectory"))
    if before.get("ate_rmse") is not None and after.get("ate_rmse") is not None:
        line += f"; ATE {before['ate_rmse']:.4f} -> {after['ate_rmse']:.4f} m"
        if before.get("rpe_rotation_deg") is not None and after.get("rpe_rotation_deg") is not None:
            line += f", RPE {before['rpe_rotation_deg']:.2f} -> {after['rpe_rotation_deg']:.2f} deg"
    return line
