"""`ghost-pipe bench`, running: every cell of a matrix (bench_matrix.py) as an ordinary job, then its results
(bench_results.py); bench.json and events.jsonl beside the cells."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ghost_pipe.experiments.bench_matrix import Matrix, default_out, validate_cells, value_tag
from ghost_pipe.experiments.bench_results import collect_results, write_results


BENCH_JSON = "bench.json"


@dataclass
class BenchResult:
    out: Path
    rows: list[dict[str, Any]]
    markdown: Path
    parquet: Path
    status: dict[str, str]                 # cell -> done | cached | failed
    errors: dict[str, str]                 # cell -> one-line error

    @property
    def failed(self) -> list[str]:
        return [c for c, s in self.status.items() if s == "failed"]


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def describe(matrix: Matrix) -> list[str]:
    """One line per cell (for --dry-run and the log)."""
    budgets = sorted({c.budget for c in matrix.cells if c.budget})
    budget_list = ", ".join(f"{b:,}" for b in budgets) or "none"
    lines = [f"{matrix.name}: {len(matrix.cells)} cells: {_count(len(matrix.methods), 'method')} "
             f"(budgets {budget_list}) x {_count(len(matrix.sequences), 'sequence')} "
             f"({matrix.dataset} under {matrix.root})"]
    for c in matrix.cells:
        params = ", ".join(f"{k}={value_tag(v)}" for k, v in c.method.params.items())
        lines.append(f"  {c.name}: policy {c.method.policy}" + (f", budget {c.budget}" if c.budget else "")
                     + (f", allocation {c.method.allocation}" if c.method.allocation else "")
                     + (f", {params}" if params else ""))
    return lines


def run_bench(matrix: Matrix, out: str | Path | None = None, *, show_progress: bool | None = None,
              log: Callable[[str], None] | None = None) -> BenchResult:
    """Run every cell that is not done (overnight mode: a failed cell is recorded and the next one runs),
    then write results.md and results.parquet. Raises MatrixError before anything runs."""
    from tqdm import tqdm

    from ghost_pipe.io.atomic import write_json_atomic
    from ghost_pipe.io.events import EventLog
    from ghost_pipe.jobs.queue import run_job

    out = Path(out) if out is not None else default_out(matrix)
    say_raw = log or (lambda message: print(message, file=sys.stderr))
    validate_cells(matrix, out)
    out.mkdir(parents=True, exist_ok=True)
    events = EventLog(out, f"bench:{matrix.name}")
    status: dict[str, str] = {}
    errors: dict[str, str] = {}
    seconds: dict[str, float] = {}

    def record() -> None:
        write_json_atomic(out / BENCH_JSON, {
            "matrix": str(matrix.path), "name": matrix.name, "dataset": matrix.dataset, "root": str(matrix.root),
            "sequences": matrix.sequences,
            "cells": [{"cell": c.name, "method": c.method.name, "label": c.method.label, "policy": c.method.policy,
                       "budget": c.budget, "allocation": c.method.allocation, "params": c.method.params,
                       "sequence": c.sequence, "input": str(c.input_path), "status": status.get(c.name, "pending"),
                       "error": errors.get(c.name), "seconds": seconds.get(c.name)} for c in matrix.cells]})

    record()
    events.emit("bench_start", matrix=str(matrix.path), cells=len(matrix.cells))
    bar = tqdm(total=len(matrix.cells), desc="bench", unit="cell", dynamic_ncols=True,
               disable=None if show_progress is None else not show_progress)

    def say(message: str) -> None:
        with tqdm.external_write_mode(file=sys.stderr):
            say_raw(message)

    say(f"bench {matrix.name}: {_count(len(matrix.cells), 'cell')} ({_count(len(matrix.methods), 'method')}, "
        f"{_count(len(matrix.sequences), 'sequence')}) in {out}")
    try:
        for i, cell in enumerate(matrix.cells, 1):
            bar.set_postfix_str(cell.name, refresh=True)
            started: list[str] = []

            def on_event(event: str, fields: dict) -> None:
                if event == "stage_start":
                    started.append(fields.get("stage", "?"))

            def runner_log(message: str) -> None:
                # Stage-by-stage lines would be five per cell; only warnings reach the bench log.
                if message.startswith(("warning", "recovered")):
                    say(f"  {cell.name}: {message}")

            t0 = time.time()
            try:
                run_job(out, cell.spec, show_progress=show_progress, log=runner_log, on_event=on_event)
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001 - overnight mode: record the cell's error and go on
                status[cell.name] = "failed"
                errors[cell.name] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                say(f"[{i}/{len(matrix.cells)}] {cell.name}: FAILED: {errors[cell.name]}")
            else:
                status[cell.name] = "done" if started else "cached"
                what = f"ran {', '.join(started)}" if started else "up to date"
                say(f"[{i}/{len(matrix.cells)}] {cell.name}: {what} ({time.time() - t0:.1f} s)")
            seconds[cell.name] = round(time.time() - t0, 3)
            events.emit("cell_done", cell=cell.name, status=status[cell.name], error=errors.get(cell.name),
                        seconds=seconds[cell.name])
            record()
            bar.update(1)
    finally:
        bar.close()
    rows = collect_results(matrix, out, status)
    md, pq_path = write_results(matrix, out, rows)
    events.emit("bench_done", cells=len(matrix.cells), failed=sum(s == "failed" for s in status.values()))
    return BenchResult(out, rows, md, pq_path, status, errors)
