"""`ghost-pipe plan`, `--dry-run` and `--set`: what a run will do and why, before it does anything."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from ghost_pipe.io.events import read_events
from ghost_pipe.model import get_config
from ghost_pipe.stages.registry import STAGE_NAMES
from tests.pipeline_support import BUILDING, cli, job_dict, write_job

JOB = job_dict("plan", BUILDING, decode={"max_frames": 5})


def _tree(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _stage_lines(output: str) -> dict[str, tuple[str, str]]:
    out = {}
    for line in output.splitlines():
        parts = line.split(None, 2)
        if line.startswith("  ") and len(parts) == 3 and parts[0] in STAGE_NAMES:
            out[parts[0]] = (parts[1], parts[2])
    return out


def test_plan_names_the_changed_parameter_and_writes_nothing(tmp_path):
    job = write_job(tmp_path / "plan.toml", JOB)
    root = tmp_path / "out"
    assert cli("run", str(job), "--root", str(root)).exit_code == 0
    before = _tree(root)
    result = cli("plan", str(job), "--root", str(root), "--calibrate", "0", "--no-spec",
                 "--set", "fuse.voxel_fraction=0.01")
    assert result.exit_code == 0, result.output
    stages = _stage_lines(result.output)
    assert stages["decode"] == ("skip", "up to date") and stages["stream"] == ("skip", "up to date")
    assert stages["fuse"] == ("run", "changed: fuse.voxel_fraction 0.00390625 -> 0.01")
    # The stage graph: the TSDF mesh and evaluate read the point maps (refine's reader), not fused.ply.
    assert stages["mesh"] == stages["evaluate"] == ("skip", "up to date")
    assert _tree(root) == before, "plan wrote into the run folder"
    kept = {name: (root / "plan" / name).read_bytes() for name in ("mesh.ply", "manifests/mesh.json",
                                                                 "manifests/evaluate.json")}
    fused = (root / "plan" / "fused.ply").read_bytes()
    # The run with the same override: the job.toml records it and events.jsonl the same reasons.
    assert cli("run", str(job), "--root", str(root), "--set", "fuse.voxel_fraction=0.01").exit_code == 0
    assert tomllib.loads((root / "plan" / "job.toml").read_text())["fuse"]["voxel_fraction"] == 0.01
    start = [e for e in read_events(root / "plan") if e["event"] == "job_start"][-1]
    reasons = {s["stage"]: (s["action"], s["reason"]) for s in start["plan"]}
    assert reasons["fuse"] == stages["fuse"] and reasons["stream"] == ("skip", "up to date")
    starts = [e["stage"] for e in read_events(root / "plan") if e["event"] == "stage_start"]
    assert starts[-1] == "fuse" and starts.count("stream") == starts.count("mesh") == starts.count("evaluate") == 1
    assert {name: (root / "plan" / name).read_bytes() for name in kept} == kept
    assert (root / "plan" / "fused.ply").read_bytes() != fused


def test_plan_of_a_new_eviction_run_budgets_memory_and_eta(tmp_path):
    job = write_job(tmp_path / "plan.toml", {**JOB, "stream": {"policy": "ghost", "budget": 3000}})
    result = cli("plan", str(job), "--root", str(tmp_path / "out"), "--calibrate", "3", "--no-spec")
    assert result.exit_code == 0, result.output
    assert not (tmp_path / "out").exists()
    stages = _stage_lines(result.output)
    assert all(action == "run" for action, _ in stages.values())
    cfg = get_config("tiny")
    line = next(l for l in result.output.splitlines() if l.startswith("KV cache:"))
    per_layer = [int(x) for x in line.split("per layer ")[1].split(", ")]
    assert len(per_layer) == cfg.depth and sum(per_layer) == 3000      # uniform split, remainder included
    memory = next(l for l in result.output.splitlines() if l.startswith("KV memory:"))
    kv = 3000 * 2 * cfg.embed_dim * 4                                   # K and V, float32
    full = 5 * cfg.tokens_per_frame(98, 126) * cfg.depth * 2 * cfg.embed_dim * 4
    assert f"{kv / 2**20:,.1f} MiB" in memory and f"{full / 2**20:,.1f} MiB after 5 frames" in memory
    assert "ETA: stream about" in result.output and "measured over 2 steps" in result.output
    assert "5 frames to decode at 126x98" in result.output
    # The stages that will run and do nothing say so (an image folder: no ground truth; 5 frames: no refine).
    assert stages["refine"][1].endswith("; it will do nothing: 5 frames, fewer than [refine] min_frames = 300")
    assert stages["evaluate"][1].endswith("; it will do nothing: the input (images) has no ground truth")
    assert "do nothing" not in stages["fuse"][1] + stages["track"][1]


def test_set_is_typed_and_checked_before_any_work(tmp_path):
    job = write_job(tmp_path / "plan.toml", JOB)
    root = tmp_path / "out"
    for args, needle in ((["--set", "stream.budget=abc"], "[stream] budget must be an integer, got 'abc'"),
                         (["--set", "stream.budgets=1"], "unknown key [stream] budgets"),
                         (["--set", "budget"], "expected SECTION.KEY=VALUE"),
                         (["--set", "stream.policy=lru", "--set", "stream.budget=10"], "policy 'lru' is unknown")):
        result = cli("run", str(job), "--root", str(root), *args)
        assert result.exit_code == 2, result.output
        last = result.output.strip().splitlines()[-1]
        assert last.startswith("Error: ") and needle in last and "--set" in last, last
        assert not root.exists()
    result = cli("run", str(job), "--root", str(root), "--max-frames", "3", "--set", "stream.policy=recent",
                 "--set", "stream.budget=2000", "--until", "stream")
    assert result.exit_code == 0, result.output
    spec = tomllib.loads((root / "plan" / "job.toml").read_text())
    assert spec["decode"]["max_frames"] == 3 and spec["stream"]["policy"] == "recent"
    assert json.loads((root / "plan" / "manifests" / "stream.json").read_text())["summary"]["frames"] == 3


def test_dry_run_prints_the_plan_and_runs_nothing(tmp_path):
    job = write_job(tmp_path / "plan.toml", JOB)
    for command in ("run", "submit"):
        result = cli(command, str(job), "--root", str(tmp_path / "out"), "--dry-run")
        assert result.exit_code == 0, result.output
        assert "stages:" in result.output and "resolved job.toml:" in result.output
        assert not (tmp_path / "out").exists()


def test_full_cache_that_cannot_fit_is_refused_before_the_stream_with_a_budget_that_fits(tmp_path):
    """[limits] memory_gb bounds a stage process on a CPU; the full cache of 5 tiny frames needs about
    0.45 MiB of KV, more than half of a 0.5 MiB limit: refused before the first frame, naming a budget."""
    from ghost_pipe.jobs.disk_space import kv_bytes_at_end
    from ghost_pipe.jobs.spec import load_job
    job = write_job(tmp_path / "plan.toml", {**JOB, "limits": {"memory_gb": 0.5 / 1024, "isolate": False}})
    spec = load_job(job)
    need = kv_bytes_at_end(spec, 98, 126, 5)
    assert need > 0.25 * 2**20
    result = cli("run", str(job), "--root", str(tmp_path / "out"))
    assert result.exit_code == 1, result.output
    line = result.output.strip().splitlines()[-1]
    fits = int(0.25 * 2**20 // (2 * get_config("tiny").embed_dim * 4))
    assert "failed in stream" in line and 'policy "full" would hold' in line and f"budget <= {fits:,}" in line, line
    assert not (tmp_path / "out" / "plan" / "stream").exists()


def test_forcing_a_stage_re_runs_the_stages_that_read_it(tmp_path):
    """--force refine: refine re-runs, and so do fuse, mesh and evaluate, which read it (their outputs go when
    it starts over); decode and stream are kept. --force fuse with a Poisson mesh: fuse and the mesh, which
    reads fused.ply; evaluate, which does not, is kept. The job ends with every output there."""
    job = write_job(tmp_path / "plan.toml", JOB)
    root = tmp_path / "out"
    assert cli("run", str(job), "--root", str(root)).exit_code == 0
    plan = _stage_lines(cli("plan", str(job), "--root", str(root), "--force", "refine", "--calibrate", "0",
                            "--no-spec").output)
    reads = ("run", "the refine stage it reads re-runs")
    # Refine (5 frames) and evaluate (an image folder) run and do nothing, and say so.
    assert plan == {"decode": ("skip", "up to date"), "stream": ("skip", "up to date"),
                    "track": ("skip", "up to date"),
                    "refine": ("run", "forced (--force); it will do nothing: 5 frames, fewer than [refine] "
                                      "min_frames = 300"),
                    "fuse": reads, "mesh": reads,
                    "evaluate": ("run", f"{reads[1]}; it will do nothing: the input (images) has no ground truth")}
    assert cli("run", str(job), "--root", str(root), "--force", "refine").exit_code == 0
    starts = [e["stage"] for e in read_events(root / "plan") if e["event"] == "stage_start"]
    assert starts[-4:] == ["refine", "fuse", "mesh", "evaluate"]

    poisson = ("--set", "mesh.method=poisson")
    assert cli("run", str(job), "--root", str(root), *poisson).exit_code == 0       # the mesh's method changed
    plan = _stage_lines(cli("plan", str(job), "--root", str(root), "--force", "fuse", "--calibrate", "0",
                            "--no-spec", *poisson).output)
    assert plan == {"decode": ("skip", "up to date"), "stream": ("skip", "up to date"),
                    "track": ("skip", "up to date"), "refine": ("skip", "up to date"), "fuse": ("run", "forced (--force)"),
                    "mesh": ("run", "the fuse stage it reads re-runs"), "evaluate": ("skip", "up to date")}
    assert cli("run", str(job), "--root", str(root), "--force", "fuse", *poisson).exit_code == 0
    starts = [e["stage"] for e in read_events(root / "plan") if e["event"] == "stage_start"]
    assert starts[-2:] == ["fuse", "mesh"] and starts.count("evaluate") == 2      # the first run, --force refine
    assert (root / "plan" / "mesh.ply").is_file() and json.loads((root / "plan" / "state.json").read_text())["state"] == "done"


def test_plan_answers_its_eta_from_the_last_stream_of_the_same_shape_on_this_machine(tmp_path, monkeypatch):
    """Without --calibrate no model is loaded: the ETA is the step time the last stream of the same shape
    recorded here (io/step_times.py), or, before any, an estimate from the FLOP count, labelled so."""
    from ghost_pipe.io import step_times
    monkeypatch.setenv("GHOST_PIPE_CACHE", str(tmp_path / "cache"))
    first = write_job(tmp_path / "first.toml", job_dict("first", BUILDING))            # 9 photographs
    result = cli("plan", str(first), "--root", str(tmp_path / "out"), "--no-spec")
    assert result.exit_code == 0, result.output
    eta = next(l for l in result.output.splitlines() if l.startswith("ETA:"))
    assert "ESTIMATE" in eta and "GFLOP a frame" in eta and "--calibrate 3" in eta
    assert cli("run", str(first), "--root", str(tmp_path / "out")).exit_code == 0
    lines = (tmp_path / "cache" / step_times.FILE).read_text().splitlines()
    record = json.loads(lines[-1])
    assert record["frames"] == 9 and record["preset"] == "tiny" and (record["height"], record["width"]) == (98, 126)
    # The recorded step time is the mean of the rows' step_ms (the Parquet column).
    import pyarrow.dataset as ds
    steps = ds.dataset(tmp_path / "out" / "first" / "stream" / "parts").to_table().column("step_ms").to_numpy()
    assert abs(record["seconds_per_frame"] - steps.mean() / 1000) <= 1e-3 * steps.mean() / 1000 + 1e-9
    second = write_job(tmp_path / "second.toml", job_dict("second", BUILDING))
    eta = next(l for l in cli("plan", str(second), "--root", str(tmp_path / "out"), "--no-spec").output.splitlines()
               if l.startswith("ETA:"))
    assert "recorded by a 9-frame stream of this shape on this machine" in eta
    assert f"{record['seconds_per_frame']:.3f} s a frame" in eta
    # Another shape (a budget) has no record: an estimate again.
    other = write_job(tmp_path / "other.toml", job_dict("other", BUILDING, stream={"policy": "ghost", "budget": 3000}))
    eta = next(l for l in cli("plan", str(other), "--root", str(tmp_path / "out"), "--no-spec").output.splitlines()
               if l.startswith("ETA:"))
    assert "ESTIMATE" in eta


def test_the_kv_prediction_counts_the_bytes_the_cache_keeps_on_each_device():
    """On CUDA the step autocasts and the cache keeps bf16 (2 bytes an element), as a CPU bf16 run does; a
    CPU fp32 run keeps float32. The bytes per element the attention layer actually caches, from the model."""
    import torch

    from ghost_pipe.jobs.plan import kv_element_size
    from ghost_pipe.jobs.spec import JobSpec
    from ghost_pipe.model import load_streamvggt

    assert kv_element_size(JobSpec({"model": {"dtype": "fp32"}}, "t"), "cuda:0") == 2
    assert kv_element_size(JobSpec({"model": {"dtype": "fp32"}}, "t"), "cpu") == 4
    bf16 = JobSpec({"model": {"dtype": "bf16"}}, "t")
    model = load_streamvggt(None, preset="tiny", dtype=torch.bfloat16)
    state = model.new_state()
    model.step(torch.rand(3, 56, 70), state)
    assert state.cache.layers[0].keys.element_size() == kv_element_size(bf16, "cpu") == 2
