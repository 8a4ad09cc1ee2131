"""The benchmarks' input of any length: the nine example photographs cycled into a folder of N frames, and the
job spec that decodes and streams it (bench_snapshot.py, bench_stream_writer.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

from ghost_pipe.jobs.spec import parse

EXAMPLES = Path(__file__).resolve().parents[1] / "data" / "example_building"


def cycled_photos_job(work: Path, frames: int, width: int, model: dict, stream: dict):
    """`frames` photographs in work/images (00000.jpg, ...), and the parsed job that reads them."""
    images = work / "images"
    images.mkdir()
    sources = sorted(EXAMPLES.glob("*.jpg"))
    for i in range(frames):
        shutil.copyfile(sources[i % len(sources)], images / f"{i:05d}.jpg")
    return parse({"job": {"name": "bench"}, "input": {"path": str(images), "kind": "images"},
                  "decode": {"width": width}, "model": model, "stream": stream}, "<bench>", work)
