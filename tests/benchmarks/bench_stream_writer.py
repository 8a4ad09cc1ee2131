"""The stream stage with its writes on the background thread against writes in the stepping thread.

    .venv/bin/python tests/benchmarks/bench_stream_writer.py --preset tiny --width 518 --frames 96 --chunk 16
    .venv/bin/python tests/benchmarks/bench_stream_writer.py --preset small --width 518 --frames 48 --chunk 16

The nine example photographs are cycled into N frames and decoded once; then the real stream stage
(`run_stream`) runs on copies of that run folder, alternating write_queue=0 (every write in the stepping
thread, as before the writer existed) and write_queue=4 (the default), `--repeats` times each. Per run: the
session's wall time (model loading excluded), the model steps' own time, and what is left (loads, writes,
Parquet, snapshots, waits). The outputs of every run are compared with the first run's: the writer changes
timing, never bytes. Figures go into tests/benchmarks/README.md.

On a GPU (`--device cuda`) each run also counts the host syncs inside the stream loop
(`torch.cuda.set_sync_debug_mode("warn")`) and prints where the most frequent ones come from: with the full
cache there should be none per frame outside the ones a policy needs for its choice.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import statistics
import tempfile
import traceback
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from ghost_pipe.jobs.backends.registry import make_executor
from ghost_pipe.jobs.runner import Runner
from ghost_pipe.stages.context import StageContext
from ghost_pipe.stages.stream import run_stream

from cycled_photos import cycled_photos_job


def _same_arrays(a: Path, b: Path) -> bool:
    files = sorted(p.relative_to(a) for p in (a / "stream").rglob("*.npy"))
    return bool(files) and all(np.array_equal(np.load(a / f), np.load(b / f)) for f in files)


class _SyncCounter:
    """Counts CUDA host syncs (sync debug mode "warn") by the innermost ghost_pipe line that made them."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.sites: Counter = Counter()

    def __enter__(self) -> "_SyncCounter":
        if self.enabled:
            self._catch = warnings.catch_warnings()
            self._catch.__enter__()
            warnings.simplefilter("always")
            warnings.showwarning = self._record
            torch.cuda.set_sync_debug_mode("warn")
        return self

    def _record(self, message, category, filename, lineno, file=None, line=None) -> None:
        frames = [f for f in traceback.extract_stack() if "ghost_pipe" in f.filename]
        site = f"{Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else f"{Path(filename).name}:{lineno}"
        self.sites[site] += 1

    def __exit__(self, *exc) -> None:
        if self.enabled:
            torch.cuda.set_sync_debug_mode("default")
            self._catch.__exit__(*exc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--policy", default="full")
    ap.add_argument("--budget", type=int, default=0)
    ap.add_argument("--allocation", default="")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_stream_writer_"))
    try:
        spec = cycled_photos_job(work, args.frames, args.width,
                                 {"preset": args.preset, "device": args.device, "threads": args.threads},
                                 {"chunk_size": args.chunk, "policy": args.policy, "budget": args.budget,
                                  **({"allocation": args.allocation} if args.allocation else {})})
        decoded = work / "decoded"
        runner = Runner(decoded, spec, show_progress=False, until="decode", executor=make_executor())
        runner.run()
        key = runner.stage_keys()["stream"]
        results: dict[int, list[dict]] = {0: [], 4: []}
        first: Path | None = None
        for rep in range(args.repeats):
            for depth in (0, 4):
                run = work / f"run-{rep}-{depth}"
                shutil.copytree(decoded, run)
                with _SyncCounter(args.device == "cuda") as syncs:
                    s = run_stream(StageContext(run, show_progress=False), spec.params("model"),
                                   spec.params("stream"), key, write_queue=depth)
                if syncs.enabled:
                    print(f"write_queue={depth}: {sum(syncs.sites.values())} host syncs in {s['frames']} frames; "
                          f"most frequent: {syncs.sites.most_common(5)}")
                wall = s["frames"] / s["session_fps"]
                steps = s["frames"] / s["model_fps"]
                results[depth].append({"wall": wall, "steps": steps})
                if first is None:
                    first = run
                else:
                    assert _same_arrays(first, run), f"outputs of {run.name} differ from {first.name}"
                    shutil.rmtree(run)
        threads = args.threads or torch.get_num_threads()
        print(f"# {args.preset} {args.width} px, {args.frames} frames, chunks of {args.chunk}, policy {args.policy}"
              f"{f' budget {args.budget}' if args.budget else ''}; torch {torch.__version__}, {threads} torch "
              f"thread(s), {platform.processor() or platform.machine()}, {args.repeats} runs each, alternating")
        print(f"{'writes':<22} {'session s':>10} {'steps s':>8} {'rest s':>7} {'rest share':>10} {'frames/s':>9}")
        for depth, label in ((0, "in the stepping thread"), (4, "background (queue 4)")):
            wall = statistics.median(r["wall"] for r in results[depth])
            steps = statistics.median(r["steps"] for r in results[depth])
            print(f"{label:<22} {wall:>10.2f} {steps:>8.2f} {wall - steps:>7.2f} {(wall - steps) / wall:>10.1%} "
                  f"{args.frames / wall:>9.2f}")
        print("outputs identical in every run")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
