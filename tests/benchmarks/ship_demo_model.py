"""Ship a trained demo model into the package and measure it where users meet it: the demo and the bench.

    .venv/bin/python tests/benchmarks/ship_demo_model.py TRAIN_OUT [--phase EARLIER_RUN ...] [--skip-bench]
    .venv/bin/python tests/benchmarks/ship_demo_model.py --remeasure [--skip-bench]

--remeasure keeps the shipped weights and their training sections and measures steps 2-4 again (after a change
to the pipeline, not the model: the track stage's cameras); the demo's trivial baselines are kept from the card
when the training pool is not on this machine.

1. copies TRAIN_OUT/model.safetensors to ghost_pipe/weights/demo.safetensors, stored as float16 (half the
   bytes: the package keeps it under 20 MB; the model computes in float32, loading casts), and the card to
   model_card.json with its weight record rewritten for that file and its held-out figures re-measured on
   the float16 weights;
2. runs `ghost-pipe demo` (built-in weights, the default 240 frames) into outputs/ship/demo and records its
   summary (Acc / Comp / NC against the scene diagonal, depth AbsRel, rotation error, KV memory);
3. renders a 320-frame room and runs configs/bench/synthetic-demo.toml (full, ghost, keysim, recent at one
   budget) and records its table;
4. writes both as sections of the card (model_card.json and MODEL_CARD.md). tests/test_demo_model.py and
   tests/test_demo.py pin the demo's figures to the card.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from ghost_pipe.io.atomic import sha256_file, write_json_atomic, write_text_atomic  # noqa: E402
from ghost_pipe.io.step_times import cpu_model  # noqa: E402
from ghost_pipe.model.builtin import WEIGHTS_DIR  # noqa: E402
from ghost_pipe.training.model_card import render_markdown  # noqa: E402

BENCH_SCENE = REPO / "outputs" / "scenes" / "room-long"


def remeasure(weights: Path, card: dict) -> dict:
    """The card's held-out evaluation again, on the shipped float16 weights (same clips, same baseline map)."""
    from ghost_pipe.model import load_streamvggt
    from ghost_pipe.training import TrainConfig
    from ghost_pipe.training.evaluation import evaluate_held_out
    from ghost_pipe.training.pool import ClipSource
    from ghost_pipe.training.model_card import held_out_summary
    cfg = TrainConfig.from_dict(card["recipe"])
    pool = Path(card["training_data"].get("pool_dir") or "")
    source = ClipSource(cfg, pool, torch.device("cpu"), progress=False)
    mean_depth, _ = source.mean_depth(card["training_data"]["mean_depth_baseline_clips"])
    model = load_streamvggt(weights, preset="demo")
    return held_out_summary(evaluate_held_out(model, cfg, card["held_out"]["clips"], mean_depth, torch.device("cpu")))


def scene_diagonal(scene_dir: Path) -> float:
    """Diagonal of the GT cloud's bounding box (the scale the bars are stated in)."""
    import open3d as o3d
    cloud = o3d.io.read_point_cloud(str(scene_dir / "seq-01" / "gt_cloud.ply"))
    pts = np.asarray(cloud.points)
    return float(np.linalg.norm(pts.max(0) - pts.min(0)))


def ghost_pipe(*args: str) -> None:
    subprocess.run([str(REPO / ".venv" / "bin" / "ghost-pipe"), *args], check=True, cwd=REPO)


def oracle_reference(out: Path) -> dict:
    """The demo's job with the oracle predictor (ground truth in place of the model): what perfect depth and
    cameras score under the same stages and protocol (near zero: the error above is the model's)."""
    import tomllib

    from ghost_pipe.io.toml_writer import dumps
    spec = tomllib.loads((out / "demo.toml").read_text())
    spec["job"]["name"] = "demo-oracle"
    spec["model"]["predictor"] = "oracle"
    spec["stream"].update(policy="full", budget=0)
    job = out / "demo-oracle.toml"
    job.write_text(dumps(spec))
    ghost_pipe("run", str(job), "--root", str(out))
    return json.loads((out / "demo-oracle" / "metrics.json").read_text())


def demo_baselines(out: Path, card: dict) -> dict:
    """The demo's trivial baselines under its own protocol: the training pool's mean depth map for every
    frame (one scale for the sequence, as the evaluate stage), and the identity rotation over the same frames
    the rotation error uses."""
    import pyarrow.parquet as pq

    from ghost_pipe.stages.metrics import depth_metrics
    from ghost_pipe.stages.metrics.pose import relative_rotation_errors
    from ghost_pipe.training import TrainConfig
    from ghost_pipe.training.pool import ClipSource
    run = out / "demo"
    metrics = json.loads((run / "metrics.json").read_text())
    if not Path(card["training_data"].get("pool_dir") or "").is_dir():
        old = next((s for s in card.get("sections", []) if s["key"] == "demo"), None)
        if old is None:
            raise SystemExit("the training pool is not here and the card has no demo baselines to keep")
        return old["figures"]["baselines"]
    cfg = TrainConfig.from_dict(card["recipe"])
    source = ClipSource(cfg, Path(card["training_data"]["pool_dir"]), torch.device("cpu"), progress=False)
    mean_depth = source.mean_depth(0)[0].numpy()
    frames = pq.read_table(run / "stream" / "parts").sort_by("frame_index").column("source_frame_index").to_pylist()
    from ghost_pipe.stages.inputs import open_source
    scene, _ = open_source(out / "scene" / "seq-01", "7scenes")
    # The frames the depth metric used (evaluate max_frames, spread evenly) and those the rotation error used.
    n_depth = metrics["frames_evaluated"]
    depth_frames = [frames[i] for i in np.linspace(0, len(frames) - 1, n_depth, dtype=int)]
    gts = [scene[i].depth for i in depth_frames]
    depth = depth_metrics([mean_depth] * len(gts), gts)
    pose_frames = [frames[i] for i in np.linspace(0, len(frames) - 1, metrics["pose"]["frames"], dtype=int)]
    rotations = np.stack([np.asarray(scene[i].cam_from_world, dtype=np.float64)[:3, :3] for i in pose_frames])
    identity = relative_rotation_errors(torch.eye(3, dtype=torch.float64).expand(len(rotations), 3, 3),
                                        torch.from_numpy(rotations))
    return {"abs_rel_mean_depth_map": depth["abs_rel"], "rre_deg_identity": identity["all_pairs"]}


def demo_section(out: Path, card: dict) -> dict:
    ghost_pipe("demo", "--out", str(out), "--no-progress")
    run = out / "demo"
    oracle = oracle_reference(out)["reconstruction"]
    baselines = demo_baselines(out, card)
    metrics = json.loads((run / "metrics.json").read_text())
    summary = json.loads((run / "demo_summary.json").read_text())
    rec, depth, pose = metrics["reconstruction"], metrics["depth"], metrics.get("pose", {})
    # Acc / Comp are in GT units after the protocol's alignment (metres in the synthetic room).
    diag = scene_diagonal(out / "scene")
    track = summary.get("track") or {}
    figures = {"acc": rec["acc"], "comp": rec["comp"], "nc": rec["nc"], "abs_rel": depth["abs_rel"],
               "cameras": track.get("source"), "focal_px": track.get("focal_px"),
               "true_focal_px": track.get("true_focal_px"), "track_failed_frames": len(track.get("failed_frames", [])),
               "ate_rmse": (metrics.get("trajectory") or {}).get("ate_rmse"),
               "ate_rmse_head": (metrics.get("trajectory_head") or {}).get("ate_rmse"),
               "frames_evaluated": metrics.get("frames_evaluated"),
               "rre_deg": pose.get("rre_deg"), "scene_diagonal": diag,
               "acc_over_diagonal": rec["acc"] / diag, "comp_over_diagonal": rec["comp"] / diag,
               "frames": summary["frames"], "kv_bytes_peak": summary["kv_bytes_peak"],
               "kv_bytes_full_cache": summary["kv_bytes_full_cache"], "mesh": "tsdf",
               # The eviction's signature (tests/test_demo.py pins it): what the caches held at the end, by age.
               "retained_mean_age_frames": summary["retention"]["mean_age_frames"],
               "retained_recent_share": summary["retention"]["recent_share"],
               "cpu": cpu_model(),
               "oracle": {k: oracle[k] for k in ("acc", "comp", "nc")}, "baselines": baselines}
    bar = 0.02
    lines = [
        f"`ghost-pipe demo` (the default {figures['frames']} frames at 126x98, GHOST at 12 frames per layer, "
        f"cameras {'tracked from the depth' if figures['cameras'] == 'odometry' else 'of the camera head'} "
        f"(the track stage), fused cloud and TSDF mesh; Acc / Comp over {figures['frames_evaluated']} frames), "
        "measured by tests/benchmarks/ship_demo_model.py:",
        "",
        "| Acc | Comp | NC | Acc / diagonal | Comp / diagonal | depth AbsRel | RRE (deg) | KV peak / full |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {rec['acc']:.4f} | {rec['comp']:.4f} | {rec['nc']:.3f} | {figures['acc_over_diagonal']:.4f} | "
        f"{figures['comp_over_diagonal']:.4f} | {depth['abs_rel']:.3f} | "
        f"{pose.get('rre_deg', float('nan')):.2f} | "
        f"{summary['kv_bytes_peak'] / 2**20:.1f} / {summary['kv_bytes_full_cache'] / 2**20:.1f} MiB |",
        "",
        f"Cameras: focal {figures['focal_px'] or float('nan'):.1f} px self-calibrated (true "
        f"{figures['true_focal_px'] or float('nan'):.1f} px), {figures['track_failed_frames']} frames' edges fell "
        f"back; ATE {figures['ate_rmse'] or float('nan'):.4f} m (the camera head's own: "
        f"{figures['ate_rmse_head'] or float('nan'):.4f} m).",
        "",
        f"Baselines under the same protocol: the training pool's mean depth map gives depth AbsRel "
        f"{baselines['abs_rel_mean_depth_map']:.3f}; the identity rotation gives RRE "
        f"{baselines['rre_deg_identity']:.2f} deg.",
        "",
        f"The same job with the oracle predictor (GT depth and cameras through the same stages) scores Acc "
        f"{oracle['acc']:.4f}, Comp {oracle['comp']:.4f}, NC {oracle['nc']:.3f}: the error above is the model's, "
        "not the pipeline's.",
        "",
        f"What GHOST's caches held after the last frame: positions {figures['retained_mean_age_frames']:.1f} frames "
        f"old on average, {figures['retained_recent_share']:.1%} from the last 12 frames (the eviction's signature; "
        f"tests/test_demo.py pins it with the metrics). Measured on {figures['cpu']}.",
        "",
        f"Scene diagonal {diag:.2f} m. Issue 12's bar (Acc and Comp at most {bar:.0%} of the diagonal): "
        f"Acc {'met' if figures['acc_over_diagonal'] <= bar else 'NOT met'}, "
        f"Comp {'met' if figures['comp_over_diagonal'] <= bar else 'NOT met'}.",
    ]
    return {"title": "The demo", "key": "demo", "figures": figures, "lines": lines}


def _phase_wall_s(run: Path, events: list[dict]) -> float:
    """Training time of a phase: its card's (summed over sessions), else from its step events (gaps between
    sessions, over 10 minutes, not counted)."""
    card = run / "model_card.json"
    if card.is_file():
        return float(json.loads(card.read_text())["training"]["wall_time_s"])
    times = [e["t"] for e in events if e["event"] == "step"]
    return float(sum(b - a for a, b in zip(times, times[1:]) if b - a < 600))


def phase_section(run: Path, card: dict, number: int, next_run: str) -> dict:
    """An earlier phase of the recipe (the run whose weights the next one started from), from its events:
    recipe, steps done, held-out curve."""
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    start = next(e for e in events if e["event"] == "start")
    steps = [e for e in events if e["event"] == "step"]
    checkpoints = [e["step"] for e in events if e["event"] == "checkpoint"]
    curve = [e for e in events if e["event"] == "held_out"]
    cfg = start["config"]
    used = checkpoints[-1] if checkpoints else len(steps)
    stopped = (f"Stopped by hand after {len(steps)} steps; its checkpoint at step {used}"
               if len(steps) < cfg["steps"] else f"Its {cfg['steps']} steps complete; its weights")
    lines = [
        f"Phase {number} ({run.name}): {cfg['frames']}-frame clips at {cfg['width']}x{cfg['height']}, batch {cfg['batch']}, "
        f"frame stride {cfg['stride_range'][0]}-{cfg['stride_range'][1]}, a pool of {cfg['pool_size']} clips "
        f"(seed {cfg['seed']}), AdamW lr {cfg['lr']:g} with warmup and cosine over {cfg['steps']} planned steps, "
        f"LayerScale start {cfg['layer_scale']}, camera and point losses ramped in over {cfg['ramp_steps']} steps"
        f"{', from ' + Path(cfg['init_weights']).name if cfg.get('init_weights') else ''}. "
        f"{stopped} started {next_run}.",
        "", f"| phase-{number} step | held-out depth AbsRel (baseline) | rotation error, all pairs (identity) |",
        "|---|---|---|",
        *[f"| {e['step']} | {e['model']['abs_rel']:.4f} ({e['baseline']['abs_rel']:.4f}) | "
          f"{e['model']['rotation_deg_all_pairs']:.2f} ({e['baseline']['rotation_deg_all_pairs']:.2f}) |" for e in curve],
    ]
    card[f"phase{number}"] = {"config": cfg, "steps_done": len(steps), "steps_used": used,
                              "wall_s": _phase_wall_s(run, events),
                              "curve": [{k: e[k] for k in ("step", "clips", "model", "baseline")} for e in curve]}
    return {"title": f"Phase {number} of the recipe", "key": f"phase{number}", "lines": lines}


def bench_section() -> dict:
    if not (BENCH_SCENE / "seq-01").is_dir():
        ghost_pipe("make-scene", "--frames", "320", "--width", "378", "--height", "294", "--seed", "1", str(BENCH_SCENE))
    ghost_pipe("bench", "configs/bench/synthetic-demo.toml", "--out", str(REPO / "outputs" / "bench" / "synthetic-demo"))
    results = REPO / "outputs" / "bench" / "synthetic-demo" / "results.md"
    text = results.read_text().splitlines()
    table = [line for line in text if line.startswith("|")]
    first = [i for i, line in enumerate(table) if line.startswith("| Method")]
    block = table[first[0]:first[1]] if len(first) > 1 else table
    lines = ["`ghost-pipe bench configs/bench/synthetic-demo.toml`: a 320-frame synthetic room, the same budget "
             "(18,504 positions: 12 frames per layer, 1/27 of the full cache at the last frame) for every "
             "bounded policy; Acc / Comp in metres after the protocol's alignment; RRE over 80 frames.", "",
             *block]
    return {"title": "Eviction policies at one budget", "key": "bench", "lines": lines, "table": block}


def outlook_section(card: dict) -> dict:
    """What the model reaches against issue 12's bars and what we expect would reach the rest."""
    held = card["held_out"]
    ratio = held["model_over_baseline"]
    demo = next(s for s in card["sections"] if s["key"] == "demo")["figures"]
    phases = [card[key] for key in sorted(k for k in card if k.startswith("phase") and k[5:].isdigit())]
    steps = sum(p["steps_done"] for p in phases) + card["training"]["steps_done"]
    if all("wall_s" in p for p in phases):
        hours = (sum(p["wall_s"] for p in phases) + card["training"]["wall_time_s"]) / 3600
    else:       # a card shipped before the phases carried their time: the hours its outlook said
        import re
        old = next((s for s in card["sections"] if s["key"] == "outlook"), {"lines": []})
        said = [re.search(r"about ([0-9.]+) hours", line) for line in old["lines"]]
        hours = next((float(m.group(1)) for m in said if m), float("nan"))
    lengths = [str(n) for n in sorted({p["config"]["frames"] for p in phases} | {card["training_data"]["frames"]})]
    lengths = " and ".join([", ".join(lengths[:-1]), lengths[-1]] if len(lengths) > 1 else lengths)
    lines = [
        f"Held-out, against the baselines: depth AbsRel {ratio['abs_rel']:.2f}x the mean-depth map (bar: 0.5x), "
        f"rotation error {ratio['rotation_deg_all_pairs']:.2f}x the identity (bar: 0.5x). On the demo's 240 "
        f"frames: Acc {demo['acc_over_diagonal']:.1%} and Comp {demo['comp_over_diagonal']:.1%} of the scene "
        f"diagonal (bar: 2 %), rotation error {demo['rre_deg']:.1f} deg against the identity's "
        f"{demo['baselines']['rre_deg_identity']:.1f}.",
        "",
        f"All {len(phases) + 1} phases together ran about {hours:.1f} hours on two CPU cores, {steps:,} optimizer "
        f"steps of {lengths}-frame clips. The "
        "held-out curves were still falling when each phase stopped (see the tables), and the training loss "
        "had not flattened. Depth is the closer of the two to its bar; the camera head learns slowest, and "
        "on a long stream its error compounds, so the pipeline's cameras come from the model's depth (the "
        "track stage: dense alignment, a self-calibrated focal), the head's rotation error stays the head's. "
        "What keeps the fused cloud from the 2 % bar now is the depth itself (AbsRel above; the oracle run "
        "shows the stages after the model add no error).",
        "",
        "What we expect would reach the bars: the same recipe for 10-20x the steps (a few GPU-hours, or a long "
        "CPU run resumed across sessions with `--resume`), clips of 16+ frames with strides up to 32 so that "
        "training sees the camera motion of a 240-frame stream, and the camera loss weighted up "
        "(`--camera-weight`) once depth has converged.",
    ]
    return {"title": "Against the bars, and what would reach them", "key": "outlook", "lines": lines}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("train_out", type=Path, nargs="?")
    ap.add_argument("--skip-bench", action="store_true")
    ap.add_argument("--remeasure", action="store_true",
                    help="keep the shipped weights and training sections; measure the demo and the bench again")
    ap.add_argument("--pool-dir", type=Path, default=None, help="the run's clip pool, if its card does not say")
    ap.add_argument("--phase", type=Path, action="append", default=[],
                    help="an earlier run of the recipe, in order (the last one's weights started TRAIN_OUT via "
                         "--init-weights): its recipe and curve; repeatable")
    args = ap.parse_args()
    if args.remeasure:
        card = json.loads((WEIGHTS_DIR / "model_card.json").read_text())
        kept = [s for s in card["sections"] if s["key"].startswith("phase")]
        old = {s["key"]: s for s in card["sections"]}
        card["sections"] = kept + [old["demo"]]     # demo_baselines reads the old demo's baselines
        demo = demo_section(REPO / "outputs" / "ship" / "demo", card)
        card["sections"] = kept + [demo]
        if not args.skip_bench:
            card["sections"].append(bench_section())
        card["sections"].append(old["outlook"])     # its training hours, read by outlook_section
        card["sections"][-1] = outlook_section(card)
        write_json_atomic(WEIGHTS_DIR / "model_card.json", card)
        write_text_atomic(WEIGHTS_DIR / "MODEL_CARD.md", render_markdown(card))
        print(render_markdown(card))
        return
    if args.train_out is None:
        ap.error("TRAIN_OUT is required without --remeasure")
    WEIGHTS_DIR.mkdir(exist_ok=True)
    weights = WEIGHTS_DIR / "demo.safetensors"
    tensors = load_file(str(args.train_out / "model.safetensors"))
    save_file({k: v.to(torch.float16).contiguous() for k, v in tensors.items()}, str(weights),
              metadata={"format": "ghost-pipe-weights/1", "preset": "demo", "stored_dtype": "float16"})
    weights.chmod(0o644)      # package data, readable by everyone (safetensors creates it owner-only)
    card = json.loads((args.train_out / "model_card.json").read_text())
    if args.pool_dir is not None:
        card["training_data"]["pool_dir"] = str(args.pool_dir.resolve())
    if not card.get("curve"):          # a run started before the card carried its curve: from its events
        events = [json.loads(line) for line in (args.train_out / "events.jsonl").read_text().splitlines()]
        card["curve"] = [{"step": e["step"], "clips": e["clips"], "model": e["model"]}
                         for e in events if e["event"] == "held_out"]
    card["parameters"] = sum(t.numel() for t in tensors.values())
    card["weights"].update(file=weights.name, bytes=weights.stat().st_size, sha256=sha256_file(weights),
                           dtype="float16 (stored; computed in float32)")
    card["held_out_float32"] = card["held_out"]
    card["held_out"] = remeasure(weights, card)
    card["load"] = "load_streamvggt(builtin_weights('demo'), preset='demo')  # ghost_pipe.model.builtin"
    runs = [*args.phase, args.train_out]
    card["sections"] = [phase_section(run, card, i + 1, f"phase {i + 2} ({runs[i + 1].name})")
                        for i, run in enumerate(args.phase)]
    write_json_atomic(WEIGHTS_DIR / "model_card.json", card)
    card["sections"].append(demo_section(REPO / "outputs" / "ship" / "demo", card))
    write_json_atomic(WEIGHTS_DIR / "model_card.json", card)
    if not args.skip_bench:
        card["sections"].append(bench_section())
    card["sections"].append(outlook_section(card))
    write_json_atomic(WEIGHTS_DIR / "model_card.json", card)
    write_text_atomic(WEIGHTS_DIR / "MODEL_CARD.md", render_markdown(card))
    print(render_markdown(card))


if __name__ == "__main__":
    main()
