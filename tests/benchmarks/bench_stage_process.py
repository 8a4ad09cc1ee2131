"""What running each stage in its own supervised process costs: one job, isolated against in-process.

    .venv/bin/python tests/benchmarks/bench_stage_process.py --frames 6 --repeats 3

The nine example photographs (the first N) through the tiny preset, every stage, in one Python process:
first with `[limits] isolate = true` (the default: a stage process forked from the fork server per stage),
then with `isolate = false`, alternating, `--repeats` times each. Prints per-stage seconds (from the
manifests) and the whole job's wall time; the first isolated run includes starting the fork server.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from ghost_pipe.jobs.queue import run_job
from ghost_pipe.jobs.spec import parse
from ghost_pipe.stages.registry import STAGE_NAMES

EXAMPLES = Path(__file__).resolve().parents[1] / "data" / "example_building"


def one_run(root: Path, name: str, isolate: bool, frames: int) -> tuple[float, dict[str, float]]:
    data = {"job": {"name": name}, "input": {"path": str(EXAMPLES), "kind": "images"},
            "decode": {"width": 126, "max_frames": frames},
            "model": {"preset": "tiny", "device": "cpu", "seed": 1, "threads": 1},
            "stream": {"chunk_size": 4}, "mesh": {"weight_threshold": 1.0}, "limits": {"isolate": isolate}}
    spec = parse(data, "<bench>", root)
    t0 = time.perf_counter()
    run_dir, _ = run_job(root / "out", spec)
    wall = time.perf_counter() - t0
    stages = {s: json.loads((run_dir / "manifests" / f"{s}.json").read_text())["seconds"] for s in STAGE_NAMES}
    return wall, stages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    results: dict[bool, list[tuple[float, dict]]] = {True: [], False: []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for isolate in (True, False):
                results[isolate].append(one_run(Path(tmp), f"r{i}-{int(isolate)}", isolate, args.frames))
    print(f"{'mode':<12} {'run':>3} {'wall s':>7} " + " ".join(f"{s:>9}" for s in STAGE_NAMES))
    for isolate, runs in results.items():
        for i, (wall, stages) in enumerate(runs):
            print(f"{'isolated' if isolate else 'in-process':<12} {i:>3} {wall:>7.2f} "
                  + " ".join(f"{stages[s]:>9.2f}" for s in STAGE_NAMES))
    for isolate, runs in results.items():
        later = [w for w, _ in runs[1:]] or [runs[0][0]]
        print(f"median wall ({'isolated' if isolate else 'in-process'}, runs after the first): "
              f"{statistics.median(later):.2f} s")


if __name__ == "__main__":
    main()
