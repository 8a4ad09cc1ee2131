"""Where the camera went and what it saw: the predicted trajectory (top-down and side views, coloured by time,
with the GT trajectory Sim(3)-aligned to it when the input has GT poses; after the refine stage, the refined
trajectory with the stream's in grey and the loops accepted and rejected), and depth / confidence previews."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize

from ghost_pipe.report.data import RunData, gt_camera_centres
from ghost_pipe.report.plotting import Plot, new_figure, pick_frames, styled
from ghost_pipe.stages.decoded_frames import load_rgb
from ghost_pipe.stages import refine_outputs
from ghost_pipe.stages.stream_outputs import iter_frames

FRAMES_SHOWN = 4
# World = the first frame's camera, OpenCV axes (x right, y down, z forward): top-down looks along +y (down),
# the side view has z forward to the right and up (-y) upwards.
VIEWS = (("top-down", 0, 2, "x (right)", "z (forward)", 1.0), ("side", 2, 1, "z (forward)", "height (-y)", -1.0))


def predicted_centres(run: RunData) -> np.ndarray:
    """The stream's camera centres, as the model predicted them."""
    return np.asarray(run.stream["world_from_cam"], dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]


def refined_centres(run: RunData) -> np.ndarray | None:
    """The camera centres the later stages used (frame order): refine's, else the track stage's; None when
    neither replaced the camera head's."""
    refinement = refine_outputs.load(run.run_dir)
    return None if refinement is None else np.linalg.inv(refinement.cam_from_world)[:, :3, 3]


def cameras_name(run: RunData) -> str:
    """Whose cameras the run's later stages used: "refined", "tracked" or "predicted" (the camera head's)."""
    refinement = refine_outputs.load(run.run_dir)
    return "predicted" if refinement is None else "refined" if refinement.stage == "refine" else "tracked"


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising ||dst - (s R src + t)||^2 (Umeyama 1991); translation only when the
    source does not move."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum() / len(src))
    if var_s < 1e-12:
        return 1.0, np.eye(3), mu_d - mu_s
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s)
    return s, R, mu_d - s * R @ mu_s


@styled
def trajectory(run: RunData) -> Plot:
    stream = predicted_centres(run)
    refined = refined_centres(run)
    pred = stream if refined is None else refined
    loops = refine_outputs.read_loops(run.run_dir) if refined is not None else []
    n = len(pred)
    gt = gt_camera_centres(run)
    note = ""
    gt_aligned = None
    if isinstance(gt, str):
        note = f"no GT trajectory: {gt}."
    else:
        frames, centres = gt
        s, R, t = umeyama(centres, pred[frames])
        gt_aligned = (frames, (s * (R @ centres.T)).T + t)
        # The ATE is the evaluate stage's (metrics.json: every frame, in metres), the one the tables show.
        measured = (run.metrics or {}).get("trajectory") or {}
        note = f"GT (black, dashed) Sim(3)-aligned to the prediction over {len(frames)} frames"
        if measured.get("ate_rmse") is not None:
            note += f"; ATE {measured['ate_rmse']:.4f} m over {measured['frames']} frames (metrics.json)"
        note += "."
    fig = new_figure(9.0, 4.0)
    axes = fig.subplots(1, 2)
    cmap, norm = colormaps["viridis"], Normalize(0, max(n - 1, 1))
    for ax, (title, i, j, xlabel, ylabel, sign) in zip(axes, VIEWS):
        x, y = pred[:, i], sign * pred[:, j]
        segments = np.stack([np.stack([x[:-1], y[:-1]], 1), np.stack([x[1:], y[1:]], 1)], 1)
        lines = LineCollection(segments, cmap=cmap, norm=norm, lw=1.8)
        lines.set_array(np.arange(n - 1) + 0.5)
        ax.add_collection(lines)
        points = ax.scatter(x, y, c=np.arange(n), cmap=cmap, norm=norm, s=10, zorder=3)
        ax.scatter(x[:1], y[:1], marker="^", s=60, c="white", edgecolors="k", zorder=4, label="first frame")
        if gt_aligned is not None:
            g = gt_aligned[1]
            ax.plot(g[:, i], sign * g[:, j], "k--", lw=1, label="GT (aligned)")
        if refined is not None:
            finite = np.isfinite(stream).all(axis=1)
            ax.plot(stream[finite, i], sign * stream[finite, j], color="0.6", lw=1, label="camera head")
            for k, lp in enumerate(loops):
                a, b = pred[lp["query_frame"]], pred[lp["match_frame"]]
                style = dict(color="tab:green", lw=1.2) if lp["accepted"] else dict(color="tab:red", lw=0.8, ls=":")
                first = k == next(m for m, o in enumerate(loops) if o["accepted"] == lp["accepted"])
                ax.plot([a[i], b[i]], [sign * a[j], sign * b[j]], zorder=5,
                        label=("loop accepted" if lp["accepted"] else "loop rejected") if first else None, **style)
        ax.set_title(f"{title} view")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.legend(loc="best")
    fig.colorbar(points, ax=axes.tolist(), label="frame", pad=0.01)
    what = cameras_name(run)
    fig.suptitle(f"Camera trajectory ({what} camera centres, world = first frame's camera)")
    length = float(np.linalg.norm(np.diff(pred, axis=0), axis=1).sum())
    if what == "tracked":
        note += " Tracked from the model's depth (the track stage); the camera head's own trajectory in grey."
    if loops:
        accepted = sum(lp["accepted"] for lp in loops)
        rejected = [lp for lp in loops if not lp["accepted"]]
        reasons = "; ".join(f"{lp['query_frame']}-{lp['match_frame']}: {lp['reason']}" for lp in rejected[:5])
        note += (f" Refined by loop closure: {accepted} loops accepted (green), {len(rejected)} rejected (red"
                 f"{', e.g. ' + reasons if reasons else ''}); the camera head's trajectory in grey.")
    return Plot(fig, f"{n} frames, path length {length:.3f} {run.units}"
                     f"{' (scale normalised)' if run.units == 'model units' else ''}. {note}")


@styled
def depth_previews(run: RunData) -> Plot:
    shown = pick_frames(run.num_frames, FRAMES_SHOWN)
    wanted = [int(run.stream["frame_index"][u]) for u in shown]
    maps = [(np.asarray(f.arrays["depth"], np.float32), np.asarray(f.arrays["depth_conf"], np.float32),
             np.asarray(f.arrays["points_conf"], np.float32))
            for f in iter_frames(run.run_dir, ("depth", "depth_conf", "points_conf"), frames=wanted)]
    depths = np.concatenate([m[0][np.isfinite(m[0])].ravel() for m in maps])
    d_lo, d_hi = np.percentile(depths, [2, 98]) if depths.size else (0.0, 1.0)
    fig = new_figure(9.0, 1.8 * len(shown) + 0.9)
    axes = fig.subplots(len(shown), 4, squeeze=False)
    titles = ("frame", "depth", "depth confidence", "point confidence")
    ims = [None] * 4
    for i, (u, (depth, dconf, pconf)) in enumerate(zip(shown, maps)):
        axes[i, 0].imshow(load_rgb(run.image_path(u)))
        axes[i, 0].set_ylabel(f"frame {u}")
        ims[1] = axes[i, 1].imshow(depth, cmap="turbo", vmin=d_lo, vmax=d_hi)
        # conf = 1 + exp(x) >= 1; 1 - 1/conf = sigmoid(x) maps it to [0, 1], the scale GHOST's signals use.
        ims[2] = axes[i, 2].imshow(1.0 - 1.0 / dconf, cmap="viridis", vmin=0, vmax=1)
        ims[3] = axes[i, 3].imshow(1.0 - 1.0 / pconf, cmap="viridis", vmin=0, vmax=1)
        for j, ax in enumerate(axes[i]):
            ax.set_xticks([])
            ax.set_yticks([])
            ax.grid(False)
            if i == 0:
                ax.set_title(titles[j])
    fig.colorbar(ims[1], ax=axes[:, 1].tolist(), location="bottom", shrink=0.9, pad=0.02, aspect=30,
                 label=f"depth ({run.units})")
    fig.colorbar(ims[3], ax=axes[:, 2:].ravel().tolist(), location="bottom", shrink=0.6, pad=0.02, aspect=40,
                 label="1 - 1/conf")
    return Plot(fig, f"frames {', '.join(map(str, shown))}: predicted depth (one colour scale, the 2nd-98th "
                     f"percentile of the shown frames: {d_lo:.3f}-{d_hi:.3f}) and the depth and point heads' "
                     "confidences mapped to [0, 1].")
