"""Memory and time over the run: KV bytes (global layers + camera head) against the budget and a full cache,
positions held by each global layer against its budget, the camera head's cache, the model step time."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.ticker import MaxNLocator

from ghost_pipe.eviction.camera import measured_cost
from ghost_pipe.report.data import NO_KV_CACHE, RunData
from ghost_pipe.report.plotting import MIB, Plot, Skipped, frame_axis, new_figure, rolling_median, styled


def bytes_per_position(run: RunData) -> float | None:
    """Bytes of one cached position of one global layer (K and V, all heads), from the run's own numbers."""
    kv, cam, tokens = run.column("kv_bytes"), run.column("camera_kv_bytes"), run.column("kv_tokens")
    if cam is None or tokens is None or tokens[-1] <= 0:
        return None
    return float(kv[-1] - cam[-1]) / float(tokens[-1])


def layer_budgets(run: RunData) -> np.ndarray | None:
    """Each global layer's budget at the last recorded moment (None: unbounded or not recorded)."""
    r = run.retention
    if r is None:
        return None
    last = r["frames_seen"] == r["frames_seen"].max()
    layers, budgets = r["layer"][last], r["budget"][last]
    out = np.full(int(layers.max()) + 1, -1, dtype=np.int64)
    out[layers] = budgets
    return None if (out < 0).all() else out


@styled
def kv_memory(run: RunData) -> Plot:
    f = run.stream["frame_index"]
    kv, cam, tokens = run.column("kv_bytes"), run.column("camera_kv_bytes"), run.column("kv_tokens")
    fig = new_figure(7.6, 3.4)
    ax = fig.add_subplot()
    if cam is not None:
        ax.stackplot(f, (kv - cam) / MIB, cam / MIB, labels=["global layers", "camera head"],
                     colors=["#4C72B0", "#DD8452"], alpha=0.85)
    else:
        ax.plot(f, kv / MIB, color="#4C72B0", label="all KV")
    notes = [f"peak {kv.max() / MIB:.1f} MiB, final {kv[-1] / MIB:.1f} MiB"]
    bpp = bytes_per_position(run)
    budget = int(run.job.get("stream", {}).get("budget", 0) or 0)
    if bpp and budget > 0:
        ax.axhline(budget * bpp / MIB, color="k", ls="--", lw=1, label=f"budget ({budget:,} positions)")
    if bpp and tokens is not None and tokens[0] > 0:
        # Frame 0 is held in full by every layer: its positions are one frame's worth of the full cache.
        full = (f + 1) * float(tokens[0]) * bpp + (cam if cam is not None else 0)
        if full[-1] > kv[-1] * 1.02:
            ax.plot(f, full / MIB, color="0.4", ls=":", lw=1.2, label="full cache (no eviction)")
            notes.append(f"a full cache would hold {full[-1] / MIB:.1f} MiB at the last frame "
                         f"({full[-1] / max(kv[-1], 1):.1f}x)")
    ax.set_ylabel("KV cache (MiB)")
    ax.set_title("KV memory held after each frame")
    frame_axis(ax, len(f))
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper left")
    return Plot(fig, "; ".join(notes) + ".")


@styled
def retained_tokens(run: RunData) -> Plot:
    if run.oracle:
        raise Skipped(f"{NO_KV_CACHE}, so no positions per layer")
    f = run.stream["frame_index"]
    per_layer = run.column("kv_layer_tokens")
    budgets = layer_budgets(run)
    r = run.retention
    if per_layer is None and r is None:
        raise Skipped("positions per layer were not recorded by this run (made before kv_layer_tokens and the "
                      "retention record existed)")
    fig = new_figure(7.6, 5.2)
    top, bottom = fig.subplots(2, 1, height_ratios=[3, 2], sharex=True)
    if per_layer is not None:
        num_layers = per_layer.shape[1]
    else:
        num_layers = int(r["layer"].max()) + 1
    cmap, norm = colormaps["viridis"], Normalize(0, max(num_layers - 1, 1))
    if per_layer is not None:
        for layer in range(num_layers):
            top.plot(f, per_layer[:, layer], color=cmap(norm(layer)), lw=1.2, alpha=0.9)
    else:
        moments = r["bin"] == 0
        for layer in range(num_layers):
            sel = moments & (r["layer"] == layer)
            top.plot(r["frames_seen"][sel] - 1, r["layer_positions"][sel], "o-", color=cmap(norm(layer)), ms=3)
    if budgets is not None:
        for value in np.unique(budgets[budgets >= 0]):
            layers_at = np.flatnonzero(budgets == value)
            top.axhline(value, color=cmap(norm(layers_at.mean())), ls="--", lw=0.9)
        top.text(0.01, 0.97, "dashed: layer budgets", transform=top.transAxes, va="top", fontsize=8, color="0.3")
    top.set_ylabel("positions held")
    top.set_ylim(bottom=0)
    top.set_title("Retained positions per global layer")
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=top, label="layer", pad=0.01)
    bar.locator = MaxNLocator(integer=True)
    bar.update_ticks()
    if per_layer is not None:
        if budgets is not None:
            fill = per_layer / np.where(budgets > 0, budgets, per_layer.max(axis=0).clip(min=1))[None, :]
            label, vmax = "positions / budget", 1.0
        else:
            fill = per_layer / max(per_layer.max(), 1)
            label, vmax = "positions / max", 1.0
        im = bottom.imshow(fill.T, aspect="auto", origin="lower", cmap="magma", vmin=0, vmax=vmax,
                           extent=(-0.5, len(f) - 0.5, -0.5, num_layers - 0.5), interpolation="nearest")
        fig.colorbar(im, ax=bottom, label=label, pad=0.01)
        bottom.set_ylabel("layer")
        bottom.yaxis.set_major_locator(MaxNLocator(integer=True))
        bottom.grid(False)
    else:
        bottom.set_visible(False)
    frame_axis(bottom if per_layer is not None else top, len(f))
    if per_layer is not None:
        held = per_layer[-1]
        caption = (f"after the last frame {_each(held, 'the layers hold', 'every layer holds')} positions"
                   + (f" of {_each(budgets, 'budgets', 'a budget of')}" if budgets is not None else " (no budget)"))
    else:
        caption = "positions per layer at chunk ends (per-frame counts were not recorded by this run)"
    return Plot(fig, caption + ".")


@styled
def step_time(run: RunData) -> Plot:
    f = run.stream["frame_index"]
    ms = run.stream["step_ms"].astype(float)
    fig = new_figure(7.6, 3.0)
    ax = fig.add_subplot()
    ax.plot(f, ms, color="#8C8C8C", lw=0.8, alpha=0.8, label="step")
    window = max(5, len(f) // 50) | 1
    ax.plot(f, rolling_median(ms, window), color="#C44E52", lw=1.5, label=f"rolling median ({window} frames)")
    chunks = run.stream["chunk_index"]
    for start in f[1:][np.diff(chunks) != 0]:
        ax.axvline(start - 0.5, color="0.75", lw=0.6, zorder=0)
    ax.set_ylabel("model step (ms)")
    ax.set_yscale("log" if ms.max() > 20 * max(np.median(ms), 1e-9) else "linear")
    ax.set_title("Model step time per frame (thin vertical lines: chunk boundaries)")
    frame_axis(ax, len(f))
    ax.legend(loc="upper right")
    med, p90 = np.median(ms), np.percentile(ms, 90)
    return Plot(fig, f"median {med:.1f} ms ({1000 / med:.2f} frames/s), p90 {p90:.1f} ms, max {ms.max():.1f} ms "
                     f"(frame {int(f[np.argmax(ms)])}); wall time of model.step only, not decoding or writing.")


@styled
def camera_cache(run: RunData) -> Plot:
    cam = run.column("camera_kv_bytes")
    if cam is None:
        raise Skipped("the camera head's cache was not recorded by this run (made before camera_kv_bytes existed)")
    f = run.stream["frame_index"]
    fig = new_figure(7.6, 2.8)
    ax = fig.add_subplot()
    unit, scale = ("MiB", MIB) if cam.max() >= 10 * MIB else ("KiB", 2 ** 10)
    ax.plot(f, cam / scale, color="#DD8452", lw=1.5)
    ax.fill_between(f, cam / scale, color="#DD8452", alpha=0.2)
    ax.set_ylabel(f"camera-head cache ({unit})")
    ax.set_title("Camera-head trunk cache")
    ax.set_ylim(bottom=0)
    frame_axis(ax, len(f))
    bound = int(run.job.get("stream", {}).get("camera_frames", 0) or 0)
    growth = (cam[-1] - cam[0]) / max(len(f) - 1, 1) / 2 ** 10
    rule = (f"bounded to the anchor frame + the newest {bound} frames" if bound else
            "unbounded (official): every refinement iteration of every frame is kept")
    caption = f"{rule}; final {cam[-1] / 2 ** 10:,.0f} KiB, {growth:,.1f} KiB per frame on average."
    cost = measured_cost(bound)
    if bound and len(f) > bound + 1 and cost:
        caption += " " + cost
    elif bound:
        caption += f" This run ({len(f):,} frames) never reached the bound: its poses are the unbounded ones."
    return Plot(fig, caption)


def _each(values: np.ndarray, ranged: str, same: str) -> str:
    """"the layers hold 3,002-3,084" across layers, "every layer holds 3,084" when they are all the same."""
    low, high = int(np.min(values)), int(np.max(values))
    return f"{same} {low:,}" if low == high else f"{ranged} {low:,}-{high:,}"
