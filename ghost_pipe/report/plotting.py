"""Shared figure plumbing: matplotlib Figures on the Agg canvas (no pyplot, no display, no global state),
one style, and the helpers every figure family uses."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

DPI = 110
MIB = 2 ** 20
STYLE = {"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
         "axes.grid": True, "grid.alpha": 0.3, "axes.spines.top": False, "axes.spines.right": False}


class Skipped(Exception):
    """A figure this run has no data for; the message says why (shown in the HTML instead of the figure)."""


@dataclass
class Plot:
    """A drawn figure and what the HTML says under it."""

    figure: Figure
    caption: str


def new_figure(width: float, height: float) -> Figure:
    """A figure on its own Agg canvas (call inside a `styled` function so the report's style applies)."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def styled(func):
    """Run a figure function under the report's rc style (rc settings apply when artists are created)."""
    import functools

    import matplotlib

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(STYLE):
            return func(*args, **kwargs)
    return wrapper


def save_png(fig: Figure, path: Path) -> None:
    fig.savefig(path, format="png", dpi=DPI, facecolor="white")


def pick_frames(num_frames: int, count: int) -> list[int]:
    """`count` frames spread evenly over the run, first and last included."""
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, min(count, num_frames))})


def rolling_median(values: np.ndarray, window: int) -> np.ndarray:
    if len(values) < 3 or window < 3:
        return values.astype(float)
    half = window // 2
    padded = np.pad(values.astype(float), half, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1), axis=-1)


def frame_axis(ax, num_frames: int) -> None:
    ax.set_xlabel("frame")
    ax.set_xlim(0, max(num_frames - 1, 1))
