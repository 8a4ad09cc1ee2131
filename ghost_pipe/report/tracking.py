"""The report's figures of the track stage (stages/track.py): how the focal length was found, and what the
cameras made of the scene beside the ground truth.

    calibration(run)   the photometric residual against the focal tried (the self-calibration's curve), the
                       focal found, the model's own median and the truth where the input has one
    cloud_top_down(run) fused.ply seen from above beside the input's GT cloud (synthetic scenes carry one),
                       the fused cloud put in the GT's world by the camera centres (Umeyama Sim(3))
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ghost_pipe.io.run_folder import FUSED_PLY, TRACK_SUMMARY
from ghost_pipe.report.data import RunData, gt_camera_centres
from ghost_pipe.report.geometry import cameras_name, predicted_centres, refined_centres, umeyama
from ghost_pipe.report.plotting import Plot, Skipped, new_figure, styled

GT_CLOUD = "gt_cloud.ply"          # beside a synthetic scene's frames (datasets/synthetic.py write_scene)
MAX_POINTS = 60_000                # drawn per cloud: a seeded sample, enough to see walls and objects


def track_summary(run: RunData) -> dict:
    path = run.run_dir / TRACK_SUMMARY
    if not path.is_file():
        raise Skipped("the track stage has not run (no track/track.json)")
    return json.loads(path.read_text())


def true_focal(run: RunData) -> float | None:
    """The input's own focal at the source resolution where it says (a synthetic scene's scene.json)."""
    source = Path(run.frames_meta.get("source_path", ""))
    for folder in (source, source.parent):
        scene = folder / "scene.json"
        if scene.is_file():
            return float(json.loads(scene.read_text())["intrinsic"][0][0])
    return None


@styled
def calibration(run: RunData) -> Plot:
    track = track_summary(run)
    camera = track.get("intrinsics") or {}
    if camera.get("method") == "known":
        raise Skipped(f"the job's known intrinsics were used ({camera.get('origin')}): nothing was calibrated")
    curve = camera.get("curve") or []
    if not curve:
        raise Skipped("no self-calibration record in track/track.json")
    focal = np.array([c["focal_px"] for c in curve])
    residual = np.array([np.nan if c["residual"] is None else c["residual"] for c in curve])
    fig = new_figure(6.5, 3.4)
    ax = fig.subplots()
    ax.semilogx(focal, residual, "o-", ms=4, lw=1.2, label="mean residual of the pairs")
    ax.axvline(camera["focal_px"], color="tab:green", lw=1.5, label=f"found {camera['focal_px']:.1f} px")
    model = camera.get("model_median_focal_px")
    if model:
        ax.axvline(model, color="tab:red", ls=":", lw=1.2, label=f"camera head (median) {model:.1f} px")
    truth = true_focal(run)
    if truth:
        ax.axvline(truth, color="k", ls="--", lw=1, label=f"true {truth:.1f} px")
    ax.set_xlabel("focal length (source pixels)")
    ax.set_ylabel("photometric residual (0-1)")
    ax.legend(loc="best")
    failed = track.get("failed_frames") or []
    caption = (f"Self-calibration: {len(camera.get('pairs') or [])} frame pairs aligned at each of {len(curve)} "
               f"focal lengths (a coarse grid over the field of view, then a golden-section search); the least "
               f"residual at {camera['focal_px']:.1f} px ({camera.get('fov_deg', float('nan')):.1f} deg across)"
               + (f", the truth {truth:.1f} px ({100 * (camera['focal_px'] / truth - 1):+.1f} %)" if truth else "")
               + f". Cameras: {track['source']} ({track['source_reason']}). "
               + (f"{len(failed)} of {track['frames']} frames' edges failed their checks and fell back: frames "
                  f"{', '.join(map(str, failed[:20]))}{', ...' if len(failed) > 20 else ''}." if failed
                  else f"All {track['frames'] - 1} edges passed their checks."))
    return Plot(fig, caption)


def _read_points(path: Path) -> np.ndarray:
    import open3d as o3d
    return np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)


def _sample(points: np.ndarray) -> np.ndarray:
    if len(points) <= MAX_POINTS:
        return points
    return points[np.sort(np.random.default_rng(0).choice(len(points), MAX_POINTS, replace=False))]


@styled
def cloud_top_down(run: RunData) -> Plot:
    source = Path(run.frames_meta.get("source_path", ""))
    gt_path = next((p for p in (source / GT_CLOUD, source.parent / GT_CLOUD) if p.is_file()), None)
    if gt_path is None:
        raise Skipped("the input has no GT cloud to compare with (a synthetic scene's gt_cloud.ply)")
    if not (run.run_dir / FUSED_PLY).is_file():
        raise Skipped("no fused.ply yet (the fuse stage has not run)")
    gt_centres = gt_camera_centres(run)
    if isinstance(gt_centres, str):
        raise Skipped(gt_centres)
    frames, centres = gt_centres
    pred = refined_centres(run)
    pred = predicted_centres(run) if pred is None else pred
    ok = np.isfinite(pred[frames]).all(axis=1)
    if ok.sum() < 3:
        raise Skipped("fewer than 3 finite camera centres to put the cloud in the GT's world")
    s, R, t = umeyama(pred[frames][ok], centres[ok])
    fused = _sample(_read_points(run.run_dir / FUSED_PLY))
    fused = s * fused @ R.T + t
    gt = _sample(_read_points(gt_path))
    # The GT world is y-up (datasets/synthetic.py): from above is x against z.
    fig = new_figure(9.0, 4.2)
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    for ax, (title, pts) in zip(axes, ((f"fused ({cameras_name(run)} cameras)", fused), ("ground truth", gt))):
        ax.scatter(pts[:, 0], pts[:, 2], s=0.2, c=pts[:, 1], cmap="viridis", rasterized=True)
        ax.plot(centres[:, 0], centres[:, 2], "k-", lw=0.8)
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal", adjustable="box")
    axes[0].set_ylabel("z (m)")
    lo, hi = np.percentile(gt[:, [0, 2]], [0.5, 99.5], axis=0)
    pad = 0.1 * (hi - lo)
    axes[0].set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    axes[0].set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    return Plot(fig, f"The fused cloud from above beside the scene's GT cloud (colour: height), the GT camera path "
                     f"in black; the fused cloud put in the GT's world by a Sim(3) of its camera centres onto the "
                     f"GT's over {int(ok.sum())} frames (no ICP). {len(fused):,} and {len(gt):,} points drawn.")
