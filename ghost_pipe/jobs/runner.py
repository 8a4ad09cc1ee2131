"""The stage graph of one job (stages/registry.py: decode -> stream -> track -> refine -> fuse, mesh, evaluate), each
stage skipped when done.

A stage is done when `manifests/<stage>.json` exists, its key matches, and the outputs it lists are there
with the sizes and (files up to HASH_LIMIT) the SHA-256 it lists: a file rewritten at the same size re-runs
its stage and the ones that read it. The key hashes the stage's parameters and the keys of the stages it reads (decode:
the input's fingerprint), so changing a parameter re-runs that stage and the ones that read it, directly or
through others, nothing else. Before a stage runs, its manifest and the outputs of the stages that read it
are removed: a folder never holds an output that looks complete but belongs to other parameters. The stream
stage resumes inside itself from its snapshots; the others are short and re-run whole.

Where a stage runs is the executor's business (`ghost_pipe.jobs.executor`), handed to the runner: on this
machine in a supervised child process (`local`, the default) or as a Ray task (`ray`). The runner itself, with the job's lock, heartbeat, manifests, state and
job-level events, always runs in the process that called `run()` (the worker, the driver of a Ray job).
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from ghost_pipe.datasets.calibration import CalibrationError, PerFrameIntrinsics
from ghost_pipe.datasets.frame import DatasetError
from ghost_pipe.io.atomic import remove, sha256_json, write_json_atomic, write_text_atomic
from ghost_pipe.io.file_hashes import known_sha256, sha256_remembered
from ghost_pipe.io.output_check import changed_output, verified_sha256
from ghost_pipe.io.events import EventLog
from ghost_pipe.jobs.executor import Executor, StageCall
from ghost_pipe.jobs.lock import JobLock
from ghost_pipe.jobs.spec import JobSpec, JobSpecError, check_budget, intrinsics_error
from ghost_pipe.io.run_folder import (CANCEL_FILE, CHECKPOINT_FILE, CHECKPOINT_RECORD, FRAMES_TABLE, JOB_FILE,
                                      MANIFEST_DIR, TEMP_FOLDERS, is_temporary, manifest_file)
from ghost_pipe.jobs.stage_process import StageCrashed, StageRaised
from ghost_pipe.jobs.state import (cancel_requested, checkpoint_request, record_process_failure, request_checkpoint,
                                   write_state)
from ghost_pipe.stages.context import CheckpointStop, StageContext, StageError, StopRequested
from ghost_pipe.stages.registry import REGISTRY, SECTIONS, STAGE_NAMES, STAGES, dependents

FORCED = "forced (--force)"
HASH_LIMIT = 16 << 20   # outputs up to this size get a SHA-256 in the manifest (bigger: size only)


class JobFailed(RuntimeError):
    """A stage failed with an expected error; the message is one line."""


class JobCancelled(RuntimeError):
    pass


class JobCheckpointed(RuntimeError):
    """The job saved its progress and stopped at a checkpoint request (SIGUSR1: a scheduler's warning before
    a preemption or a time limit); its state is `interrupted` and resume continues from the saved frame."""


def input_fingerprint(path: Path) -> dict[str, Any]:
    """Cheap identity of an input: a file's size and mtime, a folder's listing with sizes and mtimes."""
    if path.is_file():
        st = path.stat()
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if path.is_dir():
        entries = []
        for child in sorted(path.rglob("*")):
            if child.is_file() and len(child.relative_to(path).parts) <= 3:
                st = child.stat()
                entries.append([str(child.relative_to(path)), st.st_size, st.st_mtime_ns])
        return {"files": len(entries), "listing_sha256": sha256_json(entries)}
    return {"missing": True}


def _list_outputs(run_dir: Path, names: Iterable[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        path = run_dir / name
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path] if path.is_file() else []
        for f in files:
            size = f.stat().st_size
            entry: dict[str, Any] = {"size": size}
            if size <= HASH_LIMIT:
                entry["sha256"] = verified_sha256(f)
            out[str(f.relative_to(run_dir))] = entry
    return out


# Jobs this process stopped on SIGINT / SIGTERM, in order: the CLI's message names them (`resume NAME`).
INTERRUPTED_JOBS: list[str] = []

DISK_ERRNOS = (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT)


# The errors that space causes: only their message says how much is free (a read-only or forbidden folder's
# free space is neither the cause nor the remedy).
_SPACE_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


def disk_error_message(exc: OSError, run_dir: Path) -> str:
    """`PATH: No space left on device (N MiB free there); what to do`, `PATH: Read-only file system; what to
    do`: what, where (and, when space is the cause, how much is free), and what to do."""
    path = exc.filename or run_dir
    what = exc.strerror or str(exc)
    hint = {errno.ENOSPC: "free space there (or choose another --root), then `ghost-pipe resume`",
            errno.EDQUOT: "raise the quota or free space, then `ghost-pipe resume`",
            errno.EROFS: "the file system is read-only: choose a writable --root",
            }.get(exc.errno, "check the folder's permissions, or choose another --root")
    where = ""
    if exc.errno in _SPACE_ERRNOS:
        try:
            free = shutil.disk_usage(Path(path).parent if not Path(path).is_dir() else path).free / 2**20
            where = f" ({free:.0f} MiB free there)"
        except OSError:
            pass
    return f"{path}: {what}{where}; {hint}"


def remove_leftovers(run_dir: Path) -> list[str]:
    """Temporary files and folders (`.NAME.tmp-PID`) that killed writers left in the run folder and in its
    folders below it (run_folder.TEMP_FOLDERS). Called with the job's lock held, so none of them belongs to a
    live writer."""
    removed = []
    for folder in (run_dir / name for name in TEMP_FOLDERS):
        if not folder.is_dir():
            continue
        for child in folder.iterdir():
            if is_temporary(child.name):
                shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
                removed.append(str(child.relative_to(run_dir)))
    return sorted(removed)


# The stage that loads the model (its identity is the predictor's): the checkpoint's hash is asked for by it.
MODEL_STAGE = next(stage.name for stage in REGISTRY if stage.identity == "model")


def key_params(data: dict, section: str) -> dict:
    """A section's parameters as they enter its stage's key. Options its parameter class lists in
    KEY_WHEN_SET (added after runs existed, e.g. strict) enter only when they differ from their default, so
    the default keeps every older run folder's key (nothing re-runs on upgrade), and setting one re-runs the
    stage under it (a strict stage then refuses what it substituted before)."""
    cls = SECTIONS.get(section)
    optional = getattr(cls, "KEY_WHEN_SET", ())
    defaults = {f: getattr(cls, f) for f in optional}
    return {k: v for k, v in data[section].items() if not (k in optional and v == defaults[k])}


class Runner:
    """Runs one job in its run folder. Holds the job's lock for the whole run."""

    def __init__(self, run_dir: str | Path, spec: JobSpec, *, show_progress: bool | None = None,
                 log: Callable[[str], None] | None = None, force: Iterable[str] = (), until: str | None = None,
                 on_event: Callable[[str, dict], None] | None = None, executor: Executor) -> None:
        self.run_dir = Path(run_dir)
        self.spec = spec
        self.show_progress = show_progress
        self.log = log or (lambda message: None)
        self.force = set(force)
        unknown = self.force - set(STAGE_NAMES)
        if unknown or (until and until not in STAGE_NAMES):
            raise JobSpecError(f"unknown stage {sorted(unknown) or until}; stages: {', '.join(STAGE_NAMES)}")
        self.until = until
        self.on_event = on_event
        # Handed in (the queue gives the local backend's by default): the backends' registry sits above the
        # runner, since the Slurm backend's batch job runs one.
        self.executor = executor
        self.events = EventLog(self.run_dir, spec.name)
        self.progress: dict[str, Any] = {}
        self._rate_origin: dict[tuple[str, str | None], tuple[float, int]] = {}
        self._probe: dict[str, Any] | None = None
        self._last_snapshot: float | None = None      # when the stream last wrote one (the heartbeat shows its age)
        self._saved_frames: int | None = None         # frames the newest snapshot holds
        self._device: str | None = None
        self._lock: JobLock | None = None            # held while run() runs

    def stream_device(self) -> str:
        """The stream stage's device, resolved where it runs (asked of the executor once: a Ray task)."""
        if self._device is None:
            self._device = self.executor.stream_device(self.spec)
        return self._device

    # ---- validation and keys ---------------------------------------------------------------------------
    def validate(self) -> dict[str, Any]:
        """Everything that can be checked before running: the input opens and has frames, the eviction
        budget fits the frame size, the checkpoint exists. JobSpecError otherwise."""
        if self._probe is not None:
            return self._probe
        from ghost_pipe.stages.inputs import probe
        from ghost_pipe.stages.evaluate import GT_KINDS
        try:
            info = probe(self.spec.input_path, self.spec.input_kind, self.spec.params("decode"))
        except DatasetError as exc:
            raise JobSpecError(f"{self.spec.origin}: [input] {exc}") from None
        except ValueError as exc:
            raise JobSpecError(f"{self.spec.origin}: {exc}") from None
        check_budget(self.spec, info["height"], info["width"])
        known = self.spec.known_intrinsics
        if known is not None:
            try:
                if isinstance(known, PerFrameIntrinsics):     # a row for every frame the selection will decode
                    known.check_covers(info["source_indices"])
                    known.check_frame(info["source_width"], info["source_height"], "the input's frames",
                                      info["source_indices"], info["source_turn_deg"])
                else:
                    known.check_frame(info["source_width"], info["source_height"], "the input's frames",
                                      info["source_turn_deg"])
            except CalibrationError as exc:
                raise intrinsics_error(self.spec, exc) from None
        checkpoint = self._checkpoint_path()
        if checkpoint and not Path(checkpoint).is_file():
            from ghost_pipe.model.checkpoint import MISSING_CHECKPOINT_HINT
            raise JobSpecError(f"{self.spec.origin}: [model] checkpoint {checkpoint}: file not found; "
                               f"{MISSING_CHECKPOINT_HINT}")
        if checkpoint and not self._checkpoint_checked():
            from ghost_pipe.model import CheckpointError
            from ghost_pipe.model.checkpoint import check_schema
            try:
                # Keys, shapes and readability before decode: a wrong file fails in seconds, not after it.
                check_schema(checkpoint, self.spec.data["model"]["preset"])
            except CheckpointError as exc:
                raise JobSpecError(f"{self.spec.origin}: [model] {exc}") from None
        if self.spec.data["evaluate"]["run"] == "on" and info["kind"] not in GT_KINDS:
            raise JobSpecError(f"{self.spec.origin}: [evaluate] run = \"on\" but input kind {info['kind']!r} "
                               "has no ground truth")
        self._probe = info
        return info

    def _checkpoint_path(self) -> str:
        """The job's checkpoint as a local file ("" for none): an hf:// name is looked up in the Hugging Face
        cache (never downloaded here; JobSpecError saying how to fetch it)."""
        from ghost_pipe.io.hub import HubError, resolve_checkpoint
        checkpoint = self.spec.data["model"]["checkpoint"]
        try:
            return resolve_checkpoint(checkpoint) if checkpoint else ""
        except HubError as exc:
            raise JobSpecError(f"{self.spec.origin}: [model] checkpoint {exc}") from None

    def _checkpoint_checked(self) -> bool:
        """Whether the stream stage of this run already loaded this very checkpoint file (same size and
        mtime as hashed before): then its schema is known to be right and a re-run need not read it again."""
        import json
        checkpoint = Path(self._checkpoint_path())
        try:
            cached = json.loads((self.run_dir / CHECKPOINT_RECORD).read_text())
            st = checkpoint.stat()
            return (cached.get("path"), cached.get("size"), cached.get("mtime_ns")) == \
                (str(checkpoint), st.st_size, st.st_mtime_ns) and (self.run_dir / manifest_file(MODEL_STAGE)).is_file()
        except (OSError, ValueError):
            return False

    def _checkpoint_sha256(self, record: bool = True) -> str | None:
        """SHA-256 of the weights the stream stage loads: the job's checkpoint, or the preset's shipped weights
        (so a new built-in model re-runs the stream of an old run folder); None for random weights."""
        from ghost_pipe.model.builtin import builtin_weights
        model = self.spec.data["model"]
        checkpoint = self._checkpoint_path() or builtin_weights(model["preset"])
        if not checkpoint:
            return None
        path = Path(checkpoint)
        st = path.stat()
        cache_file = self.run_dir / CHECKPOINT_RECORD
        ident = {"path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
        try:
            import json
            cached = json.loads(cache_file.read_text())
            if {k: cached.get(k) for k in ident} == ident:
                return cached["sha256"]
        except (OSError, ValueError, KeyError):
            pass
        digest = known_sha256(path)  # hashed before on this machine (io/file_hashes.py)
        if digest is None and not record and not (self.run_dir / manifest_file(MODEL_STAGE)).is_file():
            # A plan with no earlier stream to compare with: every stage runs whatever the digest, and hashing
            # a 4.8 GB checkpoint would cost the plan 10 s to a minute.
            return "not hashed yet (no earlier stream in this run folder to compare with)"
        if digest is None:
            digest = sha256_remembered(path)   # seconds for a 5 GB checkpoint, once per file on this machine
        if record:
            cache_file.parent.mkdir(exist_ok=True)
            write_json_atomic(cache_file, {**ident, "sha256": digest})
        return digest

    def stage_identity(self, record: bool = True) -> dict[str, dict[str, Any]]:
        """What identifies a stage's inputs beyond its parameters (registry.Stage.identity), by stage: "input",
        the input file or folder; "model", the predictor (weights by SHA-256, device). Recorded in the
        manifest, so `plan` can say what changed."""
        d = self.spec.data
        model = {"preset": d["model"]["preset"], "predictor": d["model"]["predictor"],
                 "seed": d["model"]["seed"] if not d["model"]["checkpoint"] else None,
                 "checkpoint_sha256": self._checkpoint_sha256(record),
                 # Numerics differ between devices: a resume on another device starts the stream over.
                 "device": self.stream_device()}
        if self.stream_device() == "cpu" and self.spec.params("model").cpu_dtype() != "fp32":
            model["cpu_dtype"] = self.spec.params("model").cpu_dtype()    # absent for fp32: older keys hold
        if d["model"]["predictor"] == "oracle" and self.spec.params("oracle").drifts:
            model["oracle"] = d["oracle"]                                 # absent without drift: older keys hold
        decode = {"path": d["input"]["path"], "kind": d["input"]["kind"],
                  "fingerprint": input_fingerprint(self.spec.input_path)}
        if self.spec.known_intrinsics is not None:     # absent without known intrinsics: older keys hold
            decode["intrinsics"] = self.spec.known_intrinsics.record()
        kinds = {"input": decode, "model": model}
        return {s.name: kinds[s.identity] for s in REGISTRY if s.identity}

    def stage_keys(self, record: bool = True) -> dict[str, str]:
        """Each stage's key: its parameters, the keys of the stages it reads (registry.Stage.reads) and its
        identity, so a change re-runs it and what reads it, nothing else. One stage read enters as its key
        (the keys of the line the stages were before hold: refine's, fuse's, a Poisson mesh's)."""
        d = self.spec.data
        ident = self.stage_identity(record)
        keys: dict[str, str] = {}
        for stage in REGISTRY:
            hashed = {"stage": stage.name, "v": stage.version, "params": key_params(d, stage.key_section)}
            reads = stage.reads_for(d)
            if reads:
                hashed["up"] = keys[reads[0]] if len(reads) == 1 else {name: keys[name] for name in reads}
            if stage.identity:
                hashed[stage.identity] = ident[stage.name]
            keys[stage.name] = sha256_json(hashed)
        return keys

    # ---- manifests ---------------------------------------------------------------------------------------
    def _manifest_path(self, stage: str) -> Path:
        return self.run_dir / manifest_file(stage)

    def read_manifest(self, stage: str) -> dict[str, Any] | None:
        import json
        try:
            return json.loads(self._manifest_path(stage).read_text())
        except (OSError, ValueError):
            return None

    def is_done(self, stage: str, key: str) -> tuple[bool, str]:
        manifest = self.read_manifest(stage)
        if manifest is None:
            return False, "not run yet"
        if manifest.get("key") != key:
            return False, "inputs or parameters changed"
        changed = changed_output(self.run_dir, manifest)
        return (False, changed) if changed else (True, "up to date")

    def plan(self, record: bool = True) -> list[dict[str, Any]]:
        """What `run` will do with each stage, in order: `action` run | skip | after-until, `reason`, and for
        a re-run the `changes` that cause it ([key, old, new], from the manifest's recorded parameters and
        identity against the spec's), or the stage before it that re-runs."""
        from ghost_pipe.jobs.changes import stage_changes
        keys = self.stage_keys(record)
        ident = self.stage_identity(record)
        last = STAGE_NAMES.index(self.until) if self.until else len(STAGE_NAMES) - 1
        out, rerun = [], []            # rerun: the stages that run, in order
        for i, stage in enumerate(STAGE_NAMES):
            if i > last:
                out.append({"stage": stage, "action": "after-until", "reason": f"after --until {self.until}",
                            "changes": []})
                continue
            done, reason = self.is_done(stage, keys[stage])
            manifest = self.read_manifest(stage) or {}
            changes: list = []
            # The first stage that re-runs among those this one reads, directly or through others.
            upstream = next((r for r in rerun if stage in dependents(self.spec.data, r)), None)
            if done and stage in self.force:
                done, reason = False, FORCED
            elif done and upstream:
                # Its key is unchanged, but running the stage it reads removes this one's outputs first.
                done, reason = False, f"the {upstream} stage it reads re-runs"
            elif not done and manifest:
                changes = stage_changes(manifest, self._stage_params(stage), ident.get(stage, {}),
                                        STAGES[stage].version)
                if changes:
                    reason = "changed: " + "; ".join(f"{k} {old!r} -> {new!r}" for k, old, new in changes)
                elif upstream and manifest.get("key") != keys[stage]:
                    reason = f"the {upstream} stage it reads re-runs"
            if not done:
                rerun.append(stage)
            out.append({"stage": stage, "action": "skip" if done else "run", "reason": reason, "changes": changes})
        return out

    # ---- running -----------------------------------------------------------------------------------------
    def _emit(self, event: str, **fields: Any) -> None:
        self.events.emit(event, **fields)
        if event == "chunk_done":
            write_state(self.run_dir, frames_done=fields["frames_done"], frames_total=fields["frames_total"])
        elif event == "snapshot":
            self._saved_frames = fields.get("frames_done")
            self._last_snapshot = time.time()
            self.progress["last_snapshot"] = self._last_snapshot
        if self.on_event is not None:
            self.on_event(event, fields)

    def _on_progress(self, stage: str, done: int, total: int, **live: Any) -> None:
        now = time.time()
        # A stage that reports its work in steps (evaluate's passes, with a `phase`) starts each step's rate anew.
        origin = self._rate_origin.setdefault((stage, live.get("phase")), (now, done))
        elapsed = now - origin[0]
        rate = (done - origin[1]) / elapsed if elapsed > 0.5 and done > origin[1] else None
        eta = (total - done) / rate if rate and total else None
        new_step = (self.progress.get("stage"), self.progress.get("phase")) != (stage, live.get("phase"))
        self.progress = {"stage": stage, "frames_done": done, "frames_total": total,
                         "rate_fps": round(rate, 3) if rate else None, "eta_s": round(eta, 1) if eta else None,
                         **live, "last_snapshot": self._last_snapshot}
        if new_step:
            self._beat_now()

    def _beat_now(self) -> None:
        """`status` sees a new stage or step now, not at the next heartbeat (a step can be shorter than one)."""
        if self._lock is not None:
            self._lock.beat()

    def _context(self) -> StageContext:
        return StageContext(self.run_dir, emit=self._emit, stop_requested=lambda: cancel_requested(self.run_dir),
                            checkpoint_requested=lambda: checkpoint_request(self.run_dir),
                            show_progress=self.show_progress, on_progress=self._on_progress,
                            warn=lambda message: self.log(f"warning: {message}"))

    def _run_stage(self, stage: str, ctx: StageContext, key: str) -> dict[str, Any]:
        call = StageCall(str(self.run_dir), self.spec, stage, key, self._checkpoint_sha256())
        return self.executor.run_stage(call, ctx)

    def run(self) -> dict[str, Any]:
        """Run every stage that is not done. Raises JobSpecError, JobLockedError, JobFailed, JobCancelled."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # The heartbeat's live numbers: this process's, or those a stage running elsewhere reports.
        lock = JobLock(self.run_dir, info=lambda: {**self.progress, **self.executor.live_progress(self.run_dir)})
        lock.acquire()
        self._lock = lock
        previous = self._catch_checkpoint_signal()
        try:
            return self._run_locked(lock)
        except OSError as exc:
            # Outside a stage (the job's own files: its state, events, manifests): one line naming the run
            # folder, not the working directory (a write() error carries no file name).
            if exc.errno not in DISK_ERRNOS:
                raise
            remove_leftovers(self.run_dir)
            raise JobFailed(f"job {self.spec.name}: {disk_error_message(exc, self.run_dir)}") from None
        finally:
            if previous is not None:
                signal.signal(signal.SIGUSR1, previous)
            self._lock = None
            lock.release()

    def _catch_checkpoint_signal(self):
        """SIGUSR1 -> a checkpoint request for this run (main thread only); returns the previous handler."""
        if threading.current_thread() is not threading.main_thread():
            return None

        def on_signal(signum, frame) -> None:
            request_checkpoint(self.run_dir, signal.Signals(signum).name)
        return signal.signal(signal.SIGUSR1, on_signal)

    def _run_locked(self, lock: JobLock) -> dict[str, Any]:
        if lock.previous:
            self._emit("lock_recovered", previous_pid=lock.previous.get("pid"), previous_host=lock.previous.get("host"))
            self.log(f"recovered the lock of a dead run (pid {lock.previous.get('pid')} on {lock.previous.get('host')})")
        (self.run_dir / CANCEL_FILE).unlink(missing_ok=True)
        (self.run_dir / CHECKPOINT_FILE).unlink(missing_ok=True)    # an earlier session's request is done
        removed = remove_leftovers(self.run_dir)
        if removed:
            self._emit("leftovers_removed", paths=removed)
        write_text_atomic(self.run_dir / JOB_FILE, self.spec.to_toml())
        start = time.time()
        summaries: dict[str, Any] = {}
        stage = "validate"
        write_state(self.run_dir, state="running", stage=stage, started=start, error=None, pid=os.getpid(),
                    backend=self.executor.name, retry=None)
        try:
            self.validate()
            self.executor.check(self.spec)
            keys = self.stage_keys()
            identity = self.stage_identity()
            steps = [step for step in self.plan() if step["action"] != "after-until"]
            # The plan, with the parameters that make each stage re-run, is the run's first record.
            self._emit("job_start", input=str(self.spec.input_path), keys={k: v[:12] for k, v in keys.items()},
                       plan=[{k: step[k] for k in ("stage", "action", "reason")} for step in steps])
            ctx = self._context()
            for step in steps:
                stage, reason = step["stage"], step["reason"]
                if step["action"] == "skip":
                    self._emit("stage_skip", stage=stage, reason=reason)
                    self.log(f"{stage}: up to date, skipped")
                    summaries[stage] = (self.read_manifest(stage) or {}).get("summary")
                    continue
                request = checkpoint_request(self.run_dir)
                if request:
                    self._emit("checkpoint_request", stage=stage, **request)
                    raise CheckpointStop()
                self._invalidate_from(stage, include_self=reason == FORCED)
                self._saved_frames = None
                write_state(self.run_dir, stage=stage)
                # The heartbeat names the stage from its start (not the last one's figures until it reports).
                self.progress = {"stage": stage, "last_snapshot": self._last_snapshot}
                self._beat_now()
                self._emit("stage_start", stage=stage, reason=reason)
                self.log(f"{stage}: running ({reason})")
                shortfall = self._space_shortfall(stage)
                if shortfall:
                    raise StageError(shortfall)
                t0 = time.time()
                summary = self._run_stage(stage, ctx, keys[stage])
                seconds = time.time() - t0
                manifest = {"stage": stage, "key": keys[stage], "version": STAGES[stage].version,
                            "params": self._stage_params(stage), "identity": identity.get(stage, {}),
                            "summary": summary, "seconds": round(seconds, 3), "finished": time.time(),
                            "outputs": _list_outputs(self.run_dir, STAGES[stage].checked_outputs)}
                (self.run_dir / MANIFEST_DIR).mkdir(exist_ok=True)
                write_json_atomic(self._manifest_path(stage), manifest)
                summaries[stage] = summary
                self._emit("stage_done", stage=stage, seconds=round(seconds, 3), summary=summary)
        except StopRequested:
            (self.run_dir / CANCEL_FILE).unlink(missing_ok=True)
            write_state(self.run_dir, state="cancelled", stage=stage, error="cancelled by request")
            self._emit("job_cancelled", stage=stage)
            raise JobCancelled(f"job {self.spec.name} cancelled during {stage}; `ghost-pipe resume "
                               f"{self.spec.name}` continues it") from None
        except CheckpointStop:
            request = checkpoint_request(self.run_dir) or {}
            (self.run_dir / CHECKPOINT_FILE).unlink(missing_ok=True)
            saved = self._saved_frames           # set by this stage's snapshots only (reset at its start)
            write_state(self.run_dir, state="interrupted", stage=stage, **({"frames_done": saved} if saved else {}),
                        error=f"checkpointed at a request ({request.get('signal') or 'SIGUSR1'}) during {stage}; "
                              "resume continues")
            self._emit("job_checkpointed", stage=stage, frames_done=saved, signal=request.get("signal"))
            raise JobCheckpointed(f"job {self.spec.name} checkpointed during {stage}"
                                  + (f" after frame {saved}" if saved is not None else "")
                                  + f"; `ghost-pipe resume {self.spec.name}` continues it") from None
        except KeyboardInterrupt:
            write_state(self.run_dir, state="interrupted", stage=stage, error="interrupted (SIGINT/SIGTERM)")
            self._emit("job_interrupted", stage=stage)
            INTERRUPTED_JOBS.append(self.spec.name)
            raise
        except JobSpecError as exc:
            write_state(self.run_dir, state="failed", stage=stage, error=str(exc))
            self._emit("job_failed", stage=stage, error=str(exc))
            raise
        except OSError as exc:
            if exc.errno not in DISK_ERRNOS:
                raise
            # A full, read-only or forbidden disk: one line naming the path, the state recorded where it can
            # be, and this run's temporary files removed (the lock is held: they are all ours).
            error = disk_error_message(exc, self.run_dir)
            remove_leftovers(self.run_dir)
            try:
                write_state(self.run_dir, state="failed", stage=stage, error=error)
                self._emit("job_failed", stage=stage, error=error)
            except OSError:
                pass              # the run folder itself cannot be written: the message says so
            raise JobFailed(f"job {self.spec.name} failed in {stage}: {error}") from None
        except StageCrashed as exc:
            # The stage's process died or was stopped at a limit; this process is fine and says so. Its
            # temporary files are removed (the lock is held and the process is gone: they are all ours).
            remove_leftovers(self.run_dir)
            state = record_process_failure(self.run_dir, stage, exc.kind, str(exc))
            self._emit("job_failed", stage=stage, error=str(exc), kind=exc.kind, retry=state["retry"])
            raise JobFailed(f"job {self.spec.name} failed in {stage}: {state['error']}") from None
        except StageRaised as exc:
            write_state(self.run_dir, state="failed", stage=stage, error=str(exc))
            self._emit("job_failed", stage=stage, error=str(exc), traceback=exc.child_traceback)
            self.log(exc.child_traceback.rstrip())
            raise JobFailed(f"job {self.spec.name} failed in {stage}: {exc} (a bug: the traceback above is also "
                            "in events.jsonl)") from None
        except (StageError, DatasetError) as exc:
            message = f"job {self.spec.name} failed in {stage}: {exc}"
            write_state(self.run_dir, state="failed", stage=stage, error=str(exc))
            self._emit("job_failed", stage=stage, error=str(exc))
            raise JobFailed(message) from None
        except Exception as exc:
            error = f"{type(exc).__name__}: {exc}"
            write_state(self.run_dir, state="failed", stage=stage, error=error)
            self._emit("job_failed", stage=stage, error=error, traceback=traceback.format_exc())
            raise
        seconds = time.time() - start
        final = "done" if not self.until or self.until == STAGE_NAMES[-1] else "stopped"
        write_state(self.run_dir, state=final, stage=None if final == "done" else self.until, error=None,
                    finished=time.time(), seconds=round(seconds, 3), failures=[], retry=None)
        self._emit("job_done" if final == "done" else "job_stopped", seconds=round(seconds, 3), until=self.until)
        return summaries

    def _space_shortfall(self, stage: str) -> str | None:
        """The checks before `stage`: the full cache against the memory it will live in (stream), the
        predicted outputs against the free disk (jobs/disk_space.py). None, or why it cannot fit."""
        from ghost_pipe.jobs.disk_space import space_shortfall
        checks = STAGES[stage].preflight
        if not checks:
            return None
        info = self.validate()
        frames = info["frames_estimate"]
        try:                                   # the frames decoded, once there are
            import pyarrow.parquet as pq
            frames = pq.read_metadata(self.run_dir / FRAMES_TABLE).num_rows
        except OSError:
            pass
        if "memory" in checks:
            memory = self._memory_shortfall(info["height"], info["width"], frames)
            if memory:
                return memory
        if "disk" not in checks or not self.spec.params("limits").check_disk:
            return None
        return space_shortfall(stage, self.spec, self.run_dir, info["height"], info["width"], frames)

    def _memory_shortfall(self, height: int, width: int, frames: int) -> str | None:
        """The full cache's predicted size against the memory it lives in: the GPU's (as the executor knows
        it), or on a CPU the stage process's memory limit ([limits] memory_gb, by default 90 % of RAM)."""
        from ghost_pipe.jobs.disk_space import full_cache_shortfall
        if self.spec.data["stream"]["policy"] != "full":
            return None
        device = self.stream_device()
        if device.startswith("cuda"):
            memory = self.executor.device_memory(self.spec)
            if memory is None:
                return None                   # not known here (a Ray driver without the GPU)
            what, total = memory
            return full_cache_shortfall(self.spec, height, width, frames, total, what,
                                        element_size=2)   # K, V under bf16/fp16 autocast
        limit = self.spec.params("limits").memory_limit_gb()
        return full_cache_shortfall(self.spec, height, width, frames, int(limit * 2**30) if limit else None,
                                    "memory a stage may use ([limits] memory_gb)")

    def _stage_params(self, stage: str) -> dict[str, Any]:
        """The job-file sections that are `stage`'s parameters, as the manifest records them."""
        return {section: self.spec.data[section] for section in STAGES[stage].sections}

    def _invalidate_from(self, stage: str, include_self: bool = False) -> None:
        """Remove the manifests of `stage` and of the stages that read it (registry.dependents), and the
        outputs of those stages (and of `stage` itself, except an unforced stage that resumes from what it
        left: the stream). A stage that does not read `stage` keeps its outputs: they stay valid."""
        for later in dependents(self.spec.data, stage):
            self._manifest_path(later).unlink(missing_ok=True)
            if later != stage or not STAGES[stage].resumes or include_self:
                for name in STAGES[later].outputs:
                    remove(self.run_dir / name)
