"""A checkpoint request (SIGUSR1) mid-chunk: the stream saves its unfinished chunk as a partial snapshot, the
job ends interrupted, and resume continues from the next frame with outputs identical to an uninterrupted run's;
a torn partial snapshot falls back to the last full one; the .npy writer continues a suspended file exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ghost_pipe.io.npy_rows import NpyRowWriter
from ghost_pipe.io.events import read_events
from ghost_pipe.jobs.queue import job_status

from pipeline_support import BUILDING, assert_same_outputs, cli_subprocess, job_dict, write_job

# 9 frames in chunks of 4: chunks 0-3, 4-7, 8.
DATA = job_dict("ckpt", BUILDING, stream={"chunk_size": 4, "policy": "ghost", "budget": 700, "camera_frames": 2})


@pytest.fixture(scope="module")
def job_file(tmp_path_factory):
    return write_job(tmp_path_factory.mktemp("jobs") / "ckpt.toml", DATA)


@pytest.fixture(scope="module")
def reference(job_file, tmp_path_factory):
    root = tmp_path_factory.mktemp("reference")
    done = cli_subprocess("run", str(job_file), "--root", str(root))
    assert done.returncode == 0, done.stderr
    return root / "ckpt"


def _events(run_dir, name):
    return [e for e in read_events(run_dir) if e["event"] == name]


def _checkpointed_run(job_file, root, frame: int):
    """The job run until a real SIGUSR1 reaches its stream process after `frame` frames."""
    done = cli_subprocess("run", str(job_file), "--root", str(root),
                          env={"GHOST_PIPE_STAGE_FAULT": f"ckpt/stream:usr1@{frame}"})
    assert done.returncode == 75, done.stderr            # checkpointed: resume me (not 130/143: stopped)
    assert f"checkpointed during stream after frame {frame}" in done.stderr
    return root / "ckpt"


@pytest.mark.slow     # 15-50 s on two cores; CI runs it in its slow pass
def test_sigusr1_mid_chunk_saves_a_partial_snapshot_and_resume_loses_nothing(job_file, reference, tmp_path):
    run_dir = _checkpointed_run(job_file, tmp_path / "out", 6)
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["partial-00001", "snap-00000"]
    partial = run_dir / "stream" / "partial-00001"
    assert np.load(partial / "cam_from_world.npy").shape == (2, 4, 4)
    state = json.loads((run_dir / "state.json").read_text())
    assert state["state"] == "interrupted" and state["frames_done"] == 6 and "SIGUSR1" in state["error"]
    assert job_status(run_dir)["state"] == "interrupted"
    request = _events(run_dir, "checkpoint_request")[0]
    assert request["signal"] == "SIGUSR1" and request["frame"] == 6
    snapshot = _events(run_dir, "snapshot")[-1]
    assert snapshot["partial"] and snapshot["snapshot"] == "partial-00001" and snapshot["frames_done"] == 6

    resumed = cli_subprocess("resume", "ckpt", "--root", str(tmp_path / "out"))
    assert resumed.returncode == 0, resumed.stderr
    assert _events(run_dir, "resume")[-1] == {**_events(run_dir, "resume")[-1], "from_snapshot": "partial-00001",
                                              "partial": True, "frames_done": 6}
    stream = json.loads((run_dir / "manifests" / "stream.json").read_text())["summary"]
    assert stream["frames_this_session"] == 3          # frames 6, 7 and 8: none streamed twice
    assert not list((run_dir / "snapshots").glob("partial-*")) and not list((run_dir / "stream").glob("partial-*"))
    assert_same_outputs(reference, run_dir)


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_a_torn_partial_snapshot_falls_back_to_the_last_full_one(job_file, reference, tmp_path):
    run_dir = _checkpointed_run(job_file, tmp_path / "out", 7)
    depth = run_dir / "stream" / "partial-00001" / "depth.npy"
    depth.write_bytes(depth.read_bytes()[:200])          # shorter than its 3 rows
    resumed = cli_subprocess("resume", "ckpt", "--root", str(tmp_path / "out"))
    assert resumed.returncode == 0, resumed.stderr
    skipped = _events(run_dir, "snapshot_skipped")
    assert skipped and skipped[0]["snapshot"] == "partial-00001"
    assert _events(run_dir, "resume")[-1]["from_snapshot"] == "snap-00000"
    assert_same_outputs(reference, run_dir)


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_a_request_at_a_chunk_start_stops_on_the_full_snapshot(job_file, reference, tmp_path):
    run_dir = _checkpointed_run(job_file, tmp_path / "out", 4)
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["snap-00000"]
    assert cli_subprocess("resume", "ckpt", "--root", str(tmp_path / "out")).returncode == 0
    assert _events(run_dir, "resume")[-1] == {**_events(run_dir, "resume")[-1], "from_snapshot": "snap-00000"}
    assert_same_outputs(reference, run_dir)


def test_a_suspended_npy_file_continues_to_the_bytes_of_one_pass(tmp_path):
    rows = np.random.default_rng(0).standard_normal((5, 3, 2)).astype(np.float32)
    one = NpyRowWriter(tmp_path / "one.npy", np.float32, 5, (3, 2))
    for row in rows:
        one.write(row)
    one.close()
    first = NpyRowWriter(tmp_path / "two.npy", np.float32, 5, (3, 2))
    for row in rows[:3]:
        first.write(row)
    assert first.suspend() == 3
    # Continued after 2 of its 3 rows (the third is cut and written again), as a resume after row 2 does.
    second = NpyRowWriter(tmp_path / "two.npy", np.float32, 5, (3, 2), written=2)
    for row in rows[2:]:
        second.write(row)
    second.close()
    assert (tmp_path / "two.npy").read_bytes() == (tmp_path / "one.npy").read_bytes()
    assert np.array_equal(np.load(tmp_path / "two.npy"), rows)
    with pytest.raises(ValueError, match="expected"):
        NpyRowWriter(tmp_path / "two.npy", np.float64, 5, (3, 2), written=2)
    with pytest.raises(ValueError, match="shorter"):
        NpyRowWriter(tmp_path / "two.npy", np.float32, 5, (3, 2), written=9)


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_exit_codes_tell_checkpointed_from_stopped(job_file, reference, tmp_path):
    """A script that requeues reads the exit code: 75 after a checkpoint (SIGUSR1: resume me), 143 after a
    real SIGTERM of the runner mid-stream (stopped; resumable too), and resume then finishes with the
    uninterrupted run's outputs."""
    import os
    import signal
    import subprocess
    import sys
    import time
    root = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", "from ghost_pipe.cli import main; main()", "run", str(job_file),
                             "--root", str(root)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    run_dir = root / "ckpt"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (run_dir / "events.jsonl").is_file() and _events(run_dir, "chunk_done"):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before the first chunk could be interrupted"
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert job_status(run_dir)["state"] == "interrupted" and "Traceback" not in stderr
    assert "`ghost-pipe resume ckpt` continues" in stderr, stderr        # the job's name, not "JOB"
    done = cli_subprocess("resume", "ckpt", "--root", str(root))
    assert done.returncode == 0, done.stderr
    assert_same_outputs(reference, run_dir)
