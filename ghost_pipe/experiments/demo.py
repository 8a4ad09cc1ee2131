"""`ghost-pipe demo`: the whole product on a fresh machine in minutes, on a CPU, with nothing to download.

A synthetic room with exact ground truth (and its MP4) -> the pipeline with the built-in `demo` model (weights
trained on synthetic rooms, shipped in ghost_pipe/weights/) and GHOST at a budget that evicts for most of the video -> metrics against the ground truth -> the run report
(`report/index.html`) -> a short summary.
With `checkpoint` and `video`, the same path runs the official model on a real video (no ground truth).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ghost_pipe.io.atomic import write_json_atomic
from ghost_pipe.io.run_folder import DEMO_SUMMARY, JOB_FILE, METRICS_JSON
from ghost_pipe.io.toml_writer import dumps
from ghost_pipe.jobs.model_settings import BUDGET_FRAMES_PER_LAYER, model_sections
from ghost_pipe.jobs.queue import run_job
from ghost_pipe.jobs.spec import apply_overrides, load_job
from ghost_pipe.stages.camera_outcomes import refine_outcome, track_outcome

DEMO_FRAMES = 240
SCENE_SIZE = (378, 294)         # rendered frames: 3x the 126 x 98 model input, so decode only scales


@dataclass
class DemoResult:
    run_dir: Path
    lines: list[str]
    summary: dict[str, Any]


def demo_job(out: Path, frames: int, checkpoint: Path | None, video: Path | None, width: int | None,
             scene_dir: Path | None) -> dict[str, Any]:
    """The job spec (as a TOML-ready dict) the demo runs."""
    spec: dict[str, Any] = {
        "job": {"name": "demo", "description": "ghost-pipe demo"},
        "input": ({"path": str(video), "kind": "video"} if video else {"path": str(scene_dir / "seq-01"), "kind": "7scenes"}),
        **model_sections(str(checkpoint) if checkpoint else "", width),
        # 24 frames spread over the video: 4 made Acc / Comp chaotic (which 4 of the room's walls they saw). All
        # their 296,352 crop pixels (ICP ~25 s on two cores): a 100,000 sample moved Comp by 4 % (a sparser cloud).
        "evaluate": {"max_frames": 24},
    }
    spec["decode"]["max_frames"] = frames
    return spec


def run_demo(out: str | Path, frames: int = DEMO_FRAMES, checkpoint: str | Path | None = None,
             video: str | Path | None = None, width: int | None = None, show_progress: bool | None = None,
             log: Callable[[str], None] | None = None, overrides: tuple[str, ...] = ()) -> DemoResult:
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = Path(checkpoint).resolve() if checkpoint else None
    video = Path(video).resolve() if video else None
    say = log or (lambda _msg: None)
    scene_dir = None
    if video is None:
        scene_dir = out / "scene"
        if not (scene_dir / "scene.json").is_file() or _scene_frames(scene_dir) < frames:
            from ghost_pipe.datasets.synthetic import write_scene
            if scene_dir.exists():
                import shutil
                shutil.rmtree(scene_dir)
            say(f"rendering a synthetic room: {frames} frames at {SCENE_SIZE[0]}x{SCENE_SIZE[1]} with ground truth")
            write_scene(scene_dir, frames, seed=0, width=SCENE_SIZE[0], height=SCENE_SIZE[1], video=True, gt_stride=4)
    # The --set values folded in: the file says what ran, so re-running it finds every stage up to date.
    spec_dict = apply_overrides(demo_job(out, frames, checkpoint, video, width, scene_dir), overrides)
    job_file = out / "demo.toml"
    folded = "# with " + " ".join(f"--set {o}" for o in overrides) + " folded in\n" if overrides else ""
    job_file.write_text("# Written by `ghost-pipe demo`; re-run with `ghost-pipe run " + str(job_file)
                        + " --root " + str(out) + "`\n" + folded + dumps(spec_dict))
    spec = load_job(job_file, overrides)          # again, so that a bad value is named as the --set it is
    start = time.perf_counter()
    run_dir, summaries = run_job(out, spec, show_progress=show_progress, log=log)
    wall = time.perf_counter() - start
    from ghost_pipe.report import write_report
    report = write_report(run_dir, show_progress=show_progress)
    for problem in report.failed:
        say(f"warning: report figure {problem}")
    summary = summarise(run_dir, summaries, wall, scene_dir)
    summary["report"] = str(report.index)
    write_json_atomic(run_dir / DEMO_SUMMARY, summary)
    return DemoResult(run_dir, summary_lines(summary), summary)


def _scene_frames(scene_dir: Path) -> int:
    try:
        return int(json.loads((scene_dir / "scene.json").read_text()).get("num_frames", 0))
    except (OSError, ValueError):
        return 0


def sum_params(cfg) -> int:
    """Parameters of the preset's model (built on the meta device: no memory, no init)."""
    import torch

    from ghost_pipe.model import StreamVGGT
    with torch.device("meta"):
        return sum(p.numel() for p in StreamVGGT(cfg).parameters())


def full_cache_bytes(kv_bytes_per_token_layer: int, tokens_per_frame: int, layers: int, frames: int) -> int:
    """KV bytes a full (StreamVGGT) cache would hold after `frames` frames, global layers only."""
    return kv_bytes_per_token_layer * tokens_per_frame * layers * frames


def summarise(run_dir: Path, summaries: dict, wall: float, scene_dir: Path | None) -> dict:
    from ghost_pipe.model import get_config
    from ghost_pipe.stages.stream_outputs import read_stream_table, retention_profile

    spec = load_job(run_dir / JOB_FILE).data
    oracle = spec.get("model", {}).get("predictor") == "oracle"     # ground truth in the model's place
    table = read_stream_table(run_dir)
    frames = table.num_rows
    kv = table.column("kv_bytes").to_pylist()
    tokens = table.column("kv_tokens").to_pylist()
    preset = spec.get("model", {}).get("preset", "small")
    cfg = get_config(preset)
    s = summaries.get("stream") or {}
    height, width = s.get("height"), s.get("width")
    per_frame = cfg.tokens_per_frame(height, width) if height else None
    # Bytes per (position, layer): K and V, fp32 on a CPU, bf16 under CUDA autocast.
    bytes_per_token_layer = 2 * cfg.embed_dim * (2 if str(s.get("device", "cpu")).startswith("cuda") else 4)
    camera_bytes = kv[-1] - tokens[-1] * bytes_per_token_layer if tokens[-1] else 0
    full = full_cache_bytes(bytes_per_token_layer, per_frame, cfg.depth, frames) + camera_bytes if per_frame else None
    if oracle:
        full = None                   # no model ran, so there is no cache a full one could be compared with
    metrics = {}
    if (run_dir / METRICS_JSON).is_file():
        metrics = json.loads((run_dir / METRICS_JSON).read_text())
    step_s = sum(table.column("step_ms").to_pylist()) / 1000.0
    from ghost_pipe.model.builtin import builtin_weights_run
    # The weights that ran, from the run's job.toml: --checkpoint, or `--set model.checkpoint=...`.
    checkpoint = spec.get("model", {}).get("checkpoint") or None
    builtin = builtin_weights_run(preset, checkpoint)
    if oracle:
        model = ("oracle: the input's ground truth (depth and cameras, in metres) through the same stages; "
                 "no model ran")
    elif checkpoint:
        model = f"{preset} from {checkpoint}"
    elif builtin is not None:
        model = (f"{preset}: the built-in {sum_params(cfg) / 1e6:.1f} M-parameter StreamVGGT trained on synthetic "
                 f"rooms (model card: {builtin.parent / 'MODEL_CARD.md'}); for demos and tests, not real video")
    else:
        model = f"{preset} preset with FIXED RANDOM weights (untrained)"
    return {
        "model": model,
        "predictor": "oracle" if oracle else "model",
        "trained": None if oracle else bool(checkpoint) or builtin is not None,     # None: no weights at all
        "frames": frames, "resolution": f"{width}x{height}", "wall_s": wall,
        "model_fps": frames / step_s if step_s else None, "pipeline_fps": frames / wall if wall else None,
        "kv_bytes_peak": max(kv), "kv_bytes_final": kv[-1], "kv_bytes_full_cache": full,
        "metrics": metrics, "run_dir": str(run_dir), "scene_dir": str(scene_dir) if scene_dir else None,
        "policy": spec.get("stream", {}).get("policy"), "budget": spec.get("stream", {}).get("budget"),
        "retention": retention_profile(run_dir, BUDGET_FRAMES_PER_LAYER),
        "track": track_summary(run_dir, scene_dir),
    }


def track_summary(run_dir: Path, scene_dir: Path | None) -> dict | None:
    """What the track stage made of the cameras (track/track.json): whose cameras the later stages used, the
    focal it self-calibrated (with the scene's true one beside it on the synthetic room), the frames whose
    edges fell back. None when the stage did not run."""
    from ghost_pipe.io.run_folder import TRACK_SUMMARY
    path = run_dir / TRACK_SUMMARY
    if not path.is_file():
        return None
    track = json.loads(path.read_text())
    camera = track.get("intrinsics") or {}
    true_focal = None
    if scene_dir is not None and (scene_dir / "scene.json").is_file():
        true_focal = json.loads((scene_dir / "scene.json").read_text())["intrinsic"][0][0]
    return {"source": track["source"], "requested": track["source_requested"], "reason": track["source_reason"],
            "head_residual_ratio": track.get("head_residual_ratio"), "method": camera.get("method"),
            "focal_px": camera.get("focal_px"), "true_focal_px": true_focal, "source_size": camera.get("source_size"),
            "failed_frames": track["failed_frames"], "frames": track["frames"]}


def summary_lines(s: dict) -> list[str]:
    mib = 2 ** 20
    oracle = s.get("predictor") == "oracle"
    lines = [f"model     {s['model']}"]
    if not s["trained"] and not oracle:
        lines.append("          its geometry means nothing: this run shows the machinery (streaming, eviction, "
                     "snapshots, fusion, meshing, evaluation), not a reconstruction")
    lines.append(f"frames    {s['frames']} at {s['resolution']}: {'oracle' if oracle else 'model'} "
                 f"{s['model_fps']:.2f} frames/s, whole pipeline {s['pipeline_fps']:.2f} frames/s "
                 f"({s['wall_s']:.0f} s)")
    if oracle:
        lines.append("KV cache  none: the oracle runs no model, so nothing is cached")
    elif s["kv_bytes_full_cache"]:
        lines.append(f"KV cache  {s['policy']} at {s['budget']:,} tokens: peak {s['kv_bytes_peak'] / mib:.1f} MiB held; "
                     f"a full cache would hold {s['kv_bytes_full_cache'] / mib:.1f} MiB "
                     f"({s['kv_bytes_full_cache'] / max(s['kv_bytes_peak'], 1):.1f}x)")
    cameras = track_outcome(s["run_dir"], (s.get("track") or {}).get("true_focal_px"))
    if cameras:
        lines.append(f"cameras   {cameras}")
    refine = refine_outcome(s["run_dir"], s["metrics"])
    if refine:
        lines.append(f"refine    {refine}")
    rec = (s["metrics"] or {}).get("reconstruction")
    if rec:
        tag = ("  (the input's ground truth: a check of the stages after the model)" if oracle
               else "" if s["trained"] else "  (untrained model: not a reconstruction quality)")
        extra = ""
        depth, pose = (s["metrics"] or {}).get("depth") or {}, (s["metrics"] or {}).get("pose") or {}
        if depth.get("abs_rel") is not None:
            extra += f"  depth AbsRel {depth['abs_rel']:.3f}"
        if pose.get("rre_deg") is not None:
            extra += f"  rotation error {pose['rre_deg']:.2f} deg"
        lines.append(f"metrics   Acc {rec['acc']:.4f}  Comp {rec['comp']:.4f}  NC {rec['nc']:.3f}{extra}{tag}")
    run = Path(s["run_dir"])
    lines.append(f"outputs   {run}: fused.ply, mesh.ply, metrics.json, stream/parts/*.parquet, events.jsonl"
                 + (f"; scene and its video.mp4 in {s['scene_dir']}" if s["scene_dir"] else ""))
    if s.get("report"):
        lines.append(f"report    {s['report']} (open in a browser; PNG figures beside it)")
    return lines
