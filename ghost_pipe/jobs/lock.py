"""One worker per job: an OS file lock on `<run>/lock`, plus a heartbeat in `<run>/lock.json`.

The exclusion is `fcntl.flock` on a lock file that is never deleted: the kernel drops the lock when its
holder dies, however it dies (SIGKILL, power loss, reboot), so a crashed run never leaves a lock that blocks
resume (Meshroom #2008). `lock.json` says who holds the job (pid, host, start) and is rewritten every few
seconds with the current stage and progress; `status` reads it without touching the lock, and a heartbeat
older than `STALE_AFTER_S` shows the holder as gone. Local file systems only (flock on NFS is unreliable).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ghost_pipe.io.atomic import write_json_atomic
from ghost_pipe.io.run_folder import HOLDER_FILE, LOCK_FILE

HEARTBEAT_S = 2.0
STALE_AFTER_S = 30.0


class JobLockedError(RuntimeError):
    """Another live process holds the job."""


def read_holder(run_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((run_dir / HOLDER_FILE).read_text())
    except (OSError, ValueError):
        return None


def heartbeat_age(holder: dict[str, Any] | None) -> float | None:
    if not holder or "heartbeat" not in holder:
        return None
    return max(0.0, time.time() - float(holder["heartbeat"]))


class JobLock:
    """`with JobLock(run_dir) as lock:` holds the job; `lock.previous` is a dead holder's record, if any."""

    def __init__(self, run_dir: str | Path, info: Callable[[], dict[str, Any]] | None = None,
                 interval: float = HEARTBEAT_S) -> None:
        self.run_dir = Path(run_dir)
        self.info = info or (lambda: {})
        self.interval = interval
        self.previous: dict[str, Any] | None = None
        self._fd: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = 0.0
        self._writing = threading.Lock()      # beats share one temp file name; release() must not race them

    def acquire(self) -> "JobLock":
        fd = os.open(self.run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)     # the umask decides (io/atomic)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            holder = read_holder(self.run_dir) or {}
            age = heartbeat_age(holder)
            who = f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}"
            beat = f", heartbeat {age:.0f} s ago" if age is not None else ""
            raise JobLockedError(f"{self.run_dir}: job is being run by {who}{beat}") from None
        self._fd = fd
        # A holder record left behind means its writer died without releasing: report it, then take over.
        self.previous = read_holder(self.run_dir)
        self._started = time.time()
        self.beat()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="ghost-pipe-heartbeat", daemon=True)
        self._thread.start()
        return self

    def _record(self) -> dict[str, Any]:
        return {"pid": os.getpid(), "host": socket.gethostname(), "started": self._started,
                "heartbeat": time.time(), **self.info()}

    def beat(self) -> None:
        """Rewrite `lock.json` now (the runner calls it when a stage or a stage's step begins, so `status`
        names a step shorter than the heartbeat's interval)."""
        with self._writing:
            if self._fd is None:
                return         # released: lock.json is gone and stays gone
            try:
                write_json_atomic(self.run_dir / HOLDER_FILE, self._record(), durable=False)
            except OSError:
                pass   # a missed beat is harmless; the lock itself is the kernel's

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.beat()

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._writing:           # no beat() rewrites lock.json after it is removed
            if self._fd is not None:
                (self.run_dir / HOLDER_FILE).unlink(missing_ok=True)
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> "JobLock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
