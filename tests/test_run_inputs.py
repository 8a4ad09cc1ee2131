"""Jobs without a job file (jobs/inputs.py): `run INPUT`, `submit INPUT...` and `plan INPUT`, their names, the
built-in model as the default, and `ghost-pipe results` over the jobs they made."""

from __future__ import annotations

import csv
import io
import json
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from ghost_pipe.jobs.inputs import expand_inputs, input_specs, unique_names
from ghost_pipe.jobs.spec import JobSpecError

from pipeline_support import BUILDING, cli

# The tiny random model at 126 px, one thread, two-frame chunks (Poisson: TSDF may find no surface in a few
# random-weight frames): the machinery, quickly.
TINY = ("--set", "model.preset=tiny", "--set", "model.seed=1", "--set", "model.threads=1",
        "--set", "model.device=cpu", "--set", "decode.width=126", "--set", "stream.chunk_size=2",
        "--set", "mesh.method=poisson")


def write_video(path: Path, frames: int, seed: int) -> Path:
    """A short MJPG AVI of smooth random images (MJPG: every OpenCV build writes and reads it)."""
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (160, 120), interpolation=cv2.INTER_CUBIC)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for i in range(frames):
        writer.write(np.roll(base, 3 * i, axis=1))
    writer.release()
    return path


def test_a_folder_of_videos_is_one_input_per_video_and_a_pattern_its_matches(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    b = write_video(videos / "b.avi", 3, 0)
    a = write_video(videos / "a.avi", 3, 1)
    (videos / "notes.txt").write_text("not a video\n")
    assert expand_inputs([str(videos)]) == [a.resolve(), b.resolve()]                # sorted, videos only
    assert expand_inputs([str(videos / "*.avi"), str(a)]) == [a.resolve(), b.resolve()]   # each once
    assert expand_inputs([str(BUILDING)]) == [BUILDING.resolve()]                     # an image folder: itself
    with pytest.raises(JobSpecError, match="no such file"):
        expand_inputs([str(tmp_path / "missing.mp4")])
    with pytest.raises(JobSpecError, match="no file or folder matches"):
        expand_inputs([str(tmp_path / "*.mov")])


def test_names_come_from_the_inputs_are_unique_and_stable(tmp_path):
    for scene in ("chess", "fire"):
        (tmp_path / scene / "seq-01").mkdir(parents=True)
    (tmp_path / "IMG 0042 (1).MOV").write_bytes(b"")
    inputs = [tmp_path / "chess" / "seq-01", tmp_path / "fire" / "seq-01", tmp_path / "IMG 0042 (1).MOV"]
    root = tmp_path / "out"
    assert unique_names(inputs, root) == ["chess-seq-01", "fire-seq-01", "IMG-0042-1"]
    # A run folder of that name that holds another input: the name gets a tag of the input's path, the same
    # tag every time, so running the input again finds its own folder.
    (root / "IMG-0042-1").mkdir(parents=True)
    (root / "IMG-0042-1" / "unrelated.txt").write_text("x")
    tagged = unique_names(inputs[2:], root)
    assert tagged[0].startswith("IMG-0042-1-") and len(tagged[0]) == len("IMG-0042-1-") + 8
    assert unique_names(inputs[2:], root) == tagged


def test_without_a_model_chosen_the_job_is_the_built_in_demo_model(tmp_path):
    video = write_video(tmp_path / "walk.avi", 3, 0)
    (spec,) = input_specs([video], tmp_path / "out")
    assert spec.name == "walk"
    assert spec.data["model"]["preset"] == "demo" and spec.data["model"]["checkpoint"] == ""
    assert spec.data["decode"]["width"] == 126 and spec.data["stream"]["policy"] == "ghost"
    # Choosing a preset (or a checkpoint, or the oracle) leaves the job file's defaults.
    (tiny,) = input_specs([video], tmp_path / "out", overrides=("model.preset=tiny",))
    assert tiny.data["model"]["preset"] == "tiny" and tiny.data["decode"]["width"] == 518
    assert tiny.data["stream"]["policy"] == "full"
    with pytest.raises(JobSpecError, match="names one job"):
        input_specs([video, video], tmp_path / "out", name="x")


def test_a_template_gives_every_setting_but_the_input_and_the_name(tmp_path):
    template = tmp_path / "templates" / "t.toml"
    template.parent.mkdir()
    template.write_text('[job]\nname = "ignored"\nroot = "../runs"\n[input]\npath = "nowhere"\n'
                        '[model]\npreset = "tiny"\n[stream]\nchunk_size = 3\n')
    video = write_video(tmp_path / "v.avi", 3, 0)
    (spec,) = input_specs([video], None, template=template, overrides=("stream.chunk_size=5",))
    assert (spec.name, spec.data["input"]["path"]) == ("v", str(video.resolve()))
    assert spec.data["stream"]["chunk_size"] == 5 and spec.data["model"]["preset"] == "tiny"
    assert spec.data["job"]["root"] == str((tmp_path / "runs").resolve())


@pytest.mark.slow     # 15-50 s on two cores; CI runs it in its slow pass
def test_a_folder_of_three_videos_submitted_in_one_command_runs_with_one_worker(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    frames = {"alpha": 3, "beta": 4, "gamma": 5}
    for i, (name, n) in enumerate(frames.items()):
        write_video(videos / f"{name}.avi", n, i)
    root = tmp_path / "out"
    done = cli("submit", str(videos), "--root", str(root), *TINY)
    assert done.exit_code == 0, done.output
    assert [line.split()[1] for line in done.output.splitlines() if line.startswith("queued")] == list(frames)
    queued = json.loads(cli("status", "--json", "--root", str(root)).output)
    assert [(r["job"], r["state"]) for r in queued] == [(n, "queued") for n in frames]
    work = cli("worker", "--root", str(root))
    assert work.exit_code == 0, work.output
    assert "3 done, 0 failed" in work.output
    finished = {r["job"]: r for r in json.loads(cli("status", "--json", "--root", str(root)).output)}
    assert {n: (r["state"], r["frames_done"]) for n, r in finished.items()} == {n: ("done", f) for n, f in frames.items()}
    for name in frames:
        job = tomllib.loads((root / name / "job.toml").read_text())
        assert job["input"]["path"] == str((videos / f"{name}.avi").resolve())
        assert job["model"]["preset"] == "tiny"
    # The results across them: CSV and Parquet agree with what each run wrote.
    as_csv = cli("results", "--root", str(root), "--format", "csv")
    assert as_csv.exit_code == 0, as_csv.output
    rows = list(csv.DictReader(io.StringIO(as_csv.output)))
    assert [(r["job"], r["state"], int(r["frames"])) for r in rows] == [(n, "done", f) for n, f in frames.items()]
    for r in rows:
        assert Path(r["fused_ply"]).is_file() and float(r["kv_peak_mib"]) > 0 and float(r["wall_s"]) > 0
        assert r["acc_m"] == ""                                   # a video has no ground truth
    out = tmp_path / "results.parquet"
    assert cli("results", "--root", str(root), "--format", "parquet", "--out", str(out)).exit_code == 0
    table = pq.read_table(out)
    assert table.column("frames").to_pylist() == list(frames.values())
    assert b"description" in table.schema.field("kv_peak_mib").metadata
    text = cli("results", "beta", "--root", str(root))
    assert text.exit_code == 0 and "beta" in text.output and "alpha" not in text.output


def test_a_dataset_sequence_as_the_input_has_its_metrics_in_the_results(tmp_path, monkeypatch):
    """A 7-Scenes-layout sequence named on the command line (its kind found from its layout) with the oracle
    predictor: the results row carries what metrics.json holds, where the input has ground truth, and names
    its files by absolute paths though the root was given relative to the working directory."""
    from ghost_pipe.datasets.synthetic import write_scene
    write_scene(tmp_path / "scene", 8, seed=3, width=168, height=126, gt_stride=4)
    monkeypatch.chdir(tmp_path)
    root = Path("out")
    done = cli("run", str(tmp_path / "scene" / "seq-01"), "--root", str(root), "--set", 'model.predictor="oracle"',
               "--set", "decode.width=126", "--set", "stream.chunk_size=4", "--set", 'mesh.method="none"',
               "--set", "fuse.conf_percentile=0.0", "--set", "evaluate.max_frames=4")
    assert done.exit_code == 0, done.output
    metrics = json.loads((root / "seq-01" / "metrics.json").read_text())
    (row,) = csv.DictReader(io.StringIO(cli("results", "--root", str(root), "--format", "csv").output))
    assert (row["job"], row["state"], row["frames"]) == ("seq-01", "done", "8")
    expected = {"acc_m": metrics["reconstruction"]["acc"], "comp_m": metrics["reconstruction"]["comp"],
                "nc": metrics["reconstruction"]["nc"], "abs_rel": metrics["depth"]["abs_rel"],
                "ate_m": metrics["trajectory"]["ate_rmse"]}
    assert {k: float(row[k]) for k in expected} == expected
    assert row["metrics_json"] == str((tmp_path / "out" / "seq-01" / "metrics.json").resolve())
    assert row["mesh_ply"] == ""


def test_run_an_input_directly_then_again_resumes_the_same_folder(tmp_path):
    root = tmp_path / "out"
    first = cli("run", str(BUILDING), "--root", str(root), "--until", "stream", "--max-frames", "4", *TINY)
    assert first.exit_code == 0, first.output
    assert (root / "example_building" / "job.toml").is_file()
    again = cli("run", str(BUILDING), "--root", str(root), "--until", "stream", "--max-frames", "4", *TINY)
    assert again.exit_code == 0, again.output
    assert "stream: up to date, skipped" in again.output, again.output


def test_input_errors_are_one_line(tmp_path):
    missing = cli("run", str(tmp_path / "gone.mp4"))
    assert missing.exit_code == 2 and "Traceback" not in missing.output
    assert "gone.mp4: no such file or folder" in missing.output.strip().splitlines()[-1]
    template = cli("run", str(BUILDING), "--job", str(tmp_path / "none.toml"))
    assert template.exit_code == 2 and "no such job file" in template.output
    both = cli("run", str(tmp_path / "a.toml"), "--job", str(tmp_path / "none.toml"))
    assert both.exit_code == 2 and "--job" in both.output


def test_a_folder_with_one_corrupt_video_runs_the_others_and_exits_3(tmp_path):
    """One unreadable video in a folder of three: the other two run to the end, the command names the bad one
    and exits 3 (some finished, some failed; docs/operations.md), not 2 ("nothing ran")."""
    videos = tmp_path / "videos"
    videos.mkdir()
    write_video(videos / "alpha.avi", 3, 0)
    (videos / "broken.avi").write_bytes(b"RIFF" + bytes(range(256)) * 40)     # a header and no frames
    write_video(videos / "gamma.avi", 3, 2)
    root = tmp_path / "out"
    result = cli("run", str(videos), "--root", str(root), "--no-progress", *TINY)
    assert result.exit_code == 3, result.output
    assert result.output.strip().splitlines()[-1] == ("Error: 1 of 3 jobs failed: broken (`ghost-pipe status` says "
                                                      "why)")
    states = {r["job"]: r["state"] for r in json.loads(cli("status", "--json", "--root", str(root)).output)}
    assert states["alpha"] == states["gamma"] == "done" and states.get("broken") != "done"
