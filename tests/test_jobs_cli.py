"""The jobs CLI: bad inputs fail with one line and the right exit code, locks, the worker, cancel, export."""

from __future__ import annotations

import json
import shutil

import cv2
import open3d as o3d
import pytest
import torch
from safetensors.torch import save_file

from ghost_pipe.jobs.lock import JobLock
from ghost_pipe.jobs.queue import cancel, job_status
from ghost_pipe.jobs.spec import load_job

from pipeline_support import BUILDING, cli, job_dict, write_job


def _fails(result, code: int, *needles: str) -> str:
    """Exit code, a last line that is the error, no traceback; returns the error line."""
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    line = result.output.strip().splitlines()[-1]
    assert line.startswith("Error: ")
    for needle in needles:
        assert needle in line, line
    return line


def _run(tmp_path, data: dict, *extra: str):
    job = write_job(tmp_path / f"{data['job']['name']}.toml", data)
    return cli("run", str(job), "--root", str(tmp_path / "out"), *extra)


def test_missing_input(tmp_path):
    _fails(_run(tmp_path, job_dict("a", tmp_path / "nope.mp4", "video")), 2, "nope.mp4", "does not exist")
    assert not (tmp_path / "out" / "a" / "frames").exists()


def test_file_that_is_not_a_video(tmp_path):
    (tmp_path / "notes.mp4").write_text("not a video\n")
    _fails(_run(tmp_path, job_dict("a", tmp_path / "notes.mp4", "auto")), 2, "notes.mp4", "cannot open video")


def test_video_with_zero_frames(tmp_path):
    writer = cv2.VideoWriter(str(tmp_path / "empty.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    writer.release()
    _fails(_run(tmp_path, job_dict("a", tmp_path / "empty.avi", "auto")), 2, "empty.avi", "no frame")


@pytest.mark.parametrize("section,values,needle", [
    ("model", {"preset": "huge"}, "unknown model preset 'huge'"),
    ("stream", {"policy": "lru", "budget": 1000}, "policy 'lru' is unknown"),
    ("stream", {"policy": "ghost", "budget": 300}, "budget"),
    ("stream", {"policy": "ghost"}, "needs a budget"),
    ("fuse", {"conf_percentil": 3}, "unknown key [fuse] conf_percentil"),
    ("decode", {"width": 100}, "multiple of 14"),
    ("decode", {"stride": "2"}, "must be an integer"),
])
def test_bad_parameters(tmp_path, section, values, needle):
    _fails(_run(tmp_path, job_dict("a", BUILDING, **{section: values})), 2, needle)


def test_budget_below_two_frames_names_the_frame_size(tmp_path):
    # tiny model, 126 x 98 frames: 5 + 9 x 7 = 68 tokens; 4 layers x 2 frames x 68 = 544 at least.
    line = _fails(_run(tmp_path, job_dict("a", BUILDING, stream={"policy": "recent", "budget": 543,
                                                                  "allocation": "uniform"})), 2, "544")
    assert "68 tokens" in line
    assert _run(tmp_path, job_dict("b", BUILDING, stream={"policy": "recent", "budget": 544, "allocation": "uniform"}),
                "--until", "decode").exit_code == 0


def test_bad_job_files(tmp_path):
    _fails(cli("run", str(tmp_path / "missing.toml")), 2, "job file not found")
    (tmp_path / "bad.toml").write_text("[input\npath = 1")
    _fails(cli("run", str(tmp_path / "bad.toml")), 2, "not valid TOML")
    (tmp_path / "nopath.toml").write_text("[job]\nname = 'x'\n")
    _fails(cli("run", str(tmp_path / "nopath.toml")), 2, "[input] path is required")


def test_checkpoint_with_wrong_keys_fails_without_complete_looking_output(tmp_path):
    save_file({"not.a.streamvggt.key": torch.zeros(2)}, str(tmp_path / "wrong.safetensors"))
    data = job_dict("a", BUILDING, model={"checkpoint": str(tmp_path / "wrong.safetensors")})
    # Checked before decode: a usage error (2) in seconds, no run folder work done.
    _fails(_run(tmp_path, data), 2, "wrong.safetensors", "missing key")
    run_dir = tmp_path / "out" / "a"
    assert not (run_dir / "frames").exists() and not (run_dir / "fused.ply").exists()


class Pickled:
    """A class a checkpoint refers to: loading it would import and run this module's code."""


def test_a_pickled_object_is_refused_in_our_words(tmp_path):
    torch.save({"weights": torch.zeros(1), "extra": Pickled()}, tmp_path / "objects.pth")
    data = job_dict("p", BUILDING, model={"checkpoint": str(tmp_path / "objects.pth")})
    result = _run(tmp_path, data)
    _fails(result, 2, "objects.pth", "does not load")
    assert "weights_only" not in result.output


def test_run_folder_of_a_different_job(tmp_path):
    assert _run(tmp_path, job_dict("a", BUILDING), "--until", "decode").exit_code == 0
    other = tmp_path / "other"
    other.mkdir()
    for name in ("0.jpg", "1.jpg"):
        (other / name).write_bytes((BUILDING / name).read_bytes())
    _fails(_run(tmp_path, job_dict("a", other)), 2, "different job")
    (tmp_path / "out" / "junk").mkdir(parents=True)
    (tmp_path / "out" / "junk" / "file.txt").write_text("x")
    _fails(_run(tmp_path, job_dict("junk", BUILDING)), 2, "not a ghost-pipe run folder")


def test_two_workers_on_one_job(tmp_path):
    job = write_job(tmp_path / "a.toml", job_dict("a", BUILDING))
    assert cli("submit", str(job), "--root", str(tmp_path / "out")).exit_code == 0
    run_dir = tmp_path / "out" / "a"
    with JobLock(run_dir):                 # the first worker holds the job
        _fails(cli("run", str(job), "--root", str(tmp_path / "out")), 1, "being run by pid")
        _fails(cli("resume", "a", "--root", str(tmp_path / "out")), 1, "being run by pid")
        assert "0 done" in cli("worker", "--root", str(tmp_path / "out")).output   # skips it
        assert job_status(run_dir)["state"] == "queued"
    # Released: the job runs.
    assert cli("run", str(job), "--root", str(tmp_path / "out"), "--until", "decode").exit_code == 0
    assert job_status(run_dir)["state"] == "stopped"


def test_worker_runs_the_queue_and_survives_a_failing_job(tmp_path):
    root = tmp_path / "out"
    save_file({"bad": torch.zeros(1)}, str(tmp_path / "bad.safetensors"))
    # A checkpoint of the wrong schema is refused when submitted (checked before any work, exit 2) ...
    refused = cli("submit", str(write_job(tmp_path / "wrong.toml", job_dict(
        "wrong", BUILDING, model={"checkpoint": str(tmp_path / "bad.safetensors")}))), "--root", str(root))
    _fails(refused, 2, "bad.safetensors", "missing key")
    # ... a job whose input disappears after it was queued fails when it runs, and the worker goes on.
    vanishing = tmp_path / "vanishing"
    shutil.copytree(BUILDING, vanishing)
    jobs = {
        "good": job_dict("good", BUILDING, decode={"max_frames": 4}),
        "broken": job_dict("broken", vanishing),
        "dropped": job_dict("dropped", BUILDING),
    }
    for name, data in jobs.items():
        result = cli("submit", str(write_job(tmp_path / f"{name}.toml", data)), "--root", str(root))
        assert result.exit_code == 0 and f"queued {name}" in result.output
    for image in vanishing.glob("*.jpg"):
        image.unlink()
    assert "cancelled" in cli("cancel", "dropped", "--root", str(root)).output
    result = cli("worker", "--root", str(root))
    assert result.exit_code == 1, result.output          # it went on past the failed job, and says it failed
    assert "1 done, 1 failed, 0 cancelled" in result.output
    rows = {r["job"]: r for r in json.loads(cli("status", "--json", "--root", str(root)).output)}
    assert rows["good"]["state"] == "done" and rows["good"]["frames_done"] == 4
    assert rows["broken"]["state"] == "failed" and "vanishing" in rows["broken"]["error"]
    assert rows["dropped"]["state"] == "cancelled"
    table = cli("status", "--root", str(root)).output
    assert "good" in table and "failed" in table and "4/4" in table

    # Export the finished job. The tiny model's random weights predict a non-finite camera for frame 0: the
    # formats that carry intrinsics refuse, naming it and why; --skip-bad-frames leaves it out, saying so
    # (tests/test_export_readers.py leaves out frames of exact cameras and reads the rest back).
    run_dir = root / "good"
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    warned = [e for e in events if e["event"] == "unusable_cameras"]
    assert len(warned) == 1 and warned[0]["frames"] >= 1 and warned[0]["first_frames"][0] == 0
    assert warned[0]["cause"] == "wrong checkpoint, or untrained weights?"      # random weights, not built-in
    for fmt in ("colmap", "nerfstudio"):
        refused = cli("export", "good", "--format", fmt, "--root", str(root))
        assert refused.exit_code == 1 and "have an unusable camera (0: non-finite" in refused.output
        assert not (run_dir / "export" / fmt).exists()
        done = cli("export", "good", "--format", fmt, "--skip-bad-frames", "--root", str(root))
        assert done.exit_code == 0, done.output
        assert f"{warned[0]['frames']} of 4 frames left out" in done.output and "(frame 0: non-finite" in done.output
        assert (run_dir / "export" / fmt / "skipped_frames.txt").read_text().splitlines()[1].startswith("0 ")
    tum = cli("export", "good", "--format", "tum", "--root", str(root))
    assert tum.exit_code == 0 and len((run_dir / "export/tum/trajectory.txt").read_text().splitlines()) == 5
    assert (run_dir / "export/tum/trajectory.txt").read_text().splitlines()[0].endswith("normalised units")
    assert cli("export", "good", "--format", "ply", "--root", str(root)).exit_code == 0
    assert len(o3d.io.read_point_cloud(str(run_dir / "export/ply/cameras.ply")).points) == 4
    _fails(cli("export", "broken", "--format", "ply", "--root", str(root)), 1, "has not finished")
    _fails(cli("export", "nobody", "--format", "ply", "--root", str(root)), 2, "no job 'nobody'")


def test_the_heartbeat_names_each_stage_as_it_runs_however_short(tmp_path):
    """`lock.json` is rewritten when a stage begins (and when a stage's step first reports), not only every
    2 s: at each stage's end it names that stage, though refine and mesh here take a fraction of a beat."""
    from ghost_pipe.jobs.backends.registry import make_executor
    from ghost_pipe.jobs.runner import Runner
    root = tmp_path / "out"
    job = write_job(tmp_path / "a.toml", job_dict("a", BUILDING))
    named = {}

    def at_stage_end(event, fields):
        if event == "stage_done":
            named[fields["stage"]] = json.loads((root / "a" / "lock.json").read_text()).get("stage")
    Runner(root / "a", load_job(job), on_event=at_stage_end, executor=make_executor()).run()
    assert set(named) == {"decode", "stream", "track", "refine", "fuse", "mesh", "evaluate"}
    assert named == {stage: stage for stage in named}, named


def test_cancel_a_running_job_then_resume(tmp_path):
    from ghost_pipe.jobs.backends.registry import make_executor
    from ghost_pipe.jobs.runner import JobCancelled, Runner
    root = tmp_path / "out"
    job = write_job(tmp_path / "a.toml", job_dict("a", BUILDING))
    messages = []

    def cancel_after_first_snapshot(event, fields):
        if event == "snapshot" and fields["chunk"] == 0:
            messages.append(cancel(root, "a"))
    with pytest.raises(JobCancelled):
        Runner(root / "a", load_job(job), on_event=cancel_after_first_snapshot, executor=make_executor()).run()
    assert "cancel requested" in messages[0]
    assert job_status(root / "a")["state"] == "cancelled"
    assert not (root / "a" / "manifests" / "stream.json").exists()
    result = cli("resume", "a", "--root", str(root))
    assert result.exit_code == 0 and "done:" in result.output
    assert job_status(root / "a")["state"] == "done"


def test_status_of_a_running_stream_shows_frames_rate_kv_and_snapshot_age(tmp_path):
    """While a job streams (in another process), `status --json` carries what its heartbeat says: frames
    done / total, rate, ETA, the KV cache held (MiB, tokens) and the age of the last snapshot."""
    import subprocess
    import sys
    import time as _time
    from ghost_pipe.datasets.synthetic import write_scene
    write_scene(tmp_path / "scene", 120, seed=2, width=168, height=126, gt_stride=8)
    job = write_job(tmp_path / "live.toml", job_dict("live", tmp_path / "scene" / "seq-01", "7scenes",
                                                     stream={"chunk_size": 16, "policy": "ghost", "budget": 4000},
                                                     mesh={"method": "none"}, evaluate={"run": "off"}))
    proc = subprocess.Popen([sys.executable, "-c", "from ghost_pipe.cli import main; main()", "run", str(job),
                             "--root", str(tmp_path / "out")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen = None
    try:
        deadline = _time.monotonic() + 240
        while _time.monotonic() < deadline and proc.poll() is None:
            done = cli("status", "live", "--root", str(tmp_path / "out"), "--json")
            row = json.loads(done.output)[0] if done.exit_code == 0 and done.output.strip() else {}
            if row.get("state") == "running" and row.get("stage") == "stream" and row.get("snapshot_age_s") is not None \
                    and row.get("kv_mib"):
                seen = row
                break
            _time.sleep(0.3)
    finally:
        proc.terminate()                 # as Ctrl-C: interrupted, resumable; nothing more to see here
        proc.wait(60)
    assert seen is not None, "status never showed the running stream's live figures"
    assert 0 < seen["frames_done"] <= seen["frames_total"] == 120
    assert seen["kv_tokens"] > 0 and seen["kv_mib"] > 0 and seen["snapshot_age_s"] >= 0
    table = cli("status", "--root", str(tmp_path / "out")).output
    assert "KV MiB" in table and "snapshot" in table
