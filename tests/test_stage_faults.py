"""Faults of a stage's process, made for real: a native crash (SIGSEGV inside the stage), a hang that ignores
SIGTERM past the stage's time limit, a stage over its memory limit, the runner SIGKILLed while a stage runs,
and a worker whose first queued job crashes natively. For each: the exit code, the one-line message, the
recorded state, no temporary leftovers, no stage process left behind, and a resume whose outputs equal an
uninterrupted run's."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from ghost_pipe.io.events import read_events
from ghost_pipe.jobs.queue import pid_alive
from tests.pipeline_support import (BUILDING, assert_same_outputs, cli_subprocess, job_dict, uninterrupted_run,
                                    write_job)

JOB = job_dict("faults", BUILDING, decode={"max_frames": 6}, limits={"grace_s": 1.0})


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return uninterrupted_run(tmp_path_factory.mktemp("reference"), JOB)


def _state(run_dir: Path) -> dict:
    return json.loads((run_dir / "state.json").read_text())


def _last_line(result) -> str:
    assert "Traceback" not in result.stderr, result.stderr
    return result.stderr.strip().splitlines()[-1]


def _leftovers(run_dir: Path) -> list[str]:
    return [str(p.relative_to(run_dir)) for p in run_dir.rglob("*") if ".tmp-" in p.name]


def _stage_pids(run_dir: Path) -> list[int]:
    return [e["pid"] for e in read_events(run_dir) if e["event"] == "stage_process"]


def _wait_dead(pids: list[int], seconds: float = 5.0) -> list[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        alive = [pid for pid in pids if pid_alive(pid) and not _zombie(pid)]
        if not alive:
            return []
        time.sleep(0.1)
    return alive


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1].startswith("Z")
    except OSError:
        return False


def _resume_and_compare(root: Path, run_dir: Path, reference: Path) -> None:
    done = cli_subprocess("resume", "faults", "--root", str(root))
    assert done.returncode == 0, done.stderr
    assert _state(run_dir)["state"] == "done" and _state(run_dir)["failures"] == []
    assert_same_outputs(run_dir, reference)


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_native_crash_in_mesh_is_a_recorded_failure_then_resume(tmp_path, reference):
    root = tmp_path / "out"
    job = write_job(tmp_path / "faults.toml", JOB)
    result = cli_subprocess("run", str(job), "--root", str(root), env={"GHOST_PIPE_STAGE_FAULT": "faults/mesh:segv"})
    assert result.returncode == 1, result.stderr
    line = _last_line(result)
    assert line.startswith("Error: job faults failed in mesh:") and "SIGSEGV" in line and "native crash" in line, line
    run_dir = root / "faults"
    state = _state(run_dir)
    assert state["state"] == "failed" and state["stage"] == "mesh" and state["retry"] is True
    assert [(f["stage"], f["kind"]) for f in state["failures"]] == [("mesh", "signal:SIGSEGV")]
    failed = [e for e in read_events(run_dir) if e["event"] == "job_failed"][-1]
    assert failed["kind"] == "signal:SIGSEGV" and failed["stage"] == "mesh"
    assert not _leftovers(run_dir)
    assert not (run_dir / "mesh.ply").exists() and (run_dir / "fused.ply").is_file()   # fuse's output kept
    _resume_and_compare(root, run_dir, reference)


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_hang_past_the_time_limit_is_stopped_with_sigkill_then_resume(tmp_path, reference):
    root = tmp_path / "out"
    job = write_job(tmp_path / "faults.toml", {**JOB, "limits": {"grace_s": 1.0, "minutes": {"evaluate": 0.05}}})
    t0 = time.monotonic()
    result = cli_subprocess("run", str(job), "--root", str(root), env={"GHOST_PIPE_STAGE_FAULT": "faults/evaluate:hang"})
    assert result.returncode == 1, result.stderr
    line = _last_line(result)
    assert "failed in evaluate" in line and "time limit of 0.05 min" in line and "SIGKILL" in line, line
    assert time.monotonic() - t0 < 90
    run_dir = root / "faults"
    assert _state(run_dir)["failures"][-1]["kind"] == "time_limit"
    limit = [e for e in read_events(run_dir) if e["event"] == "stage_limit"]
    assert limit and limit[0]["limit"] == "time_limit"
    assert not _wait_dead(_stage_pids(run_dir))
    # The limit is not a stage parameter: resuming without it re-runs only evaluate.
    write_job(tmp_path / "faults.toml", JOB)
    _resume_and_compare(root, run_dir, reference)
    starts = [e["stage"] for e in read_events(run_dir) if e["event"] == "stage_start"]
    assert starts[-1] == "evaluate" and starts.count("stream") == 1


def test_stage_over_its_memory_limit_is_killed_and_named(tmp_path):
    job = write_job(tmp_path / "faults.toml", {**JOB, "limits": {"memory_gb": 0.05}})
    result = cli_subprocess("run", str(job), "--root", str(tmp_path / "out"))
    assert result.returncode == 1, result.stderr
    line = _last_line(result)
    assert "failed in decode" in line and "over its memory limit of 0.05 GiB" in line, line
    assert _state(tmp_path / "out" / "faults")["failures"][-1]["kind"] == "memory_limit"


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_sigkill_of_the_runner_takes_the_stage_process_with_it(tmp_path, reference):
    """GHOST_PIPE_FAULT kills the runner (the process that writes events) right after the first snapshot;
    the stream stage's process must not outlive it, and resume continues from that snapshot."""
    root = tmp_path / "out"
    job = write_job(tmp_path / "faults.toml", JOB)
    result = cli_subprocess("run", str(job), "--root", str(root), env={"GHOST_PIPE_FAULT": "snapshot:1"})
    assert result.returncode == -9, result.stderr
    run_dir = root / "faults"
    pids = _stage_pids(run_dir)
    assert pids and not _wait_dead(pids), "a stage process outlived its runner"
    done = cli_subprocess("resume", "faults", "--root", str(root))
    assert done.returncode == 0, done.stderr
    resumed = [e for e in read_events(run_dir) if e["event"] == "resume"]
    assert resumed and resumed[0]["from_snapshot"] == "snap-00000"
    assert_same_outputs(run_dir, reference)


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_worker_goes_on_after_a_native_crash_and_retries_it_once(tmp_path, reference):
    root = tmp_path / "out"
    for i, name in enumerate(("faults", "second", "third")):
        job = write_job(tmp_path / f"{name}.toml", {**JOB, "job": {"name": name}})
        done = cli_subprocess("submit", str(job), "--root", str(root))
        assert done.returncode == 0, done.stderr
        time.sleep(0.05 * (i + 1))          # distinct submission times: the queue's order
    result = cli_subprocess("worker", "--root", str(root), env={"GHOST_PIPE_STAGE_FAULT": "faults/mesh:segv"},
                            timeout=600)
    assert result.returncode == 1, result.stderr        # it went on past the failed job, and says it failed
    assert "worker: 2 done, 1 failed, 0 cancelled" in result.stdout, result.stdout   # three jobs, each once
    for name in ("second", "third"):      # the same input and parameters as the reference, another name
        assert _state(root / name)["state"] == "done", name
        for product in ("fused.ply", "mesh.ply"):
            assert (root / name / product).read_bytes() == (reference / product).read_bytes(), (name, product)
    state = _state(root / "faults")
    assert state["state"] == "failed" and state["retry"] is False
    assert [(f["stage"], f["kind"]) for f in state["failures"]] == [("mesh", "signal:SIGSEGV")] * 2
    assert "not retried automatically" in state["error"] and state["retries"] == 1
    status = cli_subprocess("status", "--root", str(root))
    assert "not retried automatically" in status.stdout + status.stderr


def test_worker_counts_each_job_once_by_its_final_outcome_and_records_its_retries(tmp_path, monkeypatch):
    """Two queued jobs: `once` has its decode process crash (exit status 3) the first time only, `twice` every
    time (retried once, then left failed). The worker's counts are per job, by how each ended (1 done,
    1 failed: not the 1 done, 3 failed of counting each attempt), and each job's retry is in its state.json
    and in `status`."""
    from ghost_pipe.jobs.queue import run_worker
    from tests.pipeline_support import cli

    root = tmp_path / "out"
    small = job_dict("x", BUILDING, decode={"max_frames": 4}, limits={"grace_s": 1.0})
    for i, name in enumerate(("once", "twice")):
        job = write_job(tmp_path / f"{name}.toml", {**small, "job": {"name": name}})
        assert cli("submit", str(job), "--root", str(root)).exit_code == 0
        time.sleep(0.05 * (i + 1))          # distinct submission times: the queue's order
    monkeypatch.setenv("GHOST_PIPE_STAGE_FAULT", "once/decode:exit")
    lines: list[str] = []

    def log(line: str) -> None:
        lines.append(line)
        if line.startswith("worker: job once failed"):   # the fault was real once; from now on `twice`'s
            monkeypatch.setenv("GHOST_PIPE_STAGE_FAULT", "twice/decode:exit")

    counts = run_worker(root, log=log, show_progress=False)
    assert counts == {"done": 1, "failed": 1, "cancelled": 0}, "\n".join(lines)
    assert [line for line in lines if line.startswith("worker: job ") and line.endswith(")")] == [
        "worker: job once (queued)", "worker: job once (failed, retry 1)", "worker: job twice (queued)",
        "worker: job twice (failed, retry 1)"]
    states = {name: _state(root / name) for name in ("once", "twice")}
    assert states["once"]["state"] == "done" and states["once"]["retries"] == 1
    retry = states["once"]["last_retry"]
    assert retry["stage"] == "decode" and retry["kind"] == "exit:3" and "exited with status 3" in retry["reason"]
    assert states["twice"]["state"] == "failed" and states["twice"]["retries"] == 1
    assert states["twice"]["retry"] is False and "not retried automatically" in states["twice"]["error"]
    rows = {r["job"]: r for r in json.loads(cli("status", "--json", "--root", str(root)).output)}
    assert {name: rows[name]["retries"] for name in rows} == {"once": 1, "twice": 1}
    table = cli("status", "--root", str(root)).output.splitlines()
    retries_at = table[0].index("retries")
    shown = {line.split()[0]: line[retries_at:retries_at + 7].strip() for line in table[1:3]}
    assert shown == {"once": "1", "twice": "1"}, "\n".join(table)
