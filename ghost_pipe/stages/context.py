"""What a stage is given besides its parameters: the run folder, an event sink, progress bars, a stop check.

Stages know nothing of jobs or the CLI; the runner passes a `StageContext` that connects them to the job's
events.jsonl, tqdm and cancellation. The defaults make every stage callable on its own (tests, notebooks).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm


class StageError(RuntimeError):
    """An expected failure of a stage (empty result, unreadable input): a one-line message for the user."""


class StopRequested(Exception):
    """Raised inside a stage when the job was cancelled; the stage stops at a consistent point."""


class CheckpointStop(Exception):
    """Raised inside a stage asked to checkpoint and stop (a preemption or time-limit warning): what it had
    done is saved (the stream: a partial snapshot of its unfinished chunk), and resume continues from there."""


def _no_event(event: str, **fields: Any) -> None:
    return None


def _no_stop() -> bool:
    return False


@dataclass
class StageContext:
    run_dir: Path
    emit: Callable[..., None] = _no_event                 # emit(event, **fields): one line of events.jsonl
    stop_requested: Callable[[], bool] = _no_stop         # polled between frames
    # polled between frames: a pending request to save progress and stop ({signal, received, ...}) or None
    checkpoint_requested: Callable[[], dict | None] = lambda: None
    show_progress: bool | None = None                    # None: a bar only on a terminal (tqdm's rule)
    # on_progress(stage, done, total, **live): live figures beside the counts (the stream: kv_mib, kv_tokens)
    on_progress: Callable[..., None] = field(default=lambda stage, done, total, **live: None)
    warn: Callable[[str], None] = field(default=lambda message: None)

    def progress(self, iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
                 initial: int = 0, unit: str = "frame") -> tqdm:
        return tqdm(iterable, total=total, desc=desc, initial=initial, unit=unit, leave=False,
                    disable=None if self.show_progress is None else not self.show_progress, dynamic_ncols=True)

    def check_stop(self) -> None:
        if self.stop_requested():
            raise StopRequested()
        if self.checkpoint_requested():
            raise CheckpointStop()

    def path(self, *parts: str) -> Path:
        return self.run_dir.joinpath(*parts)


def throughput(started: float, **counts: int) -> dict[str, float]:
    """A stage's rates for its summary (the manifest, stage_done): {"seconds", "<name>_per_s", ...} from its
    `time.perf_counter()` start and the counts it processed, e.g. throughput(t0, frames=240, points=1.2e6)."""
    seconds = max(time.perf_counter() - started, 1e-9)
    return {"seconds": round(seconds, 3), **{f"{name}_per_s": round(n / seconds, 1) for name, n in counts.items()}}
