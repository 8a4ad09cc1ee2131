"""`--backend slurm` on a real single-node Slurm (tests/slurm_cluster.py): submit, status from squeue,
a real SIGUSR1 from Slurm mid-stream -> partial snapshot -> requeue -> resume, outputs byte-identical to the
local backend's; an allocation that vanishes shows as interrupted; cancel of a pending job."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from ghost_pipe.io.events import read_events
from ghost_pipe.jobs.queue import job_status

from pipeline_support import assert_same_outputs, cli, cli_subprocess, job_dict, write_job
from slurm_cluster import ClusterUnavailable, start_cluster

pytest.importorskip("submitit", reason="the slurm backend's extra: pip install 'ghost-pipe[slurm]'")


@pytest.fixture(scope="module")
def cluster():
    try:
        started = start_cluster()
    except ClusterUnavailable as exc:
        pytest.skip(f"no Slurm cluster can start here: {exc}")
    previous = os.environ.get("SLURM_CONF")
    os.environ.update(started.env)          # the CLI in this process and its subprocesses find the cluster
    yield started
    started.stop()
    if previous is None:
        os.environ.pop("SLURM_CONF", None)
    else:
        os.environ["SLURM_CONF"] = previous


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """120 frames: a stream of several seconds, long enough for a signal to land inside it."""
    from ghost_pipe.datasets.synthetic import write_scene
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, 120, seed=5, width=126, height=98, gt_stride=8)
    return root / "seq-01"


def _job(name: str, scene: Path, frames: int = 0, **slurm) -> dict:
    """The scene's job; `frames` > 0 decodes only that many (a test that needs the stream running, not long)."""
    return job_dict(name, scene, kind="7scenes", stream={"chunk_size": 16, "policy": "ghost", "budget": 700},
                    decode={"max_frames": frames}, evaluate={"max_frames": 4},
                    slurm={"time_minutes": 30, "signal_s": 120, **slurm})


def _events(run_dir: Path, name: str) -> list[dict]:
    return [e for e in read_events(run_dir) if e["event"] == name]


def _wait(what: str, predicate, cluster, timeout: float = 240.0, run_dir: Path | None = None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    logs = ""
    if run_dir is not None and (run_dir / "slurm").is_dir():
        logs = "\n".join(p.read_text(errors="replace")[-2000:] for p in sorted((run_dir / "slurm").glob("*.err")))
    raise AssertionError(f"timed out waiting for {what}\n{logs}\n{cluster.logs()}")


def _submit(job_file: Path, root: Path) -> str:
    result = cli("submit", str(job_file), "--backend", "slurm", "--root", str(root))
    assert result.exit_code == 0, result.output
    assert "as Slurm job" in result.output
    return result.output.split("as Slurm job ")[1].split(";")[0]


@pytest.mark.slow     # two 120-frame runs and a requeue: 70-85 s; CI runs it with the slow ones
def test_preempted_mid_stream_requeues_and_matches_the_local_backend(cluster, scene, tmp_path):
    data = _job("pre", scene)
    job_file = write_job(tmp_path / "pre.toml", data)
    local = cli_subprocess("run", str(job_file), "--root", str(tmp_path / "local"), timeout=300)
    assert local.returncode == 0, local.stderr

    root = tmp_path / "slurm"
    job_id = _submit(job_file, root)
    run_dir = root / "pre"
    sbatch = next((run_dir / "slurm").glob("*_submission.sh")).read_text()
    assert "#SBATCH --signal=USR1@120" in sbatch and "#SBATCH --requeue" in sbatch and "--time=30" in sbatch

    # Mid-stream (a chunk's snapshot is written, the stream is not through), Slurm's warning signal to every
    # process of the job, as before a time limit: `scancel --signal=USR1` is what slurmctld sends at --signal's
    # time. The snapshot events, not the 2-second heartbeat: on a fast CPU the tiny model streams frames 20 to
    # 100 between two beats, and the wait then never ends.
    def streaming():
        return any(16 <= e.get("frames_done", -1) < 100 for e in _events(run_dir, "snapshot"))
    _wait("the stream to be under way", streaming, cluster, run_dir=run_dir)
    status = job_status(run_dir)
    assert status["state"] == "running" and status["slurm_state"] == "RUNNING", status
    cluster.run("scancel", "--signal=USR1", job_id)

    # The job checkpoints and requeues itself; Slurm holds a requeued job back for two minutes, which a
    # test need not wait.
    _wait("the requeue", lambda: _events(run_dir, "slurm_requeue"), cluster, run_dir=run_dir)
    _wait("Slurm to list the job as pending", lambda: cluster.job_state(job_id) == "PENDING", cluster)
    assert job_status(run_dir)["state"] == "queued"
    cluster.run("scontrol", "update", f"JobId={job_id}", "StartTime=now")
    _wait("the job to finish", lambda: json.loads((run_dir / "state.json").read_text()).get("state") == "done",
          cluster, timeout=300, run_dir=run_dir)

    request = _events(run_dir, "checkpoint_request")
    assert request and request[0]["signal"] == "SIGUSR1" and request[0]["stage"] == "stream"
    frame = request[0]["frame"]
    checkpointed = _events(run_dir, "job_checkpointed")[0]
    assert checkpointed["frames_done"] == frame and checkpointed["signal"] == "SIGUSR1"
    starts = _events(run_dir, "slurm_start")
    assert [s["restart"] for s in starts] == [0, 1] and all(s["slurm_job_id"] == job_id for s in starts)
    resumes = _events(run_dir, "resume")
    if frame % 16:        # mid-chunk: the chunk's finished frames came back from the partial snapshot
        partial = [s for s in _events(run_dir, "snapshot") if s.get("partial")]
        assert partial and partial[0]["frames_done"] == frame
        assert resumes[-1]["partial"] and resumes[-1]["frames_done"] == frame
    else:
        assert resumes[-1]["frames_done"] == frame
    assert not list((run_dir / "snapshots").glob("partial-*")) and not list((run_dir / "stream").glob("partial-*"))
    assert_same_outputs(tmp_path / "local" / "pre", run_dir)

    # After the run: Slurm no longer lists it; done stays done.
    assert job_status(run_dir)["state"] == "done"
    result = cli("status", "--root", str(root))
    assert f"Slurm job {job_id}" in result.output and "_0_log.err" in result.output


@pytest.mark.slow     # a Slurm job killed and resubmitted to done (about 33 s); CI runs it with the slow ones
def test_a_vanished_allocation_shows_as_interrupted_and_resume_submits_it_again(cluster, scene, tmp_path):
    root = tmp_path / "slurm"
    # 40 frames: the kill lands while the job runs; in which stage does not matter. (Waiting for the heartbeat
    # to name the stream raced: on a fast machine the random model streams 40 frames between two beats.)
    job_file = write_job(tmp_path / "gone.toml", _job("gone", scene, frames=40))
    job_id = _submit(job_file, root)
    run_dir = root / "gone"

    def running():
        record = run_dir / "state.json"
        return record.is_file() and json.loads(record.read_text()).get("state") == "running"
    _wait("the job to start", running, cluster, run_dir=run_dir)
    # The allocation ends under the job (scancel --full: every process of it signalled and killed).
    cluster.run("scancel", "--full", "--signal=KILL", job_id)
    _wait("Slurm to drop the job", lambda: cluster.job_state(job_id) == "", cluster)
    # Seen from a login node, a job whose node was lost looks like this: state.json says running (nobody
    # was left to write otherwise) and the last heartbeat, from another host, is seconds old, so no pid can
    # be checked and the heartbeat alone would say running: only Slurm's answer says it is gone.
    state = json.loads((run_dir / "state.json").read_text())
    (run_dir / "state.json").write_text(json.dumps({**state, "state": "running"}))
    holder_file = run_dir / "lock.json"
    holder_file.write_text(json.dumps({"pid": 4242, "host": "compute-node-7", "started": time.time() - 60,
                                       "heartbeat": time.time(), "stage": "stream"}))
    status = job_status(run_dir)
    assert status["state"] == "interrupted" and status["slurm_state"] == "ended", status
    assert "is gone" in status["error"]
    holder_file.unlink()
    (run_dir / "state.json").write_text(json.dumps(state))

    result = cli("resume", "gone", "--backend", "slurm", "--root", str(root))
    assert result.exit_code == 0, result.output
    again = result.output.split("as job ")[1].split(";")[0]
    assert again != job_id
    _wait("the resubmitted job to finish",
          lambda: json.loads((run_dir / "state.json").read_text()).get("state") == "done", cluster,
          timeout=300, run_dir=run_dir)
    assert [e["slurm_job_id"] for e in _events(run_dir, "slurm_submitted")] == [job_id, again]


def test_cancel_of_a_pending_job_scancels_it(cluster, scene, tmp_path):
    root = tmp_path / "slurm"
    # A job that may not begin for an hour stays pending until it is cancelled.
    job_file = write_job(tmp_path / "wait.toml", _job("wait", scene, sbatch=["--begin=now+3600"]))
    job_id = _submit(job_file, root)
    _wait("the job to be pending", lambda: cluster.job_state(job_id) == "PENDING", cluster)
    assert job_status(root / "wait")["state"] == "queued"
    result = cli("cancel", "wait", "--root", str(root))
    assert result.exit_code == 0 and "scancelled" in result.output, result.output
    _wait("Slurm to drop it", lambda: cluster.job_state(job_id) in ("", "CANCELLED"), cluster)
    assert job_status(root / "wait")["state"] == "cancelled"


def test_bad_slurm_settings_fail_before_anything_is_submitted(tmp_path):
    job_file = write_job(tmp_path / "bad.toml", job_dict("bad", tmp_path, slurm={"signal_s": 100_000}))
    result = cli("submit", str(job_file), "--backend", "slurm", "--root", str(tmp_path / "out"))
    assert result.exit_code == 2 and "[slurm] signal_s" in result.output
    result = cli("submit", str(job_file), "--partition", "gpu", "--root", str(tmp_path / "out"))
    assert result.exit_code == 2 and "are for --backend slurm" in result.output


def test_worker_submits_again_a_job_slurm_dropped_while_pending(cluster, scene, tmp_path):
    root = tmp_path / "slurm"
    job_file = write_job(tmp_path / "drop.toml", _job("drop", scene, sbatch=["--begin=now+3600"]))
    first = _submit(job_file, root)
    _wait("the job to be pending", lambda: cluster.job_state(first) == "PENDING", cluster)
    cluster.run("scancel", first)                  # by an administrator, not through ghost-pipe
    _wait("Slurm to drop it", lambda: cluster.job_state(first) in ("", "CANCELLED"), cluster)
    status = job_status(root / "drop")
    assert status["state"] == "interrupted" and status["slurm_state"] == "ended", status
    result = cli("worker", "--backend", "slurm", "--root", str(root))
    assert result.exit_code == 0 and "1 job submitted to Slurm" in result.output, result.output
    again = json.loads((root / "drop" / "state.json").read_text())["slurm_job_id"]
    assert again != first and cluster.job_state(again) == "PENDING"
    # Slurm holds it now: a second sweep leaves it alone.
    assert "0 jobs submitted" in cli("worker", "--backend", "slurm", "--root", str(root)).output
    assert "scancelled" in cli("cancel", "drop", "--root", str(root)).output
