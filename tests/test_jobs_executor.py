"""The executor layer without Ray: the local backend is the default, backends keep to their own queue, the
ray backend without Ray installed fails with one line naming the extra, the job's run root."""

from __future__ import annotations

import json
import sys

import pytest

from ghost_pipe.jobs.backends.registry import make_executor
from ghost_pipe.jobs.executor import RAY_MISSING, BackendError, StageCall, stage_resources
from ghost_pipe.jobs.spec import load_job
from ghost_pipe.jobs.state import write_state

from pipeline_support import BUILDING, cli, job_dict, write_job


def _error_line(result, code: int) -> str:
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    return result.output.strip().splitlines()[-1]


@pytest.fixture
def no_ray(monkeypatch):
    """As if Ray were not installed: `import ray` raises ImportError."""
    monkeypatch.setitem(sys.modules, "ray", None)


def test_ray_backend_without_ray_names_the_extra(tmp_path, no_ray):
    job = write_job(tmp_path / "a.toml", job_dict("a", BUILDING))
    for args in (("submit", str(job)), ("worker",)):
        line = _error_line(cli(*args, "--backend", "ray", "--root", str(tmp_path / "out")), 2)
        assert line == f"Error: {RAY_MISSING}" and "pip install 'ghost-pipe[ray]'" in line
    assert not (tmp_path / "out" / "a").exists()
    with pytest.raises(BackendError, match=r"ghost-pipe\[ray\]"):
        make_executor("ray")


def test_backend_options_are_checked(tmp_path):
    job = write_job(tmp_path / "a.toml", job_dict("a", BUILDING))
    assert "--address is for --backend ray" in _error_line(
        cli("submit", str(job), "--address", "auto", "--root", str(tmp_path / "out")), 2)
    assert "--parallel is for --backend ray" in _error_line(
        cli("worker", "--parallel", "2", "--root", str(tmp_path / "out")), 2)
    assert "'kubernetes' is not one of 'local', 'ray', 'slurm'" in cli("worker", "--backend", "kubernetes").output


def test_local_is_the_default_and_workers_keep_to_their_backend(tmp_path):
    root = tmp_path / "out"
    for name in ("mine", "theirs"):
        job = write_job(tmp_path / f"{name}.toml", job_dict(name, BUILDING, decode={"max_frames": 4}))
        result = cli("submit", str(job), "--root", str(root))
        assert result.exit_code == 0 and result.output.strip().endswith(f"({root / name})"), result.output
    write_state(root / "theirs", backend="ray")        # as `submit --backend ray` leaves it
    result = cli("worker", "--root", str(root))
    assert "1 done, 0 failed" in result.output, result.output
    rows = {r["job"]: r for r in json.loads(cli("status", "--json", "--root", str(root)).output)}
    assert rows["mine"]["state"] == "done" and rows["mine"]["backend"] == "local" and rows["mine"]["retries"] == 0
    assert rows["theirs"]["state"] == "queued" and rows["theirs"]["backend"] == "ray"
    header, *lines = cli("status", "--root", str(root)).output.splitlines()
    assert "backend" in header and "retries" in header
    assert any(line.startswith("theirs") and " ray " in line for line in lines)


def test_the_job_file_may_name_its_run_root(tmp_path, monkeypatch):
    monkeypatch.setenv("GHOST_PIPE_ROOT", str(tmp_path / "env-root"))
    data = job_dict("a", BUILDING, decode={"max_frames": 2})
    data["job"]["root"] = "shared/outputs"                      # relative to the job file
    job = write_job(tmp_path / "jobs" / "a.toml", data)
    assert cli("submit", str(job)).exit_code == 0
    run_dir = tmp_path / "jobs" / "shared" / "outputs" / "a"
    assert (run_dir / "job.toml").is_file() and not (tmp_path / "env-root").exists()
    assert load_job(run_dir / "job.toml").data["job"]["root"] == str(run_dir.parent)
    other = tmp_path / "elsewhere"
    assert cli("run", str(job), "--root", str(other), "--until", "decode").exit_code == 0   # --root wins
    assert (other / "a" / "frames").is_dir()


def test_stage_resources_and_calls_are_plain_data(tmp_path):
    import pickle
    spec = load_job(write_job(tmp_path / "a.toml", job_dict("a", BUILDING)))
    assert stage_resources(spec, "stream") == {"num_cpus": 1.0, "num_gpus": 1.0}
    assert stage_resources(spec, "fuse") == {"num_cpus": 1.0}
    call = StageCall(str(tmp_path), spec, "stream", "k" * 64)
    again = pickle.loads(pickle.dumps(call))
    assert again == call and again.spec.data == spec.data and again.job == "a"
