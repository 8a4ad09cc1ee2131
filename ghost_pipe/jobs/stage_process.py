"""A stage in a supervised child process: a native crash, an out-of-memory kill or a hang of the stage becomes
a recorded failure of the job, and the process that runs the job (a worker with more jobs queued) goes on.

The child is forked from a fork server that has imported the stages and nothing else (fast: no torch import
per stage; safe: no OpenMP pool is forked). It runs the stage function with a StageContext whose calls come
back over a pipe: events are written by the parent, in order, each acknowledged before the stage goes on
(so `GHOST_PIPE_FAULT=<event>:<n>` still kills the job's process right after that event), progress and
warnings are passed on as they come. The parent watches the child:

- exit by a signal or a non-zero status without a reply: `StageCrashed` (SIGSEGV, SIGKILL from the OOM killer...)
- past the stage's time limit, or no event, progress or stop check for `stall_minutes`: SIGTERM, then SIGKILL after a grace
  period: `StageCrashed` naming the limit
- resident memory over the limit: SIGKILL at once (a stage that swaps helps no one): `StageCrashed`
- Ctrl-C / SIGTERM of the parent: passed on as SIGINT, the child stops as a stage stops at Ctrl-C
  (temporary files removed), and KeyboardInterrupt is raised here when it has.
- SIGUSR1 to the child (a scheduler signals every process of a job): a checkpoint request (run_folder's
  CHECKPOINT_FILE); the stage saves what it has and ends with CheckpointStop, raised here too.

The child dies with its parent (PR_SET_PDEATHSIG on Linux, and a check of the pipe): a SIGKILLed runner never
leaves a stage running that would write into the run folder beside the next run.

Test hook: `GHOST_PIPE_STAGE_FAULT=<job>/<stage>:<segv|hang|exit>` makes that stage's process crash natively
(SIGSEGV), hang ignoring SIGTERM, or exit with status 3 as soon as it starts; `...:usr1@N` sends it a real
SIGUSR1 once it reports N frames done (a checkpoint request at an exact frame).
"""

from __future__ import annotations

import errno
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ghost_pipe.io.resident_memory import resident_bytes
from ghost_pipe.jobs import fork_server
from ghost_pipe.jobs.spec import JobSpecError
from ghost_pipe.stages.context import CheckpointStop, StageContext, StageError, StopRequested

POLL_S = 0.2
PROGRESS_EVERY_S = 0.5
BEAT_EVERY_S = 5.0


class StageCrashed(RuntimeError):
    """The stage's process ended without a result (a signal, an exit status, a limit): one line, with the
    stage and the last event; `kind` says how, for the retry rule ("signal:SIGSEGV", "time_limit", ...)."""

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


class StageRaised(RuntimeError):
    """An unexpected exception inside the stage's process; the child's traceback is kept for events.jsonl."""

    def __init__(self, message: str, child_traceback: str) -> None:
        super().__init__(message)
        self.child_traceback = child_traceback


@dataclass(frozen=True)
class StageLimits:
    """One stage process's limits as the parent enforces them (the job file's [limits], LimitsParams, resolved
    for one stage by the local backend): wall minutes (0: none), minutes without progress or events before
    the stage counts as hung (0: never), resident memory in GiB (0: none), SIGTERM -> SIGKILL grace."""

    minutes: float = 0.0
    stall_minutes: float = 0.0
    memory_gb: float = 0.0
    grace_s: float = 20.0


def signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


# ---- the child -----------------------------------------------------------------------------------------------

def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)     # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _injected_fault(job: str, stage: str) -> None:
    spec = os.environ.get("GHOST_PIPE_STAGE_FAULT", "")
    target, _, action = spec.rpartition(":")
    if target != f"{job}/{stage}":
        return
    if action == "segv":
        import ctypes
        ctypes.string_at(0)                   # a real native crash: SIGSEGV in C code
    elif action == "hang":
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        while True:                           # as a native call that ignores signals
            time.sleep(3600)
    elif action == "exit":
        os._exit(3)


def _signal_frame(job: str, stage: str) -> int | None:
    """N of `GHOST_PIPE_STAGE_FAULT=<job>/<stage>:usr1@N` (see the module's test hook), else None."""
    target, _, action = os.environ.get("GHOST_PIPE_STAGE_FAULT", "").rpartition(":")
    if target == f"{job}/{stage}" and action.startswith("usr1@"):
        return int(action[5:])
    return None


class _InterruptOnce:
    """SIGINT / SIGTERM handler: KeyboardInterrupt the first time (the stage stops at a consistent point and
    removes its temporary files), ignored after that, so a second signal cannot cut that clean-up short."""

    def __init__(self) -> None:
        self.fired = False

    def __call__(self, signum, frame) -> None:
        if not self.fired:
            self.fired = True
            raise KeyboardInterrupt()


def _child_main(call, conn, env: dict[str, str], cwd: str, show_progress: bool | None) -> None:
    _die_with_parent()
    os.environ.clear()
    os.environ.update(env)              # the parent's environment now, not the fork server's at its start
    os.chdir(cwd)
    from ghost_pipe.jobs.state import cancel_requested, checkpoint_request, request_checkpoint
    handler = _InterruptOnce()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    # SIGUSR1 (a scheduler's warning to every process of the job): checkpoint at the next frame, then stop.
    signal.signal(signal.SIGUSR1, lambda signum, frame: request_checkpoint(call.run_dir, "SIGUSR1"))
    # tqdm's default lock is a multiprocessing semaphore; one made here would be reported as leaked when the
    # process ends by os._exit. Bars of one stage process need only a thread lock.
    import threading
    from tqdm import tqdm
    tqdm.set_lock(threading.RLock())
    from ghost_pipe.jobs.executor import execute_stage

    def send(message) -> None:
        try:
            conn.send(message)
        except (BrokenPipeError, EOFError, OSError):
            os._exit(1)                        # the parent is gone: stop at once, write nothing more

    def emit(event: str, **fields: Any) -> None:
        send(("event", event, fields))
        try:
            reply = conn.recv()                # written (or the parent failed writing it) before going on
        except (EOFError, OSError):
            os._exit(1)
        if reply != "ack" and not handler.fired:
            handler.fired = True               # a signal that follows must not cut the clean-up short
            raise KeyboardInterrupt()          # the parent is stopping this stage

    last_progress = [0.0]
    last_step: list[tuple[str, Any] | None] = [None]
    usr1_at = _signal_frame(call.job, call.stage)

    def on_progress(stage: str, done: int, total: int, **live: Any) -> None:
        if done == usr1_at:
            os.kill(os.getpid(), signal.SIGUSR1)
        now = time.monotonic()
        step = (stage, live.get("phase"))
        # Throttled, except the first report of a step and the last: a step shorter than the throttle shows.
        if now - last_progress[0] >= PROGRESS_EVERY_S or done == total or step != last_step[0]:
            last_progress[0], last_step[0] = now, step
            send(("progress", stage, done, total, live))

    last_beat = [0.0]

    def stop_requested() -> bool:
        # Every stop check (per frame, in every stage's loops) is also a sign of life for the stall limit.
        now = time.monotonic()
        if now - last_beat[0] >= BEAT_EVERY_S:
            last_beat[0] = now
            send(("beat",))
        return cancel_requested(run_dir)

    run_dir = Path(call.run_dir)
    ctx = StageContext(run_dir, emit=emit, stop_requested=stop_requested,
                       checkpoint_requested=lambda: checkpoint_request(run_dir),
                       show_progress=show_progress, on_progress=on_progress,
                       warn=lambda message: send(("warn", message)))
    _injected_fault(call.job, call.stage)
    try:
        summary = execute_stage(call, ctx)
    except StopRequested:
        send(("stop",))
    except CheckpointStop:
        send(("checkpointed",))
    except KeyboardInterrupt:
        send(("interrupted",))
    except (StageError, JobSpecError) as exc:
        send(("error", "stage" if isinstance(exc, StageError) else "spec", str(exc)))
    except OSError as exc:
        send(("oserror", _errno_of(exc), exc.strerror or ("No space left on device" if _short_write(exc) else None),
              exc.filename, str(exc)))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which records it
        from ghost_pipe.datasets.frame import DatasetError
        if isinstance(exc, DatasetError):
            send(("error", "stage", str(exc)))
        else:
            send(("raised", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    else:
        import resource
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * (1 if sys.platform == "darwin" else 1024)
        send(("done", summary, peak))
    conn.close()


def _short_write(exc: OSError) -> bool:
    """numpy's np.save on a full disk raises OSError("N requested and M written") with no errno (its tofile
    checks fwrite's count, not errno): a short write, which on a local disk is a full one."""
    return exc.errno is None and " requested and " in str(exc) and str(exc).endswith(" written")


def _errno_of(exc: OSError) -> int | None:
    return errno.ENOSPC if _short_write(exc) else exc.errno


# ---- the parent ----------------------------------------------------------------------------------------------

def _start_ignoring_usr1(proc) -> None:
    """Start `proc` with SIGUSR1 ignored meanwhile, so that a fork server (and its resource tracker) started now
    inherits the ignore through exec: a scheduler signals every process of a job, and a fork server killed by
    SIGUSR1 would take the stage with it (PR_SET_PDEATHSIG) before the stage could checkpoint."""
    import threading
    if threading.current_thread() is not threading.main_thread():
        proc.start()
        return
    previous = signal.signal(signal.SIGUSR1, signal.SIG_IGN)
    try:
        proc.start()
    finally:
        signal.signal(signal.SIGUSR1, previous)


def run_stage_process(call, ctx: StageContext, limits: StageLimits) -> dict[str, Any]:
    """Run `call` in a child process and return its summary; the stage's own errors are raised here as they
    would be in-process (StageError, StopRequested, KeyboardInterrupt, JobSpecError, OSError), a death of
    the process or a limit as StageCrashed."""
    mp = fork_server.context()
    parent_conn, child_conn = mp.Pipe()
    proc = mp.Process(target=_child_main, name=f"ghost-pipe {call.job} {call.stage}",
                      args=(call, child_conn, dict(os.environ), os.getcwd(), ctx.show_progress))
    _start_ignoring_usr1(proc)
    child_conn.close()
    supervisor = _Supervisor(call, ctx, limits, proc, parent_conn)
    try:
        ctx.emit("stage_process", stage=call.stage, pid=proc.pid)
        return supervisor.run()
    finally:
        parent_conn.close()
        if proc.is_alive():
            proc.kill()
        proc.join(5)


class _Supervisor:
    def __init__(self, call, ctx: StageContext, limits: StageLimits, proc, conn) -> None:
        self.call, self.ctx, self.limits, self.proc, self.conn = call, ctx, limits, proc, conn
        self.start = self.last_sign = time.monotonic()
        self.last_event = "none"
        self.stopping: tuple[str, str] | None = None      # (kind, message) once a limit fired
        self.term_sent_at: float | None = None

    def _crashed(self, what: str, kind: str) -> StageCrashed:
        return StageCrashed(f"the {self.call.stage} stage's process {what} (last event: {self.last_event}); "
                            f"its outputs so far are kept, `ghost-pipe resume {self.call.job}` runs it again", kind)

    def _stop(self, kind: str, message: str) -> None:
        """Stop the child for a limit: SIGTERM now, SIGKILL after the grace period (see `_watch`)."""
        if self.stopping is None:
            self.stopping = (kind, message)
            self.term_sent_at = time.monotonic()
            self.ctx.emit("stage_limit", stage=self.call.stage, limit=kind, detail=message, pid=self.proc.pid)
            self._signal(signal.SIGTERM)

    def _signal(self, number: int) -> None:
        try:
            os.kill(self.proc.pid, number)
        except (ProcessLookupError, TypeError):
            pass

    def _watch(self) -> None:
        now = time.monotonic()
        lim = self.limits
        if self.stopping is not None:
            if now - (self.term_sent_at or now) >= lim.grace_s:
                self._signal(signal.SIGKILL)
            return
        if lim.minutes and now - self.start > lim.minutes * 60:
            self._stop("time_limit", f"ran past its time limit of {lim.minutes:g} min")
        elif lim.stall_minutes and now - self.last_sign > lim.stall_minutes * 60:
            self._stop("stalled", f"made no progress for {lim.stall_minutes:g} min (hung?)")
        elif lim.memory_gb:
            rss = resident_bytes(self.proc.pid)
            if rss is not None and rss > lim.memory_gb * 2**30:
                # Over memory, waiting helps no one: stop it before the machine starts to swap.
                self.stopping = ("memory_limit", f"used {rss / 2**30:.1f} GiB, over its memory limit of "
                                                 f"{lim.memory_gb:g} GiB")
                self.ctx.emit("stage_limit", stage=self.call.stage, limit="memory_limit",
                              detail=self.stopping[1], pid=self.proc.pid)
                self.term_sent_at = now - lim.grace_s
                self._signal(signal.SIGKILL)

    def _handle(self, message) -> dict[str, Any] | None:
        kind = message[0]
        if kind == "event":
            self.last_sign = time.monotonic()
            _, event, fields = message
            self.last_event = event
            try:
                self.ctx.emit(event, **fields)
            except BaseException:
                self._reply("stop")
                raise
            self._reply("stop" if self.stopping else "ack")
            return None
        if kind == "progress":
            self.last_sign = time.monotonic()
            _, stage, done, total, live = message
            self.ctx.on_progress(stage, done, total, **live)
            return None
        if kind == "warn":
            self.ctx.warn(message[1])
            return None
        if kind == "beat":
            self.last_sign = time.monotonic()
            return None
        if kind == "done":
            peak = message[2] if len(message) > 2 else None
            self.ctx.emit("stage_process_done", stage=self.call.stage, pid=self.proc.pid,
                          peak_rss_mib=round(peak / 2**20, 1) if peak else None,
                          seconds=round(time.monotonic() - self.start, 3))
            return {"summary": message[1]}
        if kind == "stop":
            raise StopRequested()
        if kind == "checkpointed":
            raise CheckpointStop()
        if kind == "interrupted":
            if self.stopping is not None:
                raise self._crashed(self.stopping[1], self.stopping[0])
            raise KeyboardInterrupt()
        if kind == "error":
            raise StageError(message[2]) if message[1] == "stage" else JobSpecError(message[2])
        if kind == "oserror":
            _, number, strerror, filename, text = message
            raise OSError(number, strerror, filename) if number else OSError(text)
        if kind == "raised":
            raise StageRaised(message[1], message[2])
        raise RuntimeError(f"unknown message from the stage process: {message!r}")

    def _reply(self, text: str) -> None:
        try:
            self.conn.send(text)
        except (BrokenPipeError, OSError):
            pass

    def _died(self) -> StageCrashed:
        self.proc.join(5)
        code = self.proc.exitcode
        if self.stopping is not None:
            how = "SIGKILL" if code == -signal.SIGKILL else "SIGTERM"
            return self._crashed(f"{self.stopping[1]}; stopped with {how}", self.stopping[0])
        if code is not None and code < 0:
            name = signal_name(-code)
            hint = {"SIGSEGV": " (a native crash)", "SIGBUS": " (a native crash, or a full disk under a memory map)",
                    "SIGKILL": " (killed from outside: the out-of-memory killer?)",
                    "SIGABRT": " (a native abort)"}.get(name, "")
            return self._crashed(f"was killed by {name}{hint}", f"signal:{name}")
        return self._crashed(f"exited with status {code} without a result", f"exit:{code}")

    def run(self) -> dict[str, Any]:
        interrupted = False
        while True:
            try:
                if self.conn.poll(POLL_S):
                    try:
                        message = self.conn.recv()
                    except (EOFError, OSError):
                        raise self._died() from None
                    result = self._handle(message)
                    if result is not None:
                        return result["summary"]
                elif not self.proc.is_alive():
                    if self.conn.poll(0):      # its last words arrived just before it ended
                        continue
                    raise self._died()
                self._watch()
            except KeyboardInterrupt:
                if interrupted or not self.proc.is_alive():
                    raise
                # Ctrl-C or SIGTERM here: the child stops as a stage stops at Ctrl-C; wait for it (bounded).
                interrupted = True
                self._signal(signal.SIGINT)
                if not self._wait_for_child(self.limits.grace_s):
                    self._signal(signal.SIGKILL)
                raise

    def _wait_for_child(self, seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                if self.conn.poll(POLL_S):
                    message = self.conn.recv()
                    if message[0] == "event":
                        self._handle(message)
                    elif message[0] in ("interrupted", "stop", "checkpointed", "done", "error", "oserror", "raised"):
                        return True
                elif not self.proc.is_alive():
                    return True
            except (EOFError, OSError):
                return True
            except BaseException:  # noqa: BLE001 - a second Ctrl-C: stop waiting
                return False
        return False


__all__ = ["StageLimits", "StageCrashed", "StageRaised", "run_stage_process", "signal_name"]
