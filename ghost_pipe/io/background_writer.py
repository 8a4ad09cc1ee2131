"""One background thread that runs submitted tasks in order: the stream stage's writes overlap the next step.

The stepping thread submits each frame's writes, then the chunk's commit, its Parquet parts and its snapshot,
and goes on to the next frame while this thread does them. Running them in submission order, on one thread,
keeps the crash argument the stream stage makes without it: a chunk's arrays are committed before its parts,
its parts before its snapshot, so a snapshot on disk still implies its chunk's outputs and a SIGKILL anywhere
leaves at most the unfinished chunks to recompute.

Bounded: `submit` blocks while `depth` tasks wait, so a slow disk slows the stream down instead of piling
frames up in memory. While it blocks (in `submit` or `drain`) it calls `on_wait` every 50 ms: the stream stage
emits there the events its tasks hand over (a task may wait for its event to be written before it goes on).
The first error stops the thread's work (later tasks are dropped, since they would write on top of a failed
write) and is raised, the same exception object, in the submitting thread at its next `submit` or `drain`:
an ENOSPC is reported as it would be without the thread.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

import torch

_STOP = object()
_WAIT_S = 0.05


class BackgroundWriter:
    """`submit(fn, *args)` runs `fn(*args)` on the writer thread, after every task submitted before it."""

    def __init__(self, depth: int = 4, name: str = "writer", on_wait: Callable[[], None] = lambda: None) -> None:
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._on_wait = on_wait
        self._error: BaseException | None = None
        # torch's intra-op thread count is per thread: the tasks compute (quaternions, signals) with the
        # stepping thread's count, so that their floats do not depend on which thread ran them.
        self._threads = torch.get_num_threads()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        torch.set_num_threads(self._threads)
        while True:
            task = self._queue.get()
            try:
                if task is _STOP:
                    return
                if self._error is None:
                    fn, args = task
                    fn(*args)
            except BaseException as exc:  # noqa: BLE001 - handed to the submitting thread
                self._error = exc
            finally:
                self._queue.task_done()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise self._error

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue `fn(*args)`; blocks while the queue is full. Raises the writer's first error, if any."""
        self._raise_error()
        if not self._thread.is_alive():
            raise RuntimeError("the background writer is closed")
        while True:
            try:
                self._queue.put((fn, args), timeout=_WAIT_S)
                return
            except queue.Full:
                self._on_wait()
                self._raise_error()

    def drain(self) -> None:
        """Wait until every submitted task has run; raises the writer's first error, if any."""
        done = self._queue.all_tasks_done
        while True:
            with done:
                if self._queue.unfinished_tasks:
                    done.wait(_WAIT_S)
                if not self._queue.unfinished_tasks:
                    break
            self._on_wait()
        self._raise_error()

    @property
    def failed(self) -> bool:
        return self._error is not None

    def close(self) -> None:
        """Run what is queued, then stop the thread. Raises nothing: call `drain` first to see errors."""
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join()


class InlineWriter:
    """The same interface without a thread: each task runs inside `submit` (no overlap; for comparisons)."""

    failed = False

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        fn(*args)

    def drain(self) -> None:
        return None

    def close(self) -> None:
        return None


def new_writer(depth: int, name: str = "writer",
               on_wait: Callable[[], None] = lambda: None) -> BackgroundWriter | InlineWriter:
    """A BackgroundWriter of `depth` queued tasks; depth 0: an InlineWriter."""
    return InlineWriter() if depth == 0 else BackgroundWriter(depth, name, on_wait)


__all__ = ["BackgroundWriter", "InlineWriter", "new_writer"]
