"""Step time per frame against the number of cached frames, and peak RSS.

    .venv/bin/python tests/benchmarks/bench_step.py [--presets small vggt-1b] [--cached 1 8 32 128]

The cache is filled with T frames of random keys/values (attention cost depends only on the retained length),
then the median of a few timed steps is reported. Figures go into tests/benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import platform
import resource
import statistics
import time

import torch

from ghost_pipe.model import load_streamvggt


def fill_cache(model, state, frames: int, tokens: int) -> None:
    cfg = model.cfg
    dtype = torch.bfloat16 if model.device.type == "cuda" else torch.float32
    for cache in state.cache.layers:
        for f in range(frames):
            k = torch.randn(1, cfg.num_heads, tokens, cfg.head_dim, device=model.device, dtype=dtype)
            cache.append(k, torch.randn_like(k), frame_index=f)
    state.frames_seen = frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", nargs="+", default=["small", "vggt-1b"])
    ap.add_argument("--cached", nargs="+", type=int, default=[1, 8, 32, 128])
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}, device {args.device}")
    print("| preset | input | cached frames | KV MiB | step s (median) |")
    print("|---|---|---:|---:|---:|")
    for preset in args.presets:
        # Small preset at the standard 518x392; the full-size model at 126x98 so a CPU can run it.
        h = args.height or (392 if preset != "vggt-1b" else 98)
        w = args.width or (518 if preset != "vggt-1b" else 126)
        model = load_streamvggt(None, preset=preset, device=args.device)
        image = torch.rand(3, h, w, device=args.device)
        P = model.cfg.tokens_per_frame(h, w)
        model.step(image, model.new_state())   # warm-up: first-call allocations are not a per-frame cost
        for T in args.cached:
            state = model.new_state()
            fill_cache(model, state, T, P)
            times = []
            for _ in range(args.repeats):
                snap = {c: c.length for c in state.cache.layers}
                if args.device == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                model.step(image, state)
                if args.device == "cuda":
                    torch.cuda.synchronize()
                times.append(time.perf_counter() - t0)
                for c, n in snap.items():   # drop the appended frame so every repeat sees T cached frames
                    c.keep(torch.arange(n))
                state.frames_seen = T
            print(f"| {preset} | {w}x{h} | {T} | {state.kv_bytes() / 2**20:.1f} | {statistics.median(times):.3f} |",
                  flush=True)
        del model
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"\npeak RSS {peak:.2f} GiB")
    if args.device == "cuda":
        print(f"peak CUDA memory {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB")


if __name__ == "__main__":
    main()
