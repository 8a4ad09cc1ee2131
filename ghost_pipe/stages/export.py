"""Export a finished run for other tools. Reads only the run folder.

The formats, what each needs and the writers are the records of stages/export_formats.py; this module is
what they share: the run's frames and cameras read once, and the frames no tool can use left out.

The cameras are the track and refine stages' poses where they made them (else the stream's) with the job's
known intrinsics where it gave them (else tracking's self-calibrated ones, else the predicted), at the resolution of the images written: the source
frames' (COLMAP's default: the model-grid camera taken back through the crop and resize, the known camera
exactly as given; stages/source_frames.py writes the images) or the model's (the decoded frames; nerfstudio,
with the source-resolution camera in its source_* keys).

A frame whose camera no tool can use (stages/camera_check.py, the rule the viewer, the report and `results`
count by: a non-finite pose; for the formats that carry intrinsics, a non-finite focal length or principal
point, or a focal length far off the video's own: the model's prediction collapsing) refuses the export, with every such frame and its reason (the value) in the message;
`skip_bad_frames` leaves those frames out of every file of the export instead, naming them with their
reasons in `skipped_frames.txt` and in the returned summary. An export with no usable frame at all is refused
either way. A format whose input a stage has not produced yet (no fused cloud, no mesh) is refused with the stage to run.

Before it reads, every finished stage's outputs are checked against their manifest (sizes and SHA-256s:
io/output_check.py). The export is written to a temporary folder and renamed over the previous one
(`ghost-pipe-export.json` in it says what it is); a failure leaves the previous export or none."""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np

from ghost_pipe.io.atomic import commit_dir
from ghost_pipe.io.output_check import changed_output, read_manifest
from ghost_pipe.io.path_errors import PATH_ERRNOS, path_hint, short_path
from ghost_pipe.io.run_folder import EXPORT_DIR, MANIFEST_DIR, PARTS_DIR, manifest_file
from ghost_pipe.stages import refine_outputs
from ghost_pipe.stages.camera_check import describe_frames, unusable_frames
from ghost_pipe.stages.context import StageError
from ghost_pipe.stages.export_formats import EXPORT_FORMATS, FORMAT_NAMES, MAX_FACES, MAX_POINTS
from ghost_pipe.stages.export_writers import ExportSource
from ghost_pipe.stages.intrinsics import frame_intrinsics
from ghost_pipe.stages.stream_outputs import image_paths, read_stream_table

# A camera's plausible horizontal and vertical field of view. 2 deg is narrower than a 600 mm lens on full
# frame (3.4 deg); the demo model's collapsing predictions reach fx = 1e4-2e5 px at 126 px wide (0.07-0.7 deg).
SKIPPED_FILE = "skipped_frames.txt"
REFUSAL_LISTS = 20        # frames a refusal names with their reasons; the rest by number only


def _write_skipped(out: Path, fmt: str, skipped: dict[int, str]) -> None:
    from ghost_pipe.io.atomic import write_text_atomic
    path = out / SKIPPED_FILE
    if not skipped:
        path.unlink(missing_ok=True)
        return
    lines = [f"# frames left out of this {fmt} export: frame_index reason (their cameras are unusable)"]
    lines += [f"{frame} {reason}" for frame, reason in sorted(skipped.items())]
    write_text_atomic(path, "\n".join(lines) + "\n", durable=False)


EXPORT_RECORD = "ghost-pipe-export.json"     # what the folder is: its format, run, frames, resolution


def run_export(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None,
               max_points: int = MAX_POINTS, max_faces: int = MAX_FACES,
               skip_bad_frames: bool = False, resolution: str | None = None) -> tuple[Path, dict[int, str], int]:
    """Write `fmt` for the run, its images and cameras at `resolution` (one of the format's `resolutions`;
    None: its default); returns (its folder, the frames left out with why, the frames written)."""
    run_dir = Path(run_dir)
    export_format = EXPORT_FORMATS.get(fmt)
    if export_format is None:
        raise StageError(f"unknown export format {fmt!r}; known: {', '.join(FORMAT_NAMES)}")
    if resolution is not None and resolution not in export_format.resolutions:
        offered = (f"one of {', '.join(export_format.resolutions)}" if export_format.resolutions
                   else "none: it writes no images")
        raise ValueError(f"--resolution {resolution} does not apply to {fmt} ({offered})")
    resolution = resolution or next(iter(export_format.resolutions), None)
    if not (run_dir / PARTS_DIR).is_dir() or not (run_dir / manifest_file("stream")).is_file():
        raise StageError(f"{run_dir}: the stream stage has not finished; nothing to export yet (a queued job: "
                         f"`ghost-pipe worker`; an interrupted one: `ghost-pipe resume {run_dir.name}`)")
    for needed in export_format.needs:
        if not (run_dir / needed.path).is_file():
            raise StageError(f"{run_dir}: no {needed.path} to export as {fmt}: run the {needed.stage} stage first "
                             f"(ghost-pipe run JOB_FILE, or resume the job)")
    _check_outputs(run_dir)
    table = read_stream_table(run_dir)
    frames = image_paths(run_dir)
    idx = table.column("frame_index").to_pylist()
    # The track or refine stage's cameras where they made them (refine_outputs.py), else the stream's.
    refined = refine_outputs.load(run_dir) is not None
    cam_from_world, world_from_cam = refine_outputs.cameras(run_dir, table)
    # The job's known intrinsics where it has them, else the predicted (stages/intrinsics.py).
    cams = frame_intrinsics(run_dir, table)
    K, sizes, K_src, src_sizes = cams.K, cams.sizes, cams.K_src, cams.src_sizes
    skipped: dict[int, str] = {}
    if export_format.cameras != "none":
        intrinsics = export_format.cameras == "intrinsics"
        skipped = unusable_frames(idx, world_from_cam, K if intrinsics else None, sizes if intrinsics else None)
    if skipped:
        listed = "; ".join(f"{frame}: {reason}" for frame, reason in sorted(skipped.items())[:REFUSAL_LISTS])
        more = len(skipped) - REFUSAL_LISTS
        what = (f"{len(skipped)} of {len(idx)} frames have an unusable camera ({listed}"
                + (f"; and {more} more: {describe_frames(sorted(skipped)[REFUSAL_LISTS:])}" if more > 0 else "") + ")")
        if len(skipped) == len(idx):
            raise StageError(f"{run_dir}: {what}; no frame left to export as {fmt}")
        if not skip_bad_frames:
            raise StageError(f"{run_dir}: {what}; refusing to export {fmt}: --skip-bad-frames exports the other "
                             f"{len(idx) - len(skipped)} and lists these in {SKIPPED_FILE}")
        keep = np.array([i not in skipped for i in idx])
        table = table.filter(keep)
        idx = [i for i in idx if i not in skipped]
        cam_from_world, world_from_cam, K, K_src = cam_from_world[keep], world_from_cam[keep], K[keep], K_src[keep]
        sizes = [z for z, k in zip(sizes, keep) if k]
        src_sizes = [z for z, k in zip(src_sizes, keep) if k]
    out = Path(out_dir) if out_dir else run_dir / EXPORT_DIR / fmt
    # Written under a temporary name and renamed (io/atomic.commit_dir): a full disk or a kill leaves the
    # previous export or none, never a truncated file under its final name.
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    try:
        _check_destination(out, fmt)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        export_format.write(ExportSource(
            run_dir=run_dir, table=table, frame_indices=idx, images=[frames[i] for i in idx], refined=refined,
            cam_from_world=cam_from_world, world_from_cam=world_from_cam, K=K, sizes=sizes, K_src=K_src,
            src_sizes=src_sizes, max_points=max_points, max_faces=max_faces, resolution=resolution), tmp)
        _write_skipped(tmp, fmt, skipped)
        (tmp / EXPORT_RECORD).write_text(json.dumps({"format": fmt, "run": str(run_dir), "frames": len(idx),
                                                     "resolution": resolution}, indent=1) + "\n")
        commit_dir(tmp, out, durable=False)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            earlier = (out / EXPORT_RECORD).is_file()
        except OSError:                     # a path too long even to look at
            earlier = False
        kept = "the previous export is kept" if earlier else "nothing was written"
        code = exc.errno
        if code == errno.EEXIST and exc.filename and not Path(exc.filename).is_dir():
            code = errno.ENOTDIR            # mkdir(parents=True) met a file where a folder must be
        what = path_hint(code, "--out") if code in PATH_ERRNOS else "free space or choose another folder with --out"
        cause = "Not a directory" if code != exc.errno else exc.strerror or exc
        raise StageError(f"{short_path(out)}: the {fmt} export failed ({cause}); {kept}; {what}, then export "
                         "again") from None
    return out, skipped, len(idx)


def _check_outputs(run_dir: Path) -> None:
    """Every finished stage's outputs as its manifest lists them (io/output_check.py): an export of a file
    changed since its stage wrote it would carry the change into another tool."""
    for path in sorted((run_dir / MANIFEST_DIR).glob("*.json")):
        manifest = read_manifest(run_dir, path.stem)
        if manifest is None or "outputs" not in manifest:
            continue
        changed = changed_output(run_dir, manifest)
        if changed:
            raise StageError(f"{run_dir}: {changed} since the {path.stem} stage wrote it; "
                             f"`ghost-pipe resume {run_dir.name}` re-runs that stage, then export again")


def _check_destination(out: Path, fmt: str) -> None:
    """`out` absent, empty, or an earlier export (its EXPORT_RECORD): an export replaces its folder whole."""
    if out.exists() and not out.is_dir():
        raise StageError(f"{out}: exists and is not a folder; choose another --out")
    if out.is_dir() and any(out.iterdir()) and not (out / EXPORT_RECORD).is_file():
        raise StageError(f"{out}: a folder that is not an earlier ghost-pipe export (no {EXPORT_RECORD}); the "
                         f"{fmt} export replaces its folder whole: choose an empty or new one with --out")
