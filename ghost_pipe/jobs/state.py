"""`state.json`: a job's status record (queued, running, done, stopped, failed, cancelled, interrupted).

`stopped`: the stages asked for (`run --until`) are done, the rest not.

Written atomically by the runner at every change of stage and after each chunk; the live numbers between
those come from the heartbeat in `lock.json`. A record that says `running` while no live heartbeat exists
is shown as `interrupted`: its process died, and `resume` (or a worker) continues it.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from ghost_pipe.io.atomic import write_json_atomic
from ghost_pipe.io.run_folder import CANCEL_FILE, CHECKPOINT_FILE, STATE_FILE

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


def checkpoint_request(run_dir: str | Path) -> dict[str, Any] | None:
    """The pending checkpoint request of a run ({signal, received, pid, host}), or None."""
    path = Path(run_dir) / CHECKPOINT_FILE
    try:
        text = path.read_text()
    except OSError:
        return None
    try:
        return dict(json.loads(text))
    except (ValueError, TypeError):
        return {"signal": "unknown"}        # being written, or written by hand: still a request


def request_checkpoint(run_dir: str | Path, signal_name: str) -> None:
    """Ask the job running in `run_dir` to save its progress and stop. Called from signal handlers (in the
    runner and in a stage's process, whichever the signal reaches): one small write, the first one kept."""
    path = Path(run_dir) / CHECKPOINT_FILE
    if path.exists():
        return
    try:
        path.write_text(json.dumps({"signal": signal_name, "received": round(time.time(), 3), "pid": os.getpid(),
                                    "host": socket.gethostname()}))
    except OSError:
        pass


# ---- process failures and the retry rule ---------------------------------------------------------------------
# A stage whose process died (a signal, an exit status, a time, stall or memory limit) may have met a passing
# condition (another job's memory, a flaky driver): a worker retries such a job once. Failed the same way
# twice (same stage, same kind) it is not retried automatically; `status` shows why.
MAX_SAME_FAILURES = 2


def record_process_failure(run_dir: str | Path, stage: str, kind: str, error: str) -> dict[str, Any]:
    """Mark the job failed by a death of its stage's process; returns the new state (with `retry`)."""
    history = list(read_state(run_dir).get("failures") or [])
    history.append({"stage": stage, "kind": kind, "time": round(time.time(), 3)})
    same = sum(1 for f in history if (f["stage"], f["kind"]) == (stage, kind))
    retry = same < MAX_SAME_FAILURES
    if not retry:
        error = (f"{error} [failed this way {same} times: not retried automatically; fix the cause, "
                 "then `ghost-pipe resume`]")
    return write_state(run_dir, state="failed", stage=stage, error=error, failures=history[-20:], retry=retry)


def retry_allowed(state: dict[str, Any]) -> bool:
    """Whether a worker may take this failed job again on its own (see MAX_SAME_FAILURES)."""
    return state.get("state") == "failed" and bool(state.get("retry"))
