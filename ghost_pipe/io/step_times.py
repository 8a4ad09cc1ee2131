"""What the model's step has cost on this machine: one line per finished stream session, for `ghost-pipe plan`.

    user_cache.cache_dir()/step_times.jsonl

Each line: the machine (CPU model, device), the shape of the work (preset, frame size, policy, budget, threads,
compute dtype) and the mean step time over the session's frames. `plan` answers its ETA from the latest
line that matches the job's shape on this machine instead of loading the model and timing steps itself (a
vggt-1b checkpoint is 4.8 GB: loading it took minutes and 9.6 GB of RAM). Writing is best-effort: a read-only
home never fails a stream.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
from pathlib import Path
from typing import Any

from ghost_pipe.io.user_cache import cache_dir

FILE = "step_times.jsonl"
SHAPE_KEYS = ("cpu", "device", "preset", "height", "width", "policy", "budget", "threads", "compute_dtype")
MAX_LINES = 2000          # older lines are dropped when the file passes this


def cpu_model() -> str:
    """The CPU's model name (`lscpu`'s "Model name"): step times are only comparable on the same one."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def record(shape: dict[str, Any], seconds_per_frame: float, frames: int) -> None:
    """Append one session's mean step time (best-effort)."""
    line = {**{k: shape.get(k) for k in SHAPE_KEYS}, "seconds_per_frame": float(seconds_per_frame),
            "frames": int(frames), "at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    path = cache_dir() / FILE
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(line, sort_keys=True) + "\n")
        if path.stat().st_size > MAX_LINES * 400:
            lines = path.read_text(encoding="utf-8").splitlines()[-MAX_LINES // 2:]
            tmp = path.with_suffix(".tmp")
            tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
            os.replace(tmp, path)
    except OSError:
        pass


def lookup(shape: dict[str, Any]) -> dict[str, Any] | None:
    """The latest recorded line whose shape equals `shape` on every key it gives (None: no such line)."""
    path = cache_dir() / FILE
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError:
        return None
    for text in reversed(lines):
        try:
            line = json.loads(text)
        except ValueError:
            continue                       # a line torn by a crash mid-append
        if all(line.get(k) == v for k, v in shape.items()):
            return line
    return None
