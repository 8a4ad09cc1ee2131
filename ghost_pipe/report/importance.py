"""Where the model looked: the GHOST score of each patch beside the frame (the GHOST paper's Figure 3), and the
frame-level importance over the whole run.

Scores come from `ghost_pipe.eviction.ghost.ghost_scores` on the signals the stream stage stored per frame
(`stream/signals/`). A patch of frame u is scored as at the eviction right after it (t = u + 1) against every
frame seen up to then, as if none had been evicted: the max-normalisations then run over frames 0..u. (At a
real eviction they run over the frames the layer still holds, which differ per layer and are recorded only
as bins; the ranking inside one frame is the same either way, only the frame-level factor's scale differs.)
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import torch

from ghost_pipe.eviction.ghost import GhostWeights, ghost_scores
from ghost_pipe.eviction.signals import SignalTable
from ghost_pipe.report.data import RunData
from ghost_pipe.report.plotting import Plot, Skipped, frame_axis, new_figure, pick_frames, styled
from ghost_pipe.stages.decoded_frames import load_rgb

FRAMES_SHOWN = 4
PATCH_START = 5   # token 0 camera, 1..4 registers, patches from 5 (the model's patch_start_idx)


class Signals:
    """The stored signals of a run as arrays: frames [n], scalars [n, 2] (s_cam, s_geo), patches [n, 3, N_p]."""

    def __init__(self, table) -> None:
        n = table.num_rows
        self.frames = table.column("frame_index").to_numpy()
        self.scalars = np.stack([table.column("s_cam").to_numpy(), table.column("s_geo").to_numpy()], axis=1)
        self.grid = (int(table.column("grid_h")[0].as_py()), int(table.column("grid_w")[0].as_py()))
        self.patches = np.stack([table.column(name).combine_chunks().flatten().to_numpy().reshape(n, -1)
                                 for name in ("s_sal", "conf_depth", "conf_points")], axis=1).astype(np.float32)

    def table_upto(self, u: int) -> tuple[SignalTable, int]:
        """A SignalTable of frames 0..u (as the policy holds it) and the row count."""
        rows = int(np.searchsorted(self.frames, u, side="right"))
        table = SignalTable()
        table.load_state_dict({"frame": torch.from_numpy(self.frames[:rows].astype(np.int64)),
                               "scalars": torch.from_numpy(self.scalars[:rows].astype(np.float32)),
                               "patches": torch.from_numpy(self.patches[:rows]),
                               "num_patches": self.patches.shape[2]})
        return table, rows

    def row(self, u: int) -> int:
        i = int(np.searchsorted(self.frames, u))
        if i >= len(self.frames) or self.frames[i] != u:
            raise KeyError(u)
        return i


def weights_of(run: RunData) -> GhostWeights:
    """The run's GHOST weights (its policy parameters when it ran ghost), else the paper's defaults."""
    params = run.job.get("stream", {}).get("policy_params", {}) if run.policy == "ghost" else {}
    known = {f.name for f in fields(GhostWeights)}
    return GhostWeights(**{k: float(v) for k, v in params.items() if k in known})


def patch_scores(signals: Signals, u: int, w: GhostWeights) -> np.ndarray:
    """phi of frame u's patches [grid_h, grid_w], scored at t = u + 1 against frames 0..u (module docstring)."""
    table, rows = signals.table_upto(u)
    num_patches = signals.patches.shape[2]
    frame_index = torch.from_numpy(signals.frames[:rows].astype(np.int64)).repeat_interleave(num_patches)
    token_index = (PATCH_START + torch.arange(num_patches)).repeat(rows)
    phi = ghost_scores(frame_index, token_index, table, u + 1, w, patch_start=PATCH_START)
    return phi[-num_patches:].numpy().reshape(signals.grid)


def frame_importance_values(signals: Signals, t: int, w: GhostWeights) -> np.ndarray:
    """F(u) of every stored frame at time t (paper s.4, frame-level term), normalised by its max."""
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    f = (w.w_cam * sig(signals.scalars[:, 0]) + w.w_geo * sig(signals.scalars[:, 1])
         + w.w_temp * sig(signals.frames / t))
    return f / max(f.max(), 1e-8)


def _source_note(run: RunData) -> str:
    if run.policy == "ghost":
        return "Signals as the ghost policy stored and used them"
    return (f"This run used policy {run.policy!r}: these are the signals GHOST would have used, computed by the "
            "same functions from the same outputs")


def _signals(run: RunData) -> Signals:
    table = run.signals()
    if table is None or table.num_rows == 0:
        raise Skipped("no per-frame signals (stream/signals/) in this run: it was streamed before they were recorded")
    return Signals(table)


@styled
def token_importance(run: RunData) -> Plot:
    signals = _signals(run)
    w = weights_of(run)
    shown = [u for u in pick_frames(run.num_frames, FRAMES_SHOWN) if u in set(signals.frames.tolist())]
    phis = [patch_scores(signals, u, w) for u in shown]
    f_norm = frame_importance_values(signals, int(signals.frames.max()) + 1, w)
    sal = [signals.patches[signals.row(u), 0] for u in shown]
    sal_hi = max(float(s.max()) for s in sal) or 1.0
    titles = ("frame", "GHOST score phi", "saliency s_sal", "depth conf c_d", "point conf c_p")
    fig = new_figure(11.0, 1.9 * len(shown) + 0.9)
    axes = fig.subplots(len(shown), 5, squeeze=False)
    gh, gw = signals.grid
    ims = [None] * 5
    for i, u in enumerate(shown):
        rgb = load_rgb(run.image_path(u))
        h, w_px = rgb.shape[:2]
        extent = (0, w_px, h, 0)             # the patch grid spans the model-resolution frame
        row = signals.patches[signals.row(u)]
        axes[i, 0].imshow(rgb)
        axes[i, 0].set_ylabel(f"frame {u}\nF/max F {f_norm[signals.row(u)]:.2f}")
        axes[i, 1].imshow(rgb, alpha=0.35)
        # Per-frame scale (robust: the replicate-padded corner patch has zero saliency): the pattern inside
        # the frame is what decides which of its patches survive; the frame-level factor is in the row label.
        lo, hi = np.percentile(phis[i], [2, 98])
        ims[1] = axes[i, 1].imshow(phis[i], cmap="jet", vmin=lo, vmax=max(hi, lo + 1e-6), alpha=0.75,
                                   extent=extent, interpolation="nearest")
        fig.colorbar(ims[1], ax=axes[i, 1], fraction=0.05, pad=0.02)
        ims[2] = axes[i, 2].imshow(row[0].reshape(gh, gw), cmap="magma", vmin=0, vmax=sal_hi, extent=extent,
                                   interpolation="nearest")
        ims[3] = axes[i, 3].imshow(row[1].reshape(gh, gw), cmap="viridis", vmin=0, vmax=1, extent=extent,
                                   interpolation="nearest")
        ims[4] = axes[i, 4].imshow(row[2].reshape(gh, gw), cmap="viridis", vmin=0, vmax=1, extent=extent,
                                   interpolation="nearest")
        for j, ax in enumerate(axes[i]):
            ax.set_xlim(0, w_px)
            ax.set_ylim(h, 0)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.grid(False)
            if i == 0:
                ax.set_title(titles[j])
    for j in range(2, 5):
        fig.colorbar(ims[j], ax=axes[:, j].tolist(), location="bottom", shrink=0.8, pad=0.02, aspect=30)
    caption = (f"{_source_note(run)}. phi of each patch of frame u, scored as at the eviction right after it "
               f"(t = u + 1) against every frame seen up to u as if none had been evicted (weights w_f={w.w_f}, "
               f"w_k={w.w_k}, w_sal={w.w_sal}, w_dc={w.w_dc}, w_pc={w.w_pc}); each phi panel has its own "
               f"colour scale (2nd-98th percentile of that frame; higher = kept longer), the row label gives the "
               f"frame-level factor F/max F at the end of the run. Saliency and confidences (1 - 1/conf) are "
               f"per patch of the {gh} x {gw} grid, one scale for all frames.")
    return Plot(fig, caption)


@styled
def frame_importance(run: RunData) -> Plot:
    signals = _signals(run)
    w = weights_of(run)
    t = int(signals.frames.max()) + 1
    f_norm = frame_importance_values(signals, t, w)
    fig = new_figure(7.6, 4.2)
    ax_cam, ax_geo, ax_f = fig.subplots(3, 1, sharex=True)
    ax_cam.plot(signals.frames, signals.scalars[:, 0], color="#4C72B0", lw=1)
    ax_cam.set_ylabel("s_cam")
    ax_geo.plot(signals.frames, signals.scalars[:, 1], color="#55A868", lw=1)
    ax_geo.set_ylabel("s_geo")
    ax_f.plot(signals.frames, f_norm, color="#C44E52", lw=1.2)
    ax_f.set_ylabel("F / max F")
    for u in pick_frames(run.num_frames, FRAMES_SHOWN):
        ax_f.axvline(u, color="0.6", ls=":", lw=0.8)
    ax_cam.set_title("Frame-level importance: pose change, depth-gradient variance, and F at the last frame")
    frame_axis(ax_f, run.num_frames)
    return Plot(fig, f"{_source_note(run)}. F(u) = w_cam sig(s_cam) + w_geo sig(s_geo) + w_temp sig(u / t) at "
                     f"t = {t} (the end of the run), normalised by its maximum over all frames; dotted lines mark "
                     "the frames shown in the token heatmaps.")
