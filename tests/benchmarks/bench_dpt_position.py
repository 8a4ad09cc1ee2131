"""The DPT head's position embedding: recomputed and added as a channels-last view at every step (how the head
did it before) against cached and contiguous (now), on a vggt-1b-sized head, alternating in one process.

    .venv/bin/python tests/benchmarks/bench_dpt_position.py --threads 1 --size 518x392

Prints each forward's seconds, the medians, and whether the two give the same bits (they must).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from ghost_pipe.model.heads.dpt_head import DPTHead, _uv_embedding  # noqa: E402


def uncached_add(x: torch.Tensor, aspect: float) -> torch.Tensor:
    """The previous behaviour: the float64 embedding every call, added as the permuted view it comes as."""
    return x + 0.1 * _uv_embedding(x.shape[1], x.shape[2], x.shape[3], aspect, x.device)[None].to(x.dtype)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--size", default="518x392", help="WIDTHxHEIGHT (multiples of 14)")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.split("x"))
    torch.manual_seed(0)
    # vggt-1b's depth head: 2048-dim tokens of layers 4, 11, 17, 23, 256 features, out channels 256..1024.
    head = DPTHead(2048, 2, "exp", (4, 11, 17, 23), 256, (256, 512, 1024, 1024)).eval()
    tokens = {layer: torch.randn(1, 5 + (height // 14) * (width // 14), 2048) for layer in head.layers}
    cached = head._pos.add
    seconds: dict[str, list[float]] = {"recomputed": [], "cached": []}
    outputs = {}
    with torch.inference_mode():
        for _ in range(args.repeats):
            for name, add in (("recomputed", uncached_add), ("cached", cached)):
                head._pos.add = add
                start = time.perf_counter()
                outputs[name] = head(tokens, height, width, 5)
                seconds[name].append(time.perf_counter() - start)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {width}x{height}")
    for name, values in seconds.items():
        print(f"{name:>10}: median {statistics.median(values[1:]):.3f} s  ({', '.join(f'{v:.2f}' for v in values)})")
    same = all(torch.equal(a, b) for a, b in zip(outputs["recomputed"], outputs["cached"]))
    print(f"same bits: {same}")


if __name__ == "__main__":
    main()
