"""The local backend: every stage runs in the worker's own process, one job at a time (the default)."""

from __future__ import annotations

from typing import Any

from ghost_pipe.jobs.executor import Executor, StageCall, execute_stage
from ghost_pipe.stages.context import StageContext


class LocalExecutor(Executor):
    name = "local"

    def run_stage(self, call: StageCall, ctx: StageContext) -> dict[str, Any]:
        return execute_stage(call, ctx)
