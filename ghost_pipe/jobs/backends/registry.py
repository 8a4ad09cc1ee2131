"""The backend registry: backend name -> what the CLI, the queue and the worker need of that backend. The only
list of backend names: `--backend`'s choices, `make_executor` and the job-level hooks that the queue looks up
by the name a job's state.json records all read it, so adding a backend is one record here and its module.

A record has two halves. The executor (`make`): where a job's stages run, handed to the runner. The job-level
hooks, for a backend with a scheduler of its own that runs whole jobs (Slurm): they replace what the queue
would do itself (a job's status, its cancellation, a worker's sweep, a resume); None where the queue's own
behaviour is the backend's.

It sits above the backends and below the queue and the CLI. Importing it imports no backend: the CLI reads
the names when it starts, and a backend's module imports the stages (and torch with them), so each record's
functions import their backend when they are first called.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ghost_pipe.jobs.executor import Executor

DEFAULT_BACKEND = "local"
StatusRow = dict[str, Any]


@dataclass(frozen=True)
class Backend:
    name: str
    make: Callable[..., Executor]      # (address=None, **options) -> the executor; BackendError when it cannot
    options: tuple[str, ...] = ()      # keyword options of `make` beyond address (the worker's flags set them)
    parallel: bool = False             # a worker may run several of its jobs at once (`--parallel`)
    runs_here: bool = False            # its stages run on this machine: `resume` continues its jobs here
    sections: tuple[str, ...] = ()     # job-file sections only this backend reads (their CLI shortcut flags)
    scheduler: str | None = None       # the scheduler that runs its whole jobs, as messages name it
    # Job-level hooks (None: the queue's own behaviour).
    reconcile: Callable[[StatusRow, dict], StatusRow] | None = None       # a status row with the scheduler's view
    cancel: Callable[[Path], str] | None = None                           # cancel a job; the line said
    submitted: Callable[[Path], str] | None = None                        # the line `submit` prints
    resubmit: Callable[[Path, Executor, StatusRow], str] | None = None    # resume: hand it over again; its id
    # A worker's sweep: hand the scheduler every job of the rows that none of its jobs holds; how many.
    submit_waiting: Callable[[list[StatusRow], Executor, Callable[[str], None]], int] | None = None


def _backend_error(message: str) -> Exception:
    from ghost_pipe.jobs.executor import BackendError
    return BackendError(message)


# The local and Slurm executors take no options; as before the registry, those given are not refused.
def _make_local(address: str | None = None, **options: Any) -> Executor:
    if address:
        raise _backend_error("--address is for --backend ray; the local backend runs in this process")
    from ghost_pipe.jobs.backends.local import LocalExecutor
    return LocalExecutor()


def _make_ray(address: str | None = None, **options: Any) -> Executor:
    from ghost_pipe.jobs.backends.ray_backend import RayExecutor
    return RayExecutor(address=address, **options)


def _slurm():
    """The Slurm backend's module, imported when a hook is first called (see the module's docstring)."""
    from ghost_pipe.jobs.backends import slurm_backend
    return slurm_backend


def _make_slurm(address: str | None = None, **options: Any) -> Executor:
    if address:
        raise _backend_error("--address is for --backend ray; Slurm is found through its own configuration")
    return _slurm().SlurmExecutor()


REGISTRY: tuple[Backend, ...] = (
    Backend("local", _make_local, runs_here=True),
    Backend("ray", _make_ray, options=("max_retries",), parallel=True),
    Backend("slurm", _make_slurm, sections=("slurm",), scheduler="Slurm",
            reconcile=lambda row, state: _slurm().reconcile(row, state),
            cancel=lambda run_dir: _slurm().cancel_slurm(run_dir),
            submitted=lambda run_dir: _slurm().submitted_line(run_dir),
            resubmit=lambda run_dir, executor, row: _slurm().resubmit(run_dir, executor, row),
            submit_waiting=lambda rows, executor, log: _slurm().submit_waiting(rows, executor, log)),
)
BACKENDS: dict[str, Backend] = {backend.name: backend for backend in REGISTRY}
BACKEND_NAMES: tuple[str, ...] = tuple(BACKENDS)
# `resume --backend`: a backend whose jobs continue here, or one that takes a job back to its scheduler.
RESUME_BACKENDS: tuple[str, ...] = tuple(b.name for b in REGISTRY if b.runs_here or b.resubmit is not None)


def get_backend(name: str) -> Backend:
    try:
        return BACKENDS[name]
    except KeyError:
        raise _backend_error(f"unknown backend {name!r}; known: {', '.join(BACKEND_NAMES)}") from None


def job_backend(state: dict[str, Any]) -> Backend | None:
    """The backend a job was queued or run for, from its state.json (`local` when absent); None for a name
    no record has (a run folder from another version): the queue then treats it as its own."""
    return BACKENDS.get(state.get("backend") or DEFAULT_BACKEND)


def make_executor(backend: str = DEFAULT_BACKEND, *, address: str | None = None, **options: Any) -> Executor:
    """An executor by name. `address` (ray only): a cluster address, "auto", or None (RAY_ADDRESS, a running
    local cluster, else a new local instance)."""
    return get_backend(backend).make(address=address, **options)


__all__ = ["BACKENDS", "BACKEND_NAMES", "Backend", "DEFAULT_BACKEND", "REGISTRY", "RESUME_BACKENDS",
           "get_backend", "job_backend", "make_executor"]
