"""Kill and resume: outputs identical to an uninterrupted run; corrupt snapshots; stale locks; parameter changes."""

from __future__ import annotations

import json
import time
import os
import shutil
import signal

import pyarrow.dataset as ds
import pytest

from ghost_pipe.io.events import read_events
from ghost_pipe.jobs.queue import job_status, run_job
from ghost_pipe.jobs.spec import load_job

from pipeline_support import BUILDING, assert_same_outputs, cli, cli_subprocess, job_dict, write_job


@pytest.fixture(scope="module")
def job_file(tmp_path_factory):
    # 9 frames in chunks of 2: five chunks, five snapshots (the last two kept).
    return write_job(tmp_path_factory.mktemp("jobs") / "building.toml", job_dict("building", BUILDING))


@pytest.fixture(scope="module")
def reference(job_file, tmp_path_factory):
    """An uninterrupted run of the job."""
    root = tmp_path_factory.mktemp("reference")
    run_dir, _ = run_job(root, load_job(job_file))
    return run_dir


@pytest.fixture(scope="module")
def ghost_job_file(tmp_path_factory):
    """The same input with GHOST eviction (about 2.5 frames per layer) and a bounded camera cache."""
    data = job_dict("building_ghost", BUILDING, stream={"policy": "ghost", "budget": 700, "camera_frames": 2})
    return write_job(tmp_path_factory.mktemp("jobs") / "building_ghost.toml", data)


@pytest.fixture(scope="module")
def ghost_reference(ghost_job_file, tmp_path_factory):
    run_dir, _ = run_job(tmp_path_factory.mktemp("reference"), load_job(ghost_job_file))
    return run_dir


def _events(run_dir, name):
    return [e for e in read_events(run_dir) if e["event"] == name]


def test_sigkill_after_a_snapshot_then_resume_gives_identical_outputs(job_file, reference, tmp_path):
    root = tmp_path / "outputs"
    killed = cli_subprocess("run", str(job_file), "--root", str(root), env={"GHOST_PIPE_FAULT": "snapshot:2"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    run_dir = root / "building"
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["snap-00000", "snap-00001"]
    assert not (run_dir / "manifests" / "stream.json").exists() and not (run_dir / "fused.ply").exists()
    # The dead process left its RUNNING state and lock record behind; status tells the truth.
    assert json.loads((run_dir / "state.json").read_text())["state"] == "running"
    holder = json.loads((run_dir / "lock.json").read_text())
    # At once, with the heartbeat still fresh: the holder's pid is gone on this host.
    assert time.time() - holder["heartbeat"] < 30 and job_status(run_dir)["state"] == "interrupted"
    (run_dir / "lock.json").write_text(json.dumps({**holder, "heartbeat": holder["heartbeat"] - 3600}))
    assert job_status(run_dir)["state"] == "interrupted"
    result = cli("resume", "building", "--root", str(root))
    assert result.exit_code == 0, result.output
    assert _events(run_dir, "lock_recovered")[0]["previous_pid"] == holder["pid"]
    resume = _events(run_dir, "resume")
    assert resume[0]["from_snapshot"] == "snap-00001" and resume[0]["frames_done"] == 4
    assert [e["stage"] for e in _events(run_dir, "stage_skip")] == ["decode"]
    assert_same_outputs(reference, run_dir)


def test_kill_between_chunk_and_snapshot(job_file, reference, tmp_path):
    """Killed after chunk 1's arrays and Parquet part were written but before its snapshot: chunk 1 is
    recomputed from snapshot 0 and overwritten with the same bytes."""
    root = tmp_path / "outputs"
    killed = cli_subprocess("run", str(job_file), "--root", str(root), env={"GHOST_PIPE_FAULT": "chunk_done:2"})
    assert killed.returncode == -signal.SIGKILL
    run_dir = root / "building"
    assert (run_dir / "stream" / "chunk-00001").is_dir() and not (run_dir / "snapshots" / "snap-00001").exists()
    result = cli_subprocess("resume", str(run_dir))
    assert result.returncode == 0, result.stderr
    assert _events(run_dir, "resume")[0]["from_snapshot"] == "snap-00000"
    assert_same_outputs(reference, run_dir)


class _Crash(Exception):
    pass


def test_corrupt_newest_snapshot_falls_back_to_the_previous(ghost_job_file, ghost_reference, tmp_path):
    """With eviction on, so the policy's own state (signals, layer budgets) goes through the snapshot too."""
    root = tmp_path / "outputs"
    job_file, reference = ghost_job_file, ghost_reference

    def crash_after_third_snapshot(event, fields):
        if event == "snapshot" and fields["chunk"] == 2:
            raise _Crash()
    from ghost_pipe.jobs.backends.registry import make_executor
    from ghost_pipe.jobs.runner import Runner
    run_dir = root / "building_ghost"
    with pytest.raises(_Crash):
        Runner(run_dir, load_job(job_file), on_event=crash_after_third_snapshot, executor=make_executor()).run()
    tensors = run_dir / "snapshots" / "snap-00002" / "tensors.safetensors"
    os.truncate(tensors, tensors.stat().st_size // 2)
    warnings = []
    run_job(root, load_job(job_file), log=warnings.append)
    skipped = _events(run_dir, "snapshot_skipped")
    assert skipped[0]["snapshot"] == "snap-00002" and "truncated" in skipped[0]["reason"]
    assert any("snap-00002" in w for w in warnings)
    assert _events(run_dir, "resume")[-1]["from_snapshot"] == "snap-00001"
    assert_same_outputs(reference, run_dir)
    kv = ds.dataset(run_dir / "stream/parts").to_table().column("kv_tokens").to_pylist()
    assert max(kv) <= 700                                  # the budget held throughout


def test_changing_a_fuse_parameter_reruns_fuse_only(job_file, reference, tmp_path):
    """The stage graph: the TSDF mesh and evaluate read the point maps, not fused.ply, so they are kept."""
    run_dir = tmp_path / "outputs" / "building"
    shutil.copytree(reference, run_dir)
    stream_files = sorted((run_dir / "stream").rglob("*.npy")) + [run_dir / "mesh.ply"]
    stamps = {p: p.stat().st_mtime_ns for p in stream_files}
    before = (run_dir / "fused.ply").stat().st_size
    data = job_dict("building", BUILDING, fuse={"conf_percentile": 60.0})
    _, summaries = run_job(tmp_path / "outputs", load_job(write_job(tmp_path / "building.toml", data)))
    events = read_events(run_dir)
    last_start = max(i for i, e in enumerate(events) if e["event"] == "job_start")
    latest = events[last_start:]
    assert [e["stage"] for e in latest if e["event"] == "stage_skip"] == ["decode", "stream", "track", "refine", "mesh",
                                                                           "evaluate"]
    assert [e["stage"] for e in latest if e["event"] == "stage_start"] == ["fuse"]
    assert all(p.stat().st_mtime_ns == stamps[p] for p in stream_files)
    assert (run_dir / "fused.ply").stat().st_size < before            # a stricter filter keeps fewer points
    # A third run with the same parameters does nothing.
    run_job(tmp_path / "outputs", load_job(tmp_path / "building.toml"))
    again = read_events(run_dir)
    assert [e["event"] for e in again[len(events):]].count("stage_skip") == 7    # all seven stages


def test_resume_removes_what_killed_writers_left(job_file, reference, tmp_path):
    """A writer killed mid-write leaves `.NAME.tmp-PID` behind (a decode folder, a PLY, a chunk, a state
    file); the next run removes them under the lock, says so, and still writes the reference outputs."""
    root = tmp_path / "outputs"
    killed = cli_subprocess("run", str(job_file), "--root", str(root), env={"GHOST_PIPE_FAULT": "snapshot:1"})
    assert killed.returncode == -signal.SIGKILL
    run_dir = root / "building"
    dead = 999_999
    leftovers = [run_dir / f".frames.tmp-{dead}", run_dir / "stream" / f".chunk-00003.tmp-{dead}"]
    for folder in leftovers:
        (folder / "images").mkdir(parents=True)
        (folder / "images" / "000000.png").write_bytes(b"partial")
    for name in (f".fused.ply.tmp-{dead}", f".state.json.tmp-{dead}"):
        (run_dir / name).write_bytes(b"")
    result = cli("resume", "building", "--root", str(root))
    assert result.exit_code == 0, result.output
    assert not [p for p in run_dir.rglob(".*") if ".tmp-" in p.name]
    removed = _events(run_dir, "leftovers_removed")[0]["paths"]
    assert len(removed) == 4 and f".frames.tmp-{dead}" in removed
    assert_same_outputs(reference, run_dir)


def test_an_output_rewritten_at_the_same_size_reruns_its_stage(reference, tmp_path):
    """A byte of fused.ply flipped (the file's size unchanged): `plan` names it, `run` re-runs fuse and what
    reads it, and the cloud is the reference's again; the other stages stay done."""
    run_dir = tmp_path / "outputs" / "building"
    shutil.copytree(reference, run_dir)
    fused = run_dir / "fused.ply"
    data = bytearray(fused.read_bytes())
    data[-5] ^= 0xFF
    fused.write_bytes(bytes(data))
    job = write_job(tmp_path / "building.toml", job_dict("building", BUILDING))
    planned = cli("plan", str(job), "--root", str(tmp_path / "outputs"))
    assert planned.exit_code == 0, planned.output
    assert "output fused.ply changed (its SHA-256 is not the one the stage wrote)" in planned.output
    run_job(tmp_path / "outputs", load_job(job))
    latest = read_events(run_dir)
    latest = latest[max(i for i, e in enumerate(latest) if e["event"] == "job_start"):]
    assert [e["stage"] for e in latest if e["event"] == "stage_start"] == ["fuse"]
    assert fused.read_bytes() == (reference / "fused.ply").read_bytes()
