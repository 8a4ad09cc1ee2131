"""`state.json`: a job's status record (queued, running, done, stopped, failed, cancelled, interrupted).

`stopped`: the stages asked for (`run --until`) are done, the rest not.

Written atomically by the runner at every change of stage and after each chunk; the live numbers between
those come from the heartbeat in `lock.json`. A record that says `running` while no live heartbeat exists
is shown as `interrupted`: its process died, and `resume` (or a worker) continues it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ghost_pipe.io.atomic import write_json_atomic
from ghost_pipe.io.run_folder import CANCEL_FILE, STATE_FILE

STATES = ("queued", "running", "done", "stopped", "failed", "cancelled", "interrupted")


def read_state(run_dir: str | Path) -> dict[str, Any]:
    try:
        return json.loads((Path(run_dir) / STATE_FILE).read_text())
    except (OSError, ValueError):
        return {}


def write_state(run_dir: str | Path, **changes: Any) -> dict[str, Any]:
    run_dir = Path(run_dir)
    state = read_state(run_dir)
    state.update(changes)
    state["updated"] = time.time()
    write_json_atomic(run_dir / STATE_FILE, state)
    return state


def cancel_requested(run_dir: str | Path) -> bool:
    return (Path(run_dir) / CANCEL_FILE).exists()
