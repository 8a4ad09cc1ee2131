"""What a short `ghost-pipe run` costs beyond its stages: the wall time of a whole command on the nine example
photographs (tiny model, 126 px, every stage), from a fresh process each time, for one or more checkouts.

    .venv/bin/python tests/benchmarks/bench_cli_start.py [--repeat 5] [CHECKOUT ...]

Each CHECKOUT (default: this one) is a folder holding a `ghost_pipe` package: compare two commits with
`git worktree add /tmp/old HEAD~1` and `bench_cli_start.py /tmp/old .`. Runs alternate between the checkouts
so that a neighbour's load falls on both. Prints, per checkout, the median and the spread of the command's
wall time, and the median time from the command's start to the first stage process (the fork server's
start) read from the run's events.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from ghost_pipe.io.step_times import cpu_model  # noqa: E402

JOB = """[job]
name = "b"
[input]
path = "{images}"
kind = "images"
[decode]
width = 126
[model]
preset = "tiny"
device = "cpu"
seed = 1
threads = 1
[stream]
chunk_size = 2
[mesh]
weight_threshold = 1.0
"""


def one_run(checkout: Path, work: Path) -> tuple[float, float]:
    """(wall seconds of the command, seconds from its start to the first stage process's start)."""
    job = work / "job.toml"
    job.write_text(JOB.format(images=REPO / "tests" / "data" / "example_building"))
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1"}
    started = time.time()
    done = subprocess.run([sys.executable, "-c", "from ghost_pipe.cli import main; main()", "run", str(job),
                           "--root", str(work / "out")], cwd=checkout, env=env, capture_output=True, text=True)
    wall = time.time() - started
    if done.returncode != 0:
        raise SystemExit(f"{checkout}: the run failed:\n{done.stderr[-2000:]}")
    events = [json.loads(line) for line in (work / "out" / "b" / "events.jsonl").read_text().splitlines()]
    first = next(e["t"] for e in events if e["event"] == "stage_process")
    return wall, first - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkouts", nargs="*", type=Path, default=[REPO])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    checkouts = [c.resolve() for c in args.checkouts]
    results: dict[Path, list[tuple[float, float]]] = {c: [] for c in checkouts}
    for _ in range(args.repeat):
        for checkout in checkouts:
            with tempfile.TemporaryDirectory() as work:
                results[checkout].append(one_run(checkout, Path(work)))
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; {args.repeat} runs each, alternating")
    for checkout, runs in results.items():
        walls, firsts = [w for w, _ in runs], [f for _, f in runs]
        print(f"{checkout}: command {statistics.median(walls):.2f} s (min {min(walls):.2f}, max {max(walls):.2f}); "
              f"first stage process after {statistics.median(firsts):.2f} s")


if __name__ == "__main__":
    main()
