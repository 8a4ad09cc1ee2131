"""The ray backend on a real local Ray instance (one logical GPU on this CPU machine): two jobs give outputs
byte-identical to the local backend's, a stream task killed after a snapshot is retried from it, and the
resource check fails before submission with one line. Skipped when Ray is not installed."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")
# A Ray instance and two whole jobs on it and on the local backend: over a minute, so with the slow ones (CI).
pytestmark = pytest.mark.slow

from ghost_pipe.datasets.synthetic import write_scene  # noqa: E402
from ghost_pipe.io.events import read_events  # noqa: E402
from ghost_pipe.jobs.queue import run_job  # noqa: E402
from ghost_pipe.jobs.spec import load_job  # noqa: E402
from ghost_pipe.stages.registry import STAGE_NAMES  # noqa: E402

from pipeline_support import BUILDING, TIMING_COLUMNS, assert_same_outputs, cli, job_dict, write_job  # noqa: E402

# Files that record when and where a run happened, not what it produced (documented in
# ghost_pipe/jobs/backends/ray_backend.py); everything else in a run folder must be byte-identical.
BOOKKEEPING = {"events.jsonl", "state.json", "lock", "lock.json", "progress.json", "task.json"}
# Summary fields that describe the session (its speed, where it resumed, how it wrote), not the outputs.
SESSION_SUMMARY = {"model_fps", "session_fps", "frames_this_session", "resumed_from_chunk", "throughput",
                   "write_queue"}


@pytest.fixture(scope="module")
def ray_cluster():
    ray.init(num_cpus=2, num_gpus=1, include_dashboard=False, logging_level="WARNING")
    try:
        yield
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def jobs(tmp_path_factory):
    """Two short jobs: the nine example photographs (full cache), and a synthetic room with GT under GHOST
    eviction (so the policy state crosses the task boundary too, and evaluate runs)."""
    tmp = tmp_path_factory.mktemp("ray_jobs")
    scene = write_scene(tmp / "room", 6, seed=5, width=168, height=126, gt_stride=4)
    return [
        write_job(tmp / "building.toml", job_dict("building", BUILDING)),
        write_job(tmp / "room.toml", job_dict("room", scene.sequence_dir, "7scenes",
                                             stream={"policy": "ghost", "budget": 700, "camera_frames": 2},
                                             evaluate={"max_frames": 3})),
    ]


@pytest.fixture(scope="module")
def local_runs(jobs, tmp_path_factory):
    root = tmp_path_factory.mktemp("local")
    return {job.stem: run_job(root, load_job(job))[0] for job in jobs}


def _files(run_dir: Path) -> list[str]:
    return sorted(str(p.relative_to(run_dir)) for p in run_dir.rglob("*")
                  if p.is_file() and p.name not in BOOKKEEPING)


def assert_same_run(a: Path, b: Path) -> None:
    """Every file of two run folders equal: bytes, except the Parquet timing column, snapshot manifests'
    write time and stage manifests' timings (which also hash the Parquet parts)."""
    import pyarrow.parquet as pq
    assert _files(a) == _files(b)
    assert_same_outputs(a, b)
    for rel in _files(a):
        fa, fb = a / rel, b / rel
        if rel.endswith(".parquet"):
            ta, tb = pq.read_table(fa), pq.read_table(fb)
            keep = [c for c in ta.column_names if c not in TIMING_COLUMNS]
            assert ta.select(keep).equals(tb.select(keep), check_metadata=True), rel
        elif rel.startswith("manifests/") and rel != "manifests/checkpoint.json":
            ma, mb = json.loads(fa.read_text()), json.loads(fb.read_text())
            for key in ("stage", "key", "version", "params"):
                assert ma[key] == mb[key], (rel, key)
            assert sorted(ma["outputs"]) == sorted(mb["outputs"]), rel
            for name, entry in ma["outputs"].items():
                if not name.endswith(".parquet"):
                    assert entry == mb["outputs"][name], (rel, name)
            strip = lambda s: {k: v for k, v in (s or {}).items() if k not in SESSION_SUMMARY}  # noqa: E731
            assert strip(ma["summary"]) == strip(mb["summary"]), rel
        elif rel.endswith("MANIFEST.json"):
            ma, mb = json.loads(fa.read_text()), json.loads(fb.read_text())
            ma.pop("written_at"), mb.pop("written_at")
            assert ma == mb, rel
        else:
            assert fa.read_bytes() == fb.read_bytes(), rel


def _events(run_dir: Path, name: str) -> list[dict]:
    return [e for e in read_events(run_dir) if e["event"] == name]


def test_two_jobs_on_ray_equal_the_local_backend(ray_cluster, jobs, local_runs, tmp_path):
    root = tmp_path / "shared"
    for job in jobs:
        result = cli("submit", str(job), "--backend", "ray", "--root", str(root))
        assert result.exit_code == 0 and "for the ray backend" in result.output, result.output
    # A local worker leaves jobs queued for the cluster alone.
    assert "0 done" in cli("worker", "--root", str(root)).output
    result = cli("worker", "--backend", "ray", "--parallel", "2", "--root", str(root))
    assert result.exit_code == 0, result.output
    assert "2 done, 0 failed" in result.output
    rows = {r["job"]: r for r in json.loads(cli("status", "--json", "--root", str(root)).output)}
    for name in ("building", "room"):
        assert rows[name]["state"] == "done" and rows[name]["backend"] == "ray" and rows[name]["retries"] == 0
        run_dir = root / name
        assert not (run_dir / "progress.json").exists()
        # Stage events were written by the tasks, job events by the driver, into the same events.jsonl.
        assert len(_events(run_dir, "snapshot")) == len(_events(run_dir, "chunk_done")) > 0
        assert [e["stage"] for e in _events(run_dir, "stage_done")] == list(STAGE_NAMES)
        assert_same_run(local_runs[name], run_dir)
    assert "metrics.json" in _files(root / "room")
    # Each stage ran as a task in a Ray worker process, the stream stage asking for the (logical) GPU.
    starts = _events(root / "building", "task_start")
    assert [e["stage"] for e in starts] == list(STAGE_NAMES)
    assert all(e["pid"] != os.getpid() and e["attempt"] == 0 for e in starts)
    assert starts[1]["resources"] == {"num_cpus": 1.0, "num_gpus": 1.0} and starts[0]["resources"] == {"num_cpus": 1.0}
    table = cli("status", "--root", str(root)).output
    assert "ray" in table.splitlines()[1] and "done" in table


def test_stream_task_killed_after_a_snapshot_is_retried_from_it(ray_cluster, jobs, local_runs, tmp_path, monkeypatch):
    """The stream task's worker process SIGKILLs itself after its second snapshot (GHOST_PIPE_FAULT goes to
    a task's first attempt only); the driver sees the worker die, records the retry and resubmits; the retry
    resumes from snap-00001, and the outputs are those of an uninterrupted local run."""
    root = tmp_path / "shared"
    job = jobs[0]
    assert cli("submit", str(job), "--backend", "ray", "--root", str(root)).exit_code == 0
    monkeypatch.setenv("GHOST_PIPE_FAULT", "snapshot:2")
    result = cli("worker", "--backend", "ray", "--root", str(root))
    assert result.exit_code == 0, result.output
    assert "1 done" in result.output and "retry 1/3" in result.output
    run_dir = root / "building"
    retry = _events(run_dir, "stage_retry")
    assert len(retry) == 1 and retry[0]["stage"] == "stream" and retry[0]["retry"] == 1
    assert "WorkerCrashedError" in retry[0]["reason"] and retry[0]["last_snapshot"] == "snap-00001"
    resume = _events(run_dir, "resume")
    assert len(resume) == 1 and resume[0]["from_snapshot"] == "snap-00001" and resume[0]["frames_done"] == 4
    # Chunks 0 and 1 were streamed once, before the kill; the retry streamed chunks 2 to 4.
    assert [e["chunk"] for e in _events(run_dir, "chunk_done")] == [0, 1, 2, 3, 4]
    streams = [e for e in _events(run_dir, "task_start") if e["stage"] == "stream"]
    assert [e["attempt"] for e in streams] == [0, 1] and streams[0]["pid"] != streams[1]["pid"]
    row = json.loads(cli("status", "building", "--json", "--root", str(root)).output)[0]
    assert row["state"] == "done" and row["retries"] == 1 and row["backend"] == "ray"
    stream = json.loads((run_dir / "manifests/stream.json").read_text())["summary"]
    assert stream["resumed_from_chunk"] == 2 and stream["frames_this_session"] == 5
    assert_same_run(local_runs["building"], run_dir)


def test_resources_the_cluster_lacks_fail_before_submission(ray_cluster, tmp_path):
    # Four torch threads: every stage asks for 4 CPUs; the cluster's one node has 2.
    job = write_job(tmp_path / "wide.toml", job_dict("wide", BUILDING, model={"threads": 4}))
    result = cli("submit", str(job), "--backend", "ray", "--root", str(tmp_path / "out"))
    assert result.exit_code == 2, result.output
    line = result.output.strip().splitlines()[-1]
    assert line.startswith("Error: the Ray cluster cannot run job wide: stage decode asks for 4 CPU on one node")
    assert "2 CPU, 1 GPU" in line
    assert not (tmp_path / "out" / "wide").exists()


def test_a_cluster_without_a_gpu_is_refused_for_the_stream_stage(ray_cluster, tmp_path, monkeypatch):
    from ghost_pipe.jobs.backends.ray_backend import RayExecutor
    from ghost_pipe.jobs.executor import BackendError
    executor = RayExecutor()
    monkeypatch.setattr(executor, "nodes", lambda: [{"NodeManagerHostname": "cpu-node", "Alive": True,
                                                     "Resources": {"CPU": 16.0}}])
    with pytest.raises(BackendError, match=r"stage stream asks for 1 GPU and 1 CPU on one node.*"
                                            r"cpu-node: 16 CPU, 0 GPU"):
        executor.check(load_job(write_job(tmp_path / "a.toml", job_dict("a", BUILDING))))


def test_device_auto_is_resolved_inside_the_gpu_task(ray_cluster, tmp_path):
    """The stream task holds Ray's logical GPU, but torch sees no CUDA here: `auto` means cpu."""
    from ghost_pipe.jobs.backends.ray_backend import RayExecutor
    spec = load_job(write_job(tmp_path / "a.toml", job_dict("a", BUILDING, model={"device": "auto"})))
    assert RayExecutor().stream_device(spec) == "cpu"


def test_a_running_ray_job_shows_in_status_and_cancels(ray_cluster, tmp_path):
    """status while the stream task runs: running, backend ray, the node; `cancel` reaches the task through
    the shared run folder and the job ends cancelled (resumable)."""
    import shutil
    import threading
    import time

    from ghost_pipe.jobs.backends.ray_backend import RayExecutor
    from ghost_pipe.jobs.queue import cancel, job_status, run_worker
    images = tmp_path / "long"
    images.mkdir()
    originals = sorted(BUILDING.glob("*.jpg"))
    for i in range(40):                                      # long enough to be caught running
        shutil.copy(originals[i % len(originals)], images / f"{i:03d}.jpg")
    root = tmp_path / "shared"
    job = write_job(tmp_path / "long.toml", job_dict("long", images))
    assert cli("submit", str(job), "--backend", "ray", "--root", str(root)).exit_code == 0
    executor, counts = RayExecutor(), {}
    worker = threading.Thread(target=lambda: counts.update(run_worker(root, executor=executor, log=lambda m: None)))
    worker.start()
    run_dir = root / "long"
    deadline = time.time() + 60
    while not _events(run_dir, "snapshot") and time.time() < deadline:
        time.sleep(0.05)
    live = executor.live_progress(run_dir)
    row = job_status(run_dir)
    assert "cancel requested" in cancel(root, "long")
    worker.join(60)
    assert row["state"] == "running" and row["backend"] == "ray" and row["stage"] == "stream", row
    assert live["stage"] == "stream" and live["node"] and live["attempt"] == 0
    assert counts == {"done": 0, "failed": 0, "cancelled": 1}
    assert job_status(run_dir)["state"] == "cancelled" and _events(run_dir, "job_cancelled")
    assert len(_events(run_dir, "chunk_done")) < 20
