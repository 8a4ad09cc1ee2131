"""A long walkthrough as a user runs it: a figure-eight through a synthetic room that passes every place again
and again (`make-scene --path figure8`), `ghost-pipe run` on it with the built-in demo model and every stage
on (GHOST at the demo's budget, chunked snapshots, track, refine, fuse, mesh, evaluate), and optionally a
second run of the same job killed with SIGKILL at chosen stages and resumed each time, compared byte for byte.

    .venv/bin/python tests/benchmarks/bench_walkthrough.py --frames 2000 --out outputs/walkthrough-2000
    .venv/bin/python tests/benchmarks/bench_walkthrough.py --frames 10000 --kills stream,stream,track,refine,mesh

Resumable itself: the scene is rendered once, the uninterrupted run resumes if it was stopped, a killed run
goes on from where it is. Figures (Markdown on stdout, JSON in OUT/figures.json), with the CPU they came from:
each stage's wall time and peak RSS (the stage processes' own), the stream's resident memory over the frames
(flat: at the last chunk against frame 1,000), frames/s, ATE and RPE before and after refine against the
ground truth, the loops found / accepted / rejected with each accepted loop checked against the GT poses, and
Acc / Comp of the fused cloud.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from ghost_pipe.io.step_times import cpu_model  # noqa: E402

EXE = [sys.executable, "-c", "from ghost_pipe.cli import main; main()"]
STAGES = ("decode", "stream", "track", "refine", "fuse", "mesh", "evaluate")
# Every stage on, as `ghost-pipe run INPUT` sets them, with evaluate bounded as the demo's: 24 frames for the
# cloud and depth metrics (their ICP is over every pixel pair of those frames), every frame (up to 10,000)
# for the trajectory.
SETTINGS = ("--set", "evaluate.max_frames=24", "--set", "evaluate.trajectory_max_frames=10000")


def events(run: Path) -> list[dict]:
    path = run / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def render(scene: Path, frames: int, seed: int) -> float:
    if (scene / "scene.json").is_file():
        return json.loads((scene / "render.json").read_text())["seconds"]
    t0 = time.perf_counter()
    subprocess.run(EXE + ["make-scene", "--frames", str(frames), "--width", "378", "--height", "294", "--seed",
                          str(seed), "--path", "figure8", "--gt-stride", "8", str(scene)], check=True)
    seconds = time.perf_counter() - t0
    (scene / "render.json").write_text(json.dumps({"seconds": seconds}) + "\n")
    return seconds


def run_to_end(scene: Path, root: Path, name: str) -> float:
    """`ghost-pipe run` (or resume) until the job is done; its wall seconds over every session."""
    t0 = time.perf_counter()
    command = ["run", str(scene / "seq-01"), "--root", str(root), "--no-progress", "--set", f"job.name={name}",
               *SETTINGS]
    done = subprocess.run(EXE + command, capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"{name}: exit {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return time.perf_counter() - t0


def killed_run(scene: Path, root: Path, name: str, kills: list[str], rng: random.Random) -> list[dict]:
    """The same job, SIGKILLed once in each of `kills` (a stage name: a random 2-20 s after that stage started
    in this session, or after its next chunk for the stream) and resumed each time; where each kill landed."""
    run, landed = root / name, []
    command = ["run", str(scene / "seq-01"), "--root", str(root), "--no-progress", "--set", f"job.name={name}",
               *SETTINGS]
    for stage in kills:
        seen = len(events(run))
        proc = subprocess.Popen(EXE + command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        delay = rng.uniform(2.0, 20.0)
        started = None
        while proc.poll() is None:
            new = events(run)[seen:]
            if started is None and any(e["event"] == "stage_start" and e.get("stage") == stage for e in new):
                started = time.monotonic()
            if started is not None and time.monotonic() - started >= delay:
                if stage != "stream" or any(e["event"] == "chunk_done" for e in new):
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    break
            time.sleep(0.2)
        after = events(run)[seen:]
        running = [e.get("stage") for e in after if e["event"] == "stage_start"]
        landed.append({"planned": stage, "killed": proc.returncode == -signal.SIGKILL,
                       "in_stage": running[-1] if running else None,
                       "frames_done": max([e["frames_done"] for e in after if e["event"] == "chunk_done"],
                                          default=None)})
        print(f"kill {len(landed)}: {landed[-1]}", flush=True)
    run_to_end(scene, root, name)
    return landed


def gt_poses(scene: Path) -> np.ndarray:
    files = sorted((scene / "seq-01").glob("frame-*.pose.txt"))
    return np.stack([np.loadtxt(f) for f in files])


def loop_checks(run: Path, poses: np.ndarray) -> list[dict]:
    """Each loop refine measured, with the GT's word on it: the two cameras' distance and the angle between
    their gazes (a true loop sees the same place: under 1 m and 60 deg apart)."""
    import pyarrow.parquet as pq
    path = run / "refine" / "loops.parquet"
    if not path.is_file():
        return []
    rows = pq.read_table(path).to_pylist()
    for r in rows:
        a, b = poses[r["query_frame"]], poses[r["match_frame"]]
        r["gt_distance_m"] = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
        r["gt_gaze_deg"] = float(np.degrees(np.arccos(np.clip(a[:3, 2] @ b[:3, 2], -1.0, 1.0))))
        r["gt_true"] = r["gt_distance_m"] < 1.0 and r["gt_gaze_deg"] < 60.0
    return rows


def figures(run: Path, scene: Path, wall: float, render_s: float, frames: int) -> dict:
    ev = events(run)
    peaks: dict[str, float] = {}
    for e in ev:
        if e["event"] == "stage_process_done" and e.get("peak_rss_mib") is not None:
            peaks[e["stage"]] = max(peaks.get(e["stage"], 0.0), e["peak_rss_mib"])
    seconds = {s: json.loads((run / "manifests" / f"{s}.json").read_text()).get("seconds") for s in STAGES
               if (run / "manifests" / f"{s}.json").is_file()}
    chunks = [e for e in ev if e["event"] == "chunk_done"]
    at_1000 = next((e for e in chunks if e["frames_done"] >= min(1000, frames)), chunks[0])
    metrics = json.loads((run / "metrics.json").read_text())
    loops = loop_checks(run, gt_poses(scene))
    extent = gt_poses(scene)[:, :3, 3]
    return {"cpu": cpu_model(), "frames": frames, "render_s": render_s, "run_wall_s": wall,
            "stage_seconds": seconds, "stage_peak_rss_mib": peaks,
            "stream_rss_mib": {"at_frame": at_1000["frames_done"], "then": at_1000["rss_mib"],
                               "last": chunks[-1]["rss_mib"], "max": max(e["rss_mib"] for e in chunks)},
            "stream_fps": frames / seconds["stream"] if seconds.get("stream") else None,
            "path_extent_m": float(np.max(extent.max(0) - extent.min(0))),
            "trajectory_before_refine": metrics.get("trajectory_before_refine"),
            "trajectory": metrics.get("trajectory"), "trajectory_head": metrics.get("trajectory_head"),
            "reconstruction": metrics.get("reconstruction"), "depth": metrics.get("depth"),
            "loops": {"candidates": len(loops), "accepted": sum(r["accepted"] for r in loops),
                      "accepted_false": sum(r["accepted"] and not r["gt_true"] for r in loops),
                      "rejected_true": sum(not r["accepted"] and r["gt_true"] for r in loops),
                      "reasons": sorted({r["reason"] for r in loops if not r["accepted"]})[:8]}}


def markdown(f: dict) -> str:
    stages_s = sum(v for v in f["stage_seconds"].values() if v)
    lines = [f"{f['frames']} frames (figure8, 378x294 rendered in {f['render_s']:.0f} s, streamed at 126x98); "
             f"the stages {stages_s / 60:.1f} min in all (this invocation of `ghost-pipe run` {f['run_wall_s'] / 60:.1f} "
             f"min: a resumed run counts only what it ran); {f['cpu']}", "",
             "| stage | seconds | peak RSS MiB |", "|---|---:|---:|"]
    for s in STAGES:
        lines.append(f"| {s} | {f['stage_seconds'].get(s) or float('nan'):.1f} | "
                     f"{f['stage_peak_rss_mib'].get(s, float('nan')):.0f} |")
    r = f["stream_rss_mib"]
    lines += ["", f"stream: {f['stream_fps']:.2f} frames/s; RSS {r['then']:.0f} MiB at frame {r['at_frame']}, "
              f"{r['last']:.0f} at the last chunk ({r['last'] / r['then'] - 1:+.1%}), {r['max']:.0f} at most"]
    b, a, h = f["trajectory_before_refine"] or {}, f["trajectory"] or {}, f["trajectory_head"] or {}
    ext = f["path_extent_m"]
    if a.get("ate_rmse") is not None:
        before = b.get("ate_rmse", a["ate_rmse"])
        lines.append(f"ATE: camera head {h.get('ate_rmse', float('nan')):.3f} m; tracked {before:.3f} m "
                     f"({before / ext:.1%} of the path's {ext:.2f} m extent) -> refined {a['ate_rmse']:.3f} m "
                     f"({a['ate_rmse'] / ext:.1%}); RPE rotation {b.get('rpe_rotation_deg', float('nan')):.3f} -> "
                     f"{a.get('rpe_rotation_deg', float('nan')):.3f} deg")
    lp = f["loops"]
    lines.append(f"loops: {lp['candidates']} candidates, {lp['accepted']} accepted ({lp['accepted_false']} false by "
                 f"the GT poses), {lp['candidates'] - lp['accepted']} rejected ({lp['rejected_true']} of them true)")
    rec = f["reconstruction"] or {}
    if rec:
        lines.append(f"fused cloud: Acc {rec['acc']:.4f} m, Comp {rec['comp']:.4f} m, NC {rec['nc']:.3f}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--kills", default="", help="stages to SIGKILL a second run in, in order (comma-separated)")
    args = ap.parse_args()
    out = (args.out or REPO / "outputs" / f"walkthrough-{args.frames}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    scene = out / "scene"
    render_s = render(scene, args.frames, args.seed)
    wall = run_to_end(scene, out / "runs", "walk")
    result = figures(out / "runs" / "walk", scene, wall, render_s, args.frames)
    if args.kills:
        landed = killed_run(scene, out / "runs", "walk-killed", args.kills.split(","), random.Random(args.seed))
        from tests.pipeline_support import assert_same_outputs
        assert_same_outputs(out / "runs" / "walk", out / "runs" / "walk-killed")
        result["kills"] = {"landed": landed, "outputs_identical": True}
    (out / "figures.json").write_text(json.dumps(result, indent=1) + "\n")
    print(markdown(result))
    if args.kills:
        print(f"kills: {len(result['kills']['landed'])}, in "
              f"{', '.join(str(k['in_stage']) for k in result['kills']['landed'])}; outputs byte-identical")


if __name__ == "__main__":
    main()
