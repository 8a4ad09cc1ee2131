"""Synthetic-scene render time per frame (issue 5 asks for tens of milliseconds at 518 x 392 on a CPU).

    .venv/bin/python tests/benchmarks/bench_synthetic.py [--width 518 --height 392 --frames 30 --device cpu]

Reports the median and the fastest of single-frame renders along the path (frames 0, 10, 20, ...), and
the per-frame time of a batched clip. Figures go into tests/benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from ghost_pipe.datasets.synthetic import SyntheticScene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=518)
    parser.add_argument("--height", type=int, default=392)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()

    scene = SyntheticScene(seed=args.seed, width=args.width, height=args.height, device=args.device)
    sync = torch.cuda.synchronize if scene.device.type == "cuda" else (lambda: None)
    for index in range(3):  # warm-up
        scene.render(index)
    times = []
    for index in range(args.frames):
        sync()
        start = time.perf_counter()
        scene.render(10 * index)
        sync()
        times.append(time.perf_counter() - start)
    sync()
    start = time.perf_counter()
    scene.render_clip(0, 8, stride=10)
    sync()
    clip = (time.perf_counter() - start) / 8
    if scene.device.type == "cuda":
        where = torch.cuda.get_device_name()
    else:
        where = f"{platform.processor() or 'cpu'}, {torch.get_num_threads()} torch threads"
    print(f"{args.width}x{args.height} on {args.device} ({where}): median {1e3 * statistics.median(times):.1f} ms, "
          f"fastest {1e3 * min(times):.1f} ms per frame over {args.frames} frames; clip of 8: {1e3 * clip:.1f} ms/frame")


if __name__ == "__main__":
    main()
