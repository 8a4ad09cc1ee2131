"""The one rule for a camera no tool can use, applied alike by the stream's warning, the track stage, every
export, the viewer, the report and `results`, so that they all count the same frames.

A frame's camera is unusable when its pose has a NaN or an infinity; where intrinsics matter, when a focal
length or principal point is not finite, or a focal length is not plausible for this video: more than
PLAUSIBLE_FOCAL_RATIO times off the video's own focal (the track stage's self-calibrated one, the job's known
one, else the median of the run's finite predicted focals). A field-of-view band (2-175 deg) passed the demo
model's runaway focal of 8,614 px at 378 px wide (2.5 deg) as plausible; against the video's own ~310 px it is
28x off.

    unusable_frames(frames, world_from_cam, K, sizes)   {frame: why} over given cameras
    run_unusable_cameras(run_dir, upto, intrinsics)      the same over the cameras the later stages use
    describe_frames([146, 148, 149, 150])                "146, 148-150"
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PLAUSIBLE_FOCAL_RATIO = 4.0       # a 60 deg lens taken for 16 or for 130 deg: no longer the same camera


def reference_focal(K: np.ndarray) -> float | None:
    """The video's own focal in the K's pixels: the median of the finite, positive focal lengths (the one
    pinhole of a calibrated or known camera is its own median)."""
    focal = np.concatenate([K[:, 0, 0], K[:, 1, 1]]) if len(K) else np.zeros(0)
    focal = focal[np.isfinite(focal) & (focal > 0)]
    return float(np.median(focal)) if len(focal) else None


def unusable_frames(frames: list[int], world_from_cam: np.ndarray, K: np.ndarray | None = None,
                    sizes: list[tuple[int, int]] | None = None) -> dict[int, str]:
    """{frame index: why its camera is unusable} over `frames`: a pose with a NaN or an infinity; with `K`
    (and the model-resolution `sizes`, width x height, to say the field of view), non-finite intrinsics or a
    focal length more than PLAUSIBLE_FOCAL_RATIO times off the video's own (reference_focal over these K)."""
    out: dict[int, str] = {}
    reference = reference_focal(np.asarray(K)) if K is not None else None
    for i, frame in enumerate(frames):
        if not np.isfinite(world_from_cam[i]).all():
            out[frame] = "non-finite pose"
            continue
        if K is None:
            continue
        fx, fy, cx, cy = K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]
        bad = [name for name, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)) if not np.isfinite(v)]
        if bad:
            out[frame] = f"non-finite {', '.join(bad)}"
            continue
        width, height = sizes[i]
        for axis, focal, extent in (("horizontal", fx, width), ("vertical", fy, height)):
            if focal > 0 and reference and 1.0 / PLAUSIBLE_FOCAL_RATIO <= focal / reference <= PLAUSIBLE_FOCAL_RATIO:
                continue
            fov = float(np.degrees(2 * np.arctan2(extent / 2, focal))) if focal > 0 else 180.0
            out[frame] = (f"{axis} field of view {fov:.3g} deg (f = {focal:.4g} px at {extent} px; the video's "
                          f"own {reference:.4g} px)" if reference else f"{axis} focal {focal:.4g} px")
            break
    return out


def run_unusable_cameras(run_dir: str | Path, upto: str = "refine", intrinsics: bool = True) -> dict[int, str]:
    """unusable_frames over a run's frames with the cameras the stages after `upto` use (refine_outputs) and
    their intrinsics (stages/intrinsics.py: known, else self-calibrated, else predicted)."""
    from ghost_pipe.stages import refine_outputs
    from ghost_pipe.stages.intrinsics import frame_intrinsics
    from ghost_pipe.stages.stream_outputs import read_stream_table
    table = read_stream_table(run_dir)
    _, world_from_cam = refine_outputs.cameras(run_dir, table, upto)
    cams = frame_intrinsics(run_dir, table) if intrinsics else None
    return unusable_frames(table.column("frame_index").to_pylist(), world_from_cam,
                           cams.K if cams else None, cams.sizes if cams else None)


def describe_frames(frames: list[int]) -> str:
    """[146, 148, 149, 150] -> "146, 148-150"."""
    runs: list[list[int]] = []
    for f in sorted(frames):
        if runs and f == runs[-1][-1] + 1:
            runs[-1].append(f)
        else:
            runs.append([f])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)
