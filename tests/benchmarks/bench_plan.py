"""`ghost-pipe plan` on a vggt-1b job with a full-size checkpoint: its wall time and peak RSS (issue 30, point 2).

    .venv/bin/python tests/benchmarks/bench_plan.py [--out /tmp/bench_plan] [--calibrate 0]

Writes a .safetensors checkpoint with the official model's keys and shapes (4.8 GB of float32, as a sparse
file: the header is real, the data pages are holes, so it costs no disk), a job on the nine example
photographs at 518 x 392 with it, and times `ghost-pipe plan` in a fresh process (peak RSS from getrusage of
the child). With --calibrate N the plan loads the model and measures N steps, as it always did before.
"""

from __future__ import annotations

import argparse
import json
import resource
import struct
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def sparse_checkpoint(path: Path) -> int:
    """A vggt-1b .safetensors file whose tensors are all zero pages never written; returns its size."""
    import torch

    from ghost_pipe.model import StreamVGGT, get_config
    with torch.device("meta"):
        model = StreamVGGT(get_config("vggt-1b"))
    header, offset = {}, 0
    for name, tensor in model.state_dict().items():
        size = tensor.numel() * 4
        header[name] = {"dtype": "F32", "shape": list(tensor.shape), "data_offsets": [offset, offset + size]}
        offset += size
    blob = json.dumps(header).encode()
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        f.truncate(8 + len(blob) + offset)
    return 8 + len(blob) + offset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_plan"))
    ap.add_argument("--calibrate", type=int, default=0)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoint = args.out / "vggt-1b.safetensors"
    size = sparse_checkpoint(checkpoint)
    job = args.out / "plan.toml"
    job.write_text(f'[job]\nname = "plan"\n[input]\npath = "{REPO / "tests" / "data" / "example_building"}"\n'
                   f'kind = "images"\n[decode]\nwidth = 518\n[model]\npreset = "vggt-1b"\n'
                   f'checkpoint = "{checkpoint}"\ndevice = "cpu"\n[stream]\npolicy = "ghost"\nbudget = 100000\n')
    cmd = [sys.executable, "-c", "from ghost_pipe.cli import main; main()", "plan", str(job),
           "--root", str(args.out / "runs"), "--no-spec", "--calibrate", str(args.calibrate)]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(done.stdout + done.stderr)
    print(f"checkpoint {size / 1e9:.2f} GB (sparse); plan --calibrate {args.calibrate}: {wall:.2f} s wall, "
          f"peak RSS {peak:.0f} MiB, exit {done.returncode}")


if __name__ == "__main__":
    main()
