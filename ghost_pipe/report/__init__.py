"""The run report (`ghost-pipe report JOB`): what the cache kept and why, as pictures.

    <run>/report/index.html          one self-contained page (no scripts, no network), the figures by name
                 kv_memory.png       KV bytes (global layers + camera head) over frames, budget, full cache
                 retained_tokens.png positions held by each global layer over frames, with its budget
                 camera_cache.png    the camera head's trunk cache over frames
                 step_time.png       model step time over frames
                 retention_map.png   layers x source-frame bins: share of retained positions, several moments
                 token_importance.png the GHOST score of each patch beside the frame, a few frames
                 frame_importance.png s_cam, s_geo and the frame-level importance F over the run
                 trajectory.png      camera centres top-down and side, coloured by time, GT when there is one
                 calibration.png     the track stage's self-calibration: residual against focal length
                 cloud_top_down.png  fused.ply from above beside the input's GT cloud (synthetic scenes)
                 depth_previews.png  depth and confidences of a few frames

Reads a run folder only (works on a running job too: it draws the chunks written so far). The folder is
built under a temporary name and renamed into place, so `report/` is always a complete report. A package at
the stages' level: it reads stage outputs (ghost_pipe.stages), signals code (ghost_pipe.eviction) and readers
(ghost_pipe.datasets, for GT poses); the CLI and the demo call it.
"""

from __future__ import annotations

import os
import shutil
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ghost_pipe.report import geometry, importance, memory, retention, tracking
from ghost_pipe.io.run_folder import REPORT_DIR
from ghost_pipe.report.data import ReportError, RunData, load_run
from ghost_pipe.report.html import FigureEntry, render

INDEX = "index.html"


# (file stem, page section, title, drawing function RunData -> Plot), in page order.
FIGURES: tuple[tuple[str, str, str, Callable], ...] = (
    ("kv_memory", "memory", "KV memory over frames", memory.kv_memory),
    ("retained_tokens", "memory", "Retained positions per layer", memory.retained_tokens),
    ("camera_cache", "memory", "Camera-head cache", memory.camera_cache),
    ("step_time", "memory", "Step time", memory.step_time),
    ("retention_map", "retention", "Retention map: layers x source frames", retention.retention_map),
    ("token_importance", "importance", "Token importance (GHOST score per patch)", importance.token_importance),
    ("frame_importance", "importance", "Frame-level importance", importance.frame_importance),
    ("trajectory", "geometry", "Camera trajectory", geometry.trajectory),
    ("calibration", "geometry", "Self-calibrated focal length", tracking.calibration),
    ("cloud_top_down", "geometry", "The fused cloud from above, beside the ground truth", tracking.cloud_top_down),
    ("depth_previews", "geometry", "Depth and confidence", geometry.depth_previews),
)
FIGURE_NAMES = tuple(f[0] for f in FIGURES)


@dataclass
class ReportResult:
    folder: Path
    index: Path
    entries: list[FigureEntry]

    @property
    def figures(self) -> list[Path]:
        return [self.folder / e.file for e in self.entries if e.file]

    @property
    def skipped(self) -> list[str]:
        return [f"{e.name}: {e.skipped}" for e in self.entries if e.skipped]

    @property
    def failed(self) -> list[str]:
        return [f"{e.name}: {e.failed}" for e in self.entries if e.failed]


def write_report(run_dir: str | Path, out: str | Path | None = None, show_progress: bool | None = None) -> ReportResult:
    """Draw the report of a run folder into `out` (default `<run>/report/`). A figure without data is
    skipped with a note on the page; one whose drawing fails is noted too (`ReportResult.failed`) and the
    rest is still written. ReportError when the folder has no stream outputs."""
    from tqdm import tqdm

    from ghost_pipe.io.atomic import commit_dir
    from ghost_pipe.report.plotting import Skipped, save_png

    run_dir = Path(run_dir)
    run: RunData = load_run(run_dir)
    final = Path(out) if out else run_dir / REPORT_DIR
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    entries: list[FigureEntry] = []
    bar = tqdm(FIGURES, desc="report", unit="figure", leave=False, dynamic_ncols=True,
               disable=None if show_progress is None else not show_progress)
    try:
        for name, section, title, draw in bar:
            bar.set_postfix_str(name)
            entry = FigureEntry(name, section, title)
            try:
                plot = draw(run)
            except Skipped as exc:
                entry.skipped = str(exc)
            except Exception as exc:  # noqa: BLE001 - one broken figure must not lose the others
                last = traceback.extract_tb(exc.__traceback__)[-1]
                entry.failed = f"{type(exc).__name__}: {exc} ({Path(last.filename).name}:{last.lineno})"
            else:
                entry.file, entry.caption = f"{name}.png", plot.caption
                save_png(plot.figure, tmp / entry.file)
            entries.append(entry)
        (tmp / INDEX).write_text(render(run, entries), encoding="utf-8")
        commit_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        bar.close()
    return ReportResult(final, final / INDEX, entries)


__all__ = ["FIGURE_NAMES", "INDEX", "REPORT_DIR", "ReportError", "ReportResult", "write_report"]
