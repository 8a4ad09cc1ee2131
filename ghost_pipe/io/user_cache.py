"""The per-user cache folder of what ghost-pipe learns about this machine across runs (step times, checkpoint
hashes): $GHOST_PIPE_CACHE, else $XDG_CACHE_HOME/ghost-pipe, else ~/.cache/ghost-pipe. Only ever a cache:
everything in it can be deleted, and failing to write it never fails a run."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    if os.environ.get("GHOST_PIPE_CACHE"):
        return Path(os.environ["GHOST_PIPE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ghost-pipe"
