"""index.html of a run report: one self-contained page (inline CSS, no scripts, no network) that references
only the PNG files beside it, by relative name."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from html import escape
from typing import Any

import numpy as np

from ghost_pipe.io.parquet_schemas import KNOWN_INTRINSICS_META
from ghost_pipe.model.builtin import describe_weights
from ghost_pipe.report.data import RunData
from ghost_pipe.report.tracking import true_focal
from ghost_pipe.stages.camera_check import describe_frames, run_unusable_cameras
from ghost_pipe.stages.camera_outcomes import refine_outcome, track_outcome
from ghost_pipe.stages.metrics.catalog import describe as describe_metric

CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; margin: 0 auto; max-width: 1100px;
       padding: 0 24px 48px; color: #222; }
h1 { margin: 24px 0 4px; } h2 { margin-top: 36px; border-bottom: 1px solid #ddd; padding-bottom: 4px; }
.sub { color: #666; margin: 0 0 16px; }
.warn { background: #fff4e5; border-left: 4px solid #f0a020; padding: 8px 12px; margin: 12px 0; }
.skip { background: #f4f4f4; border-left: 4px solid #aaa; padding: 8px 12px; color: #555; }
.fail { background: #fdecea; border-left: 4px solid #d9534f; padding: 8px 12px; }
figure { margin: 16px 0 28px; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #444; font-size: 13px; margin-top: 4px; }
table { border-collapse: collapse; margin: 8px 0 16px; font-size: 13px; }
td, th { border: 1px solid #ddd; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #f6f6f6; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
code, pre { font: 12px ui-monospace, SFMono-Regular, Menlo, monospace; }
pre { background: #f8f8f8; padding: 10px; overflow-x: auto; }
nav a { margin-right: 14px; }
"""


@dataclass
class FigureEntry:
    """One figure of the report as the page shows it: a PNG file, or why there is none."""

    name: str
    section: str
    title: str
    file: str | None = None       # relative to the report folder
    caption: str = ""
    skipped: str | None = None    # no data for it in this run
    failed: str | None = None     # drawing raised; the rest of the report is still written


SECTIONS = (("memory", "Memory and time"), ("retention", "What the cache kept"),
            ("importance", "Where the model looked"), ("geometry", "Camera and depth"))


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, (list, dict)):
        text = json.dumps(value, separators=(", ", ": "), default=str)
        return f"<code>{escape(text if len(text) < 300 else text[:300] + ' ...')}</code>"
    return escape(str(value))


def _value_cell(value: Any) -> str:
    """A table cell for a value: numbers right-aligned (class num)."""
    cls = ' class="num"' if isinstance(value, (int, float)) and not isinstance(value, bool) else ""
    return f"<td{cls}>{_fmt(value)}</td>"


def _table(rows: list[tuple[str, Any]], header: tuple[str, str] | None = None) -> str:
    out = ["<table>"]
    if header:
        out.append(f"<tr><th>{escape(header[0])}</th><th>{escape(header[1])}</th></tr>")
    for key, value in rows:
        out.append(f"<tr><th>{escape(str(key))}</th>{_value_cell(value)}</tr>")
    out.append("</table>")
    return "\n".join(out)


def _summary(run: RunData) -> list[tuple[str, Any]]:
    job, stream = run.job, run.stream
    s = (run.manifests.get("stream") or {}).get("summary") or {}
    model = job.get("model", {})
    st = job.get("stream", {})
    kv = stream["kv_bytes"]
    device = ("device", run.stream_meta.get("device", "?"))
    rows: list[tuple[str, Any]] = [
        ("frames streamed", run.num_frames),
        ("resolution", f"{int(stream['width_px'][0])} x {int(stream['height_px'][0])}"),
    ]
    if run.oracle:
        rows += [("model", "none: the oracle predictor streamed the input's ground truth (depth, cameras)"),
                 ("KV cache", "none (no model ran)"), ("units", run.units), device]
    else:
        rows += [
            ("model", f"{model.get('preset', '?')}: "
                      + describe_weights(model.get("preset", ""), model.get("checkpoint"))[0]),
            ("eviction policy", st.get("policy", run.stream_meta.get("policy", "?"))),
            ("KV budget (positions, all layers)", int(st.get("budget", 0) or 0) or "none (full cache)"),
            ("allocation", st.get("allocation") or "policy default"),
            ("camera-head cache",
             f"anchor + newest {st['camera_frames']} frames" if st.get("camera_frames") else "full"),
            device,
            ("peak / final KV", f"{kv.max() / 2 ** 20:.2f} / {kv[-1] / 2 ** 20:.2f} MiB"),
        ]
    if s.get("model_fps"):
        rows.append((f"{'oracle' if run.oracle else 'model'} frames/s (last session)", s["model_fps"]))
    # What track and refine made of the cameras (the same sentences as the run's and the demo's summary).
    cameras = track_outcome(run.run_dir, true_focal(run))
    if cameras:
        rows.append(("cameras", cameras))
    refine = refine_outcome(run.run_dir, run.metrics)
    if refine:
        rows.append(("refine", refine))
    # The frames the exports and the viewer leave out, by their one rule (stages/camera_check.py).
    unusable = run_unusable_cameras(run.run_dir)
    first = min(unusable) if unusable else None
    rows.append(("unusable cameras", f"{len(unusable)} of {run.num_frames} ({describe_frames(sorted(unusable))}; "
                 f"frame {first}: {unusable[first]}): the exports and the viewer leave them out" if unusable else
                 "none: every frame's camera is usable"))
    if run.state.get("state"):
        rows.append(("job state", run.state["state"]))
    return rows


def _intrinsics(run: RunData) -> str | None:
    """The job's known camera beside the model's predicted one (median over the frames whose prediction is
    finite), at the source resolution; None when the job gave no intrinsics."""
    text = run.frames_meta.get(KNOWN_INTRINSICS_META)
    if not text:
        return None
    known = json.loads(text)
    if "per_frame" in known:
        return _per_frame_intrinsics(run, known)
    out = [f'<p>Known intrinsics from <code>{escape(str(known.get("origin", "?")))}</code>, at the source resolution '
           f'({known["width"]} x {known["height"]} px, pixel centres at integers), against the model\'s predicted '
           'intrinsics (median over the frames). The known ones are used for the exports, the TSDF mesh, the '
           'viewer\'s cameras and the depth-unprojected point maps ([fuse] / [evaluate] source = "depth"); the '
           'point head\'s world points (source = "points") use no intrinsics.</p>',
           "<table>", "<tr><th>parameter</th><th>known</th><th>predicted (median)</th><th>relative error</th></tr>"]
    for name in ("fx", "fy", "cx", "cy"):
        column = run.column(f"{name}_src_px")
        finite = column[np.isfinite(column)] if column is not None else []     # a collapsed frame's inf aside
        predicted = float(np.median(finite)) if len(finite) else float("nan")
        value = float(known[name])
        error = abs(predicted - value) / abs(value) if value else float("nan")
        out.append(f"<tr><th>{name}</th>{_value_cell(value)}{_value_cell(predicted)}"
                   f"<td class=\"num\">{error:.2%}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _per_frame_intrinsics(run: RunData, known: dict) -> str:
    """A per-frame table's cameras (a zoom) beside the model's: the medians over the frames of each, and the
    median over the frames of each frame's relative error (the frames whose prediction is finite)."""
    out = [f'<p>Known intrinsics per frame from <code>{escape(str(known.get("origin", "?")))}</code> (one camera '
           f'per frame), at the source resolution ({known["width"]} x {known["height"]} px, pixel centres at '
           'integers), against the model\'s predicted intrinsics: the median over the frames of each, and the median '
           'over the frames of each frame\'s relative error. Each frame\'s known camera is used for the exports, the '
           'TSDF mesh, the viewer\'s cameras and the depth-unprojected point maps ([fuse] / [evaluate] source = '
           '"depth"); the point head\'s world points (source = "points") use no intrinsics.</p>',
           "<table>", "<tr><th>parameter (per frame)</th><th>known (median)</th><th>predicted (median)</th>"
           "<th>relative error (median)</th></tr>"]
    frames = run.column("frame_index")
    for name in ("fx", "fy", "cx", "cy"):
        values = np.asarray(known["per_frame"][name], dtype=np.float64)
        column = run.column(f"{name}_src_px")
        if column is None or frames is None:
            column, given = np.zeros(0), np.zeros(0)
        else:
            given = values[frames.astype(int)]           # each streamed frame's own known value
        finite = np.isfinite(column)                     # a collapsed frame's inf aside
        predicted = float(np.median(column[finite])) if finite.any() else float("nan")
        with np.errstate(divide="ignore", invalid="ignore"):
            errors = np.abs(column[finite] - given[finite]) / np.abs(given[finite])
        error = float(np.median(errors)) if len(errors) else float("nan")
        out.append(f"<tr><th>{name}</th>{_value_cell(float(np.median(values)))}{_value_cell(predicted)}"
                   f"<td class=\"num\">{error:.2%}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _metrics(run: RunData) -> str:
    m = run.metrics
    if not m:
        return '<p class="skip">Not evaluated: no metrics.json (the input has no ground truth, or the evaluate ' \
               'stage has not run).</p>'
    parts = []
    if not run.trained and not run.oracle:
        parts.append('<p class="warn">Fixed random weights: these numbers exercise the machinery; they are not a '
                     'reconstruction quality.</p>')
    scalars = [(k, v) for k, v in m.items() if not isinstance(v, dict)]
    groups = [k for k in ("reconstruction", "depth") if isinstance(m.get(k), dict)]
    groups += [k for k, v in m.items() if isinstance(v, dict) and k not in ("reconstruction", "depth")]
    for key in groups:
        parts.append(f"<h3>{escape(key)}</h3>" + _metric_table(key, m[key]))
    if scalars:
        parts.append("<h3>run</h3>" + _table(scalars))
    return "\n".join(parts)


def _metric_table(group: str, values: dict[str, Any]) -> str:
    """One metrics.json group as rows of key, value, unit, which direction is better and what it means
    (stages/metrics/catalog.py; a key it does not describe shows its value alone)."""
    out = ["<table>", "<tr><th>metric</th><th>value</th><th>unit</th><th>better</th><th>meaning</th></tr>"]
    for key, value in values.items():
        info = describe_metric(group, key)
        unit, better, meaning = (info.unit, info.better, f"{info.name}: {info.meaning}") if info else ("", "", "")
        out.append(f"<tr><th>{escape(str(key))}</th>{_value_cell(value)}<td>{escape(unit)}</td>"
                   f"<td>{escape(better)}</td><td>{escape(meaning)}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _parameters(run: RunData) -> str:
    parts = []
    for section, values in run.job.items():
        if not isinstance(values, dict):
            continue
        flat: list[tuple[str, Any]] = []
        for k, v in values.items():
            if isinstance(v, dict):
                flat += [(f"{k}.{kk}", vv) for kk, vv in v.items()] or [(k, "{}")]
            else:
                flat.append((k, v))
        parts.append(f"<h3>[{escape(section)}]</h3>" + _table(flat))
    timings = [(stage, f"{m.get('seconds', 0):.1f} s") for stage, m in run.manifests.items() if "seconds" in m]
    if timings:
        parts.append("<h3>stage wall times (last run of each)</h3>" + _table(timings))
    if run.job_text:
        parts.append(f"<details><summary>job.toml</summary><pre>{escape(run.job_text)}</pre></details>")
    return "\n".join(parts)


def _figure(entry: FigureEntry) -> str:
    head = f"<h3>{escape(entry.title)}</h3>"
    if entry.failed:
        return head + f'<p class="fail">This figure could not be drawn: {escape(entry.failed)}</p>'
    if entry.skipped:
        return head + f'<p class="skip">Not shown: {escape(entry.skipped)}</p>'
    return (head + f'<figure><img src="{escape(entry.file)}" alt="{escape(entry.title)}">'
            f"<figcaption>{escape(entry.caption)}</figcaption></figure>")


def render(run: RunData, entries: list[FigureEntry]) -> str:
    name = run.job.get("job", {}).get("name") or run.run_dir.name
    nav = " ".join(f'<a href="#{key}">{escape(title)}</a>' for key, title in SECTIONS)
    nav += ' <a href="#metrics">Metrics</a> <a href="#parameters">Parameters</a>'
    body = [f"<h1>Run report: {escape(name)}</h1>",
            f'<p class="sub">{escape(str(run.run_dir))} &middot; generated '
            f'{escape(time.strftime("%Y-%m-%d %H:%M:%S"))} by <code>ghost-pipe report</code></p>']
    if run.oracle:
        body.append('<p class="warn">An oracle run: the input\'s ground truth (depth and cameras, in metres) went '
                    'through the same stages in place of a model\'s outputs, so the metrics check the stages after '
                    'the model. No model ran and there is no KV cache.</p>')
    elif not run.trained:
        body.append('<p class="warn">This run used fixed random weights (no checkpoint): depth, poses and '
                    'metrics mean nothing; memory, retention and timing are real.</p>')
    body.append(f"<nav>{nav}</nav>")
    body.append("<h2>Summary</h2>" + _table(_summary(run)))
    intrinsics = _intrinsics(run)
    if intrinsics:
        body.append('<h2 id="intrinsics">Camera intrinsics</h2>' + intrinsics)
    for stage, manifest in run.manifests.items():
        for sub in (manifest.get("summary") or {}).get("substitutions") or []:
            body.append(f'<p class="warn">Substituted by the {escape(stage)} stage: {escape(sub["parameter"])} '
                        f'{sub["requested"]:.4g} was asked for, {sub["used"]:.4g} was used ({escape(sub["reason"])}). '
                        f'Every figure below comes from {sub["used"]:.4g}; <code>strict = true</code> in the '
                        f'section refuses instead.</p>')
    for key, title in SECTIONS:
        body.append(f'<h2 id="{key}">{escape(title)}</h2>')
        body += [_figure(e) for e in entries if e.section == key]
    body.append('<h2 id="metrics">Metrics</h2>' + _metrics(run))
    body.append('<h2 id="parameters">Parameters</h2>' + _parameters(run))
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>ghost-pipe report: {escape(name)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")
