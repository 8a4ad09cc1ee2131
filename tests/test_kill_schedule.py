"""kill -9 at random moments of a run, each followed by `ghost-pipe resume`: the outputs equal an
uninterrupted run's, byte for byte (timing columns aside).

The kill schedule comes from a seeded generator (the seed is in the test, so a failure replays): for each
kill, the stage to kill in and a delay after that stage started. The runner's whole process group is
SIGKILLed (the runner and its stage process), as the OOM killer or a power cut would. The default suite
runs a short job with three kills; the slow suite (CI) a 2,128-frame job (Long3D's shortest scene) with
seven (decode, three in the stream, then fuse, mesh and evaluate; `pytest -m long`)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.pipeline_support import assert_same_outputs, cli_subprocess, job_dict, write_job


def _events(run_dir: Path) -> list[dict]:
    try:
        lines = (run_dir / "events.jsonl").read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


def _start(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", "from ghost_pipe.cli import main; main()", *args],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)       # its own process group: killed as one


def _kill_in(proc: subprocess.Popen, run_dir: Path, stage: str, delay: float, seen: int, timeout: float) -> str:
    """SIGKILL the run's process group `delay` s after the (seen+1)-th `stage_start` of `stage`; returns the
    stage that was running when it died ("finished" when the run ended first)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        starts = [e for e in _events(run_dir) if e["event"] == "stage_start" and e["stage"] == stage]
        if len(starts) > seen or proc.poll() is not None:
            break
        time.sleep(0.02)
    time.sleep(delay)
    if proc.poll() is not None:
        return "finished"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)
    running = [e for e in _events(run_dir) if e["event"] in ("stage_start", "stage_done")]
    last = running[-1] if running else {"event": "none"}
    return last["stage"] if last["event"] == "stage_start" else f"between stages after {last.get('stage')}"


def run_with_kills(job: Path, root: Path, schedule: list[tuple[str, float]], timeout: float = 600) -> list[str]:
    run_dir = root / job.stem          # the job files here are named after their jobs
    killed_in = []
    first = True
    for stage, delay in schedule:
        args = ["run", str(job), "--root", str(root)] if first else ["resume", run_dir.name, "--root", str(root)]
        first = False
        seen = sum(1 for e in _events(run_dir) if e["event"] == "stage_start" and e["stage"] == stage)
        proc = _start(args)
        killed_in.append(_kill_in(proc, run_dir, stage, delay, seen, timeout))
        if killed_in[-1] == "finished":
            assert proc.returncode == 0, proc.stderr.read()
    done = cli_subprocess("resume", run_dir.name, "--root", str(root), timeout=timeout)
    assert done.returncode == 0, done.stderr
    return killed_in


def schedule_for(seed: int, stages: list[tuple[str, float]]) -> list[tuple[str, float]]:
    """(stage, delay) per kill, the delay drawn uniformly in [0, max delay) by the seeded generator."""
    rng = random.Random(seed)
    return [(stage, round(rng.uniform(0, most), 3)) for stage, most in stages]


def start_reference(root: Path, data: dict) -> tuple[subprocess.Popen, Path]:
    """The uninterrupted run, started in its own process beside the killed one: one torch thread each, so on
    two cores the pair takes the time of one run. Its stderr goes to a file (a pipe nobody reads could fill)."""
    name = data["job"]["name"]
    job = write_job(root / f"{name}.toml", data)
    log = open(root / "stderr.txt", "w")
    proc = subprocess.Popen([sys.executable, "-c", "from ghost_pipe.cli import main; main()", "run", str(job),
                             "--root", str(root / "out")], env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=log)
    log.close()
    return proc, root / "out" / name


def finish_reference(proc: subprocess.Popen, timeout: float) -> None:
    proc.wait(timeout)
    assert proc.returncode == 0, (Path(proc.args[-1]).parent / "stderr.txt").read_text()


@pytest.mark.slow
def test_three_random_kills_then_resume_equal_an_uninterrupted_run(tmp_path):
    seed = 20261216
    data = job_dict("kills", tmp_path / "scene" / "seq-01", "7scenes", decode={"width": 126},
                    stream={"chunk_size": 8, "policy": "ghost", "budget": 8000}, evaluate={"max_frames": 6})
    from ghost_pipe.datasets.synthetic import write_scene
    write_scene(tmp_path / "scene", 40, seed=5, width=168, height=126, gt_stride=4)
    proc, reference = start_reference(tmp_path / "ref", data)
    job = write_job(tmp_path / "kills.toml", data)
    schedule = schedule_for(seed, [("stream", 1.5), ("stream", 1.5), ("mesh", 0.3)])
    killed_in = run_with_kills(job, tmp_path / "out", schedule)
    finish_reference(proc, 600)
    assert any(k == "stream" for k in killed_in), (schedule, killed_in)
    assert_same_outputs(reference, tmp_path / "out" / "kills")


@pytest.mark.slow
@pytest.mark.long
def test_seven_random_kills_over_a_2128_frame_run(tmp_path):
    seed = 3000
    from ghost_pipe.datasets.synthetic import write_scene
    # Long3D's shortest scene has 2,128 frames: the length a multi-thousand-frame night starts at. (It was
    # 3,000 frames, 20 of the slow suite's 32 minutes on a busy 2-core machine, which put CI past its time.)
    write_scene(tmp_path / "scene", 2128, seed=7, width=168, height=126, gt_stride=8)
    data = job_dict("long", tmp_path / "scene" / "seq-01", "7scenes", decode={"width": 126},
                    # 12 frames a layer (68 tokens a frame, 4 layers), as the long-run benchmark
                    stream={"chunk_size": 256, "policy": "ghost", "budget": 3264}, evaluate={"max_frames": 16})
    proc, reference = start_reference(tmp_path / "ref", data)
    job = write_job(tmp_path / "long.toml", data)
    schedule = schedule_for(seed, [("decode", 3.0), ("stream", 20.0), ("stream", 60.0), ("stream", 90.0),
                                   ("fuse", 3.0), ("mesh", 5.0), ("evaluate", 1.0)])
    killed_in = run_with_kills(job, tmp_path / "out", schedule, timeout=3600)
    finish_reference(proc, 3600)
    assert killed_in.count("stream") >= 2, (schedule, killed_in)
    assert_same_outputs(reference, tmp_path / "out" / "long")
