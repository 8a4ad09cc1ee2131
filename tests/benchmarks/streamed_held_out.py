"""Weights on held-out clips streamed as the demo streams them (training/streamed_evaluation.py).

    .venv/bin/python tests/benchmarks/streamed_held_out.py WEIGHTS.safetensors [...] [--clips 4] [--frames 240]
        [--policy ghost] [--frames-per-layer 12] [--json OUT.json]

One row per weights file (the built-in demo weights: ghost_pipe/weights/demo.safetensors): depth AbsRel (one
median scale a clip), relative-rotation error over all pairs and consecutive pairs against the identity's,
frames with a non-finite camera. A candidate of issue 28 is compared with the shipped weights here before the
demo is run on it. One torch thread, as the demo.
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="+", type=Path)
    parser.add_argument("--clips", type=int, default=4)
    parser.add_argument("--frames", type=int, default=240)
    parser.add_argument("--policy", default="ghost")
    parser.add_argument("--frames-per-layer", type=int, default=BUDGET_FRAMES_PER_LAYER)
    parser.add_argument("--supersample", type=int, default=1, help="3: images as the demo's (3x renders brought down)")
    parser.add_argument("--json", type=Path, default=None)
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
                              supersample=args.supersample)
        m, i = r["model"], r["identity"]
        print(f"| {path} | {m['abs_rel']:.4f} | {m['rotation_deg_all_pairs']:.2f} ({i['rotation_deg_all_pairs']:.2f}) "
              f"| {m['rotation_deg_consecutive']:.2f} ({i['rotation_deg_consecutive']:.2f}) | {m['nonfinite']:.1f} "
              f"| {time.perf_counter() - start:.0f} |", flush=True)
        results[str(path)] = r
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
