"""Weights on held-out clips streamed as the demo streams them (training/streamed_evaluation.py).

    .venv/bin/python tests/benchmarks/streamed_held_out.py WEIGHTS.safetensors [...] [--clips 4] [--frames 240]
        [--policy ghost] [--frames-per-layer 12] [--json OUT.json]

One row per weights file (the built-in demo weights: ghost_pipe/weights/demo.safetensors): depth AbsRel (one
median scale a clip), relative-rotation error over all pairs and consecutive pairs against the identity's,
frames with a non-finite camera. A candidate of issue 28 is compared with the shipped weights here before the
demo is run on it. One torch thread, as the demo.

--track: also the track stage's cameras (stages/track.py track_frames, its default parameters) from the same
outputs: the focal self-calibrated on the clip's frames (the truth beside it) and the tracked cameras' rotation
errors, the pipeline's cameras where the camera head's are not kept.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from ghost_pipe.io.step_times import cpu_model  # noqa: E402
from ghost_pipe.jobs.model_settings import BUDGET_FRAMES_PER_LAYER, CPU_WIDTH  # noqa: E402
from ghost_pipe.model import load_streamvggt  # noqa: E402
from ghost_pipe.training.streamed_evaluation import evaluate_streamed  # noqa: E402


def tracked(clip, outs) -> dict:
    """The track stage's cameras from one clip's frames and step outputs: self-calibrated on the clip (its
    frames are the model's grid: the pixel map is the identity), tracked frame to keyframe."""
    import numpy as np

    from ghost_pipe.stages import rgbd_alignment, self_calibration
    from ghost_pipe.stages.metrics.pose import relative_rotation_errors
    from ghost_pipe.stages.track import TrackParams, track_frames
    p = TrackParams()
    rgb = (clip.images.permute(0, 2, 3, 1).clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    frames = [rgbd_alignment.align_frame(t, rgb[t], o.depth.float().cpu().numpy(), o.depth_conf.float().cpu().numpy(),
                                   p.mask_share) for t, o in enumerate(outs)]
    h, w = rgb.shape[1:3]
    grid = self_calibration.SourceGrid(w, h, 1.0, 1.0, 0.0, 0.0)
    pairs = self_calibration.sample_pairs(len(frames), p.calibration_pairs, p.calibration_gap)
    model_focal = float(np.nanmedian([float(o.intrinsic[0, 0]) for o in outs]))
    cal = self_calibration.calibrate([(frames[a], frames[b]) for a, b in pairs], grid,
                                     model_focal if np.isfinite(model_focal) else None)
    head = np.stack([np.vstack([o.extrinsic.double().cpu().numpy(), [0, 0, 0, 1]]) for o in outs])
    head_K = np.stack([o.intrinsic.double().cpu().numpy() for o in outs])
    poses, _, edges = track_frames(iter(frames), grid.model_matrix(cal.focal), head, head_K, p)
    errors = relative_rotation_errors(torch.from_numpy(poses[:, :3, :3].copy()),
                                      clip.cam_from_first[:, :3, :3].double().cpu())
    return {"focal_px": cal.focal, "true_focal_px": float(clip.intrinsic[0, 0]), "all_pairs": errors["all_pairs"],
            "consecutive": errors["consecutive"], "failed": sum(not e.ok for e in edges)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="+", type=Path)
    parser.add_argument("--clips", type=int, default=4)
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--policy", default="ghost")
    parser.add_argument("--frames-per-layer", type=int, default=BUDGET_FRAMES_PER_LAYER)
    parser.add_argument("--supersample", type=int, default=1, help="3: images as the demo's (3x renders brought down)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--track", action="store_true", help="also the track stage's cameras (module docstring)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    width = CPU_WIDTH
    height = round(width * 3 / 4 / 14) * 14           # the demo's 126 x 98 (jobs/model_settings.py)
    print(f"{cpu_model()}; {args.clips} held-out clips of {args.frames} frames at {width}x{height}, "
          f"{args.policy} at {args.frames_per_layer} frames a layer, images rendered at {args.supersample}x")
    print("| weights | AbsRel | all pairs deg (identity) | consecutive deg (identity) | non-finite | s |")
    print("|---|---:|---:|---:|---:|---:|")
    results = {}
    for path in args.weights:
        start = time.perf_counter()
        model = load_streamvggt(path, preset="demo")
        r = evaluate_streamed(model, args.clips, args.frames, height, width, args.policy, args.frames_per_layer,
                              supersample=args.supersample, on_clip=tracked if args.track else None)
        m, i = r["model"], r["identity"]
        print(f"| {path} | {m['abs_rel']:.4f} | {m['rotation_deg_all_pairs']:.2f} ({i['rotation_deg_all_pairs']:.2f}) "
              f"| {m['rotation_deg_consecutive']:.2f} ({i['rotation_deg_consecutive']:.2f}) | {m['nonfinite']:.1f} "
              f"| {time.perf_counter() - start:.0f} |", flush=True)
        results[str(path)] = r
        if args.track:
            rows = [c["extra"] for c in r["per_clip"]]
            print("\n| clip | focal px (true) | tracked all pairs deg | consecutive deg | head all pairs | edges failed |")
            print("|---:|---:|---:|---:|---:|---:|")
            for k, (c, row) in enumerate(zip(r["per_clip"], rows)):
                print(f"| {k} | {row['focal_px']:.1f} ({row['true_focal_px']:.1f}) | {row['all_pairs']:.2f} | "
                      f"{row['consecutive']:.3f} | {c['model']['rotation_deg_all_pairs']:.2f} | {row['failed']} |")
            mean = {k: sum(row[k] for row in rows) / len(rows) for k in ("all_pairs", "consecutive")}
            print(f"| mean | | {mean['all_pairs']:.2f} | {mean['consecutive']:.3f} "
                  f"(identity {r['identity']['rotation_deg_consecutive']:.3f}) | "
                  f"{r['model']['rotation_deg_all_pairs']:.2f} | |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
