"""`ghost-pipe demo` end to end with a small frame count: every output is there and readable, and the summary
names the model: the built-in demo model trained on synthetic rooms, for demos and tests."""

from __future__ import annotations

import json
import re
import tomllib

import numpy as np
import open3d as o3d
import pyarrow.dataset as ds
import pytest
from click.testing import CliRunner

from ghost_pipe.cli import main
from ghost_pipe.model import get_config


@pytest.mark.slow     # 15-50 s on two cores; CI runs it in its slow pass
def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--out", str(out), "--frames", "16", "--width", "126",
                                       "--no-progress"])
    assert result.exit_code == 0, result.output
    text = result.output
    assert "demo: the built-in" in text and "trained on synthetic rooms" in text and "MODEL_CARD.md" in text
    assert "FIXED RANDOM" not in text and "its geometry means nothing" not in text
    run = out / "demo"
    for name in ("job.toml", "fused.ply", "mesh.ply", "metrics.json", "events.jsonl", "frames/frames.parquet"):
        assert (run / name).is_file(), name
    assert (out / "scene" / "video.mp4").stat().st_size > 0
    cloud = o3d.io.read_point_cloud(str(run / "fused.ply"))
    assert len(cloud.points) > 0 and cloud.has_colors()
    mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
    assert len(mesh.triangles) > 0
    table = ds.dataset(run / "stream" / "parts").to_table()
    assert table.num_rows == 16
    tokens = np.array(table.column("kv_tokens").to_pylist())
    # GHOST at 12 frames per layer: the global cache stops growing at frame 12 although 16 frames were streamed.
    per_frame = 5 + 18 * 14                    # 126 x 98 input: 18 x 14 patches of 7 pixels
    layers = get_config("demo").depth
    assert tokens[-1] == tokens[12] == 12 * per_frame * layers and tokens[5] == 6 * per_frame * layers
    assert tomllib.loads((run / "job.toml").read_text())["mesh"]["method"] == "tsdf"     # a trained model: TSDF
    metrics = json.loads((run / "metrics.json").read_text())
    assert {"acc", "comp", "nc"} <= set(metrics["reconstruction"])
    assert f"Acc {metrics['reconstruction']['acc']:.4f}" in text
    assert "full cache would hold" in text



@pytest.mark.slow     # 15-50 s on two cores; CI runs it in its slow pass
def test_demo_names_the_weights_a_set_override_gave_it(tmp_path):
    """`--set model.checkpoint=FILE` runs FILE's weights: the summary says so, not "the built-in" model."""
    from ghost_pipe.model.builtin import builtin_weights
    weights = builtin_weights("demo")
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--out", str(out), "--frames", "6", "--no-progress",
                                       "--set", f"model.checkpoint={weights}"])
    assert result.exit_code == 0, result.output
    (line,) = [line for line in result.output.splitlines() if line.startswith("model ")]
    assert line == f"model     demo from {weights}", line
    assert "the built-in" not in result.output
    assert json.loads((out / "demo" / "demo_summary.json").read_text())["trained"] is True
    # demo.toml, which says how to re-run the demo, carries the override: re-running it finds every stage up
    # to date (without it, the stream would run again on the built-in weights).
    job_file = out / "demo.toml"
    assert tomllib.loads(job_file.read_text())["model"]["checkpoint"] == str(weights)
    again = CliRunner().invoke(main, ["run", str(job_file), "--root", str(out), "--no-progress"])
    assert again.exit_code == 0, again.output
    assert "stream: up to date, skipped" in again.output and "running" not in again.output, again.output


def test_demo_with_the_oracle_says_the_oracle_ran_and_no_kv_cache(tmp_path):
    """`--set model.predictor=oracle` (with the full policy its spec requires): the summary names the oracle,
    not the built-in model, gives its rate as the oracle's, and has no KV memory comparison (an oracle holds 0
    bytes, so the ratio was 0 against millions); the report it draws warns of nothing."""
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--out", str(out), "--frames", "6", "--no-progress",
                                       "--set", "model.predictor=oracle", "--set", "stream.policy=full"])
    assert result.exit_code == 0, result.output
    summary = result.output.split("\n\n")[-1].splitlines()
    assert summary[0] == ("model     oracle: the input's ground truth (depth and cameras, in metres) through the "
                          "same stages; no model ran")
    assert re.fullmatch(r"frames    6 at 126x98: oracle \d+\.\d\d frames/s, whole pipeline \d+\.\d\d frames/s "
                        r"\(\d+ s\)", summary[1]), summary[1]
    assert summary[2] == "KV cache  none: the oracle runs no model, so nothing is cached"
    # The oracle's cameras are the ground truth, so the track stage keeps them (its alignment only agrees).
    assert summary[3].startswith("cameras   the camera head's (auto: "), summary[3]
    assert summary[4] == "refine    skipped: 6 frames, fewer than [refine] min_frames = 300"
    assert summary[5].startswith("metrics   Acc 0.0000  Comp 0.0000") and summary[5].endswith(
        "  (the input's ground truth: a check of the stages after the model)")
    assert [line[:10] for line in summary[6:]] == ["outputs   ", "report    "]
    text = result.output
    assert "built-in" not in text and "MiB" not in text and "warning" not in text
    saved = json.loads((out / "demo" / "demo_summary.json").read_text())
    assert saved["predictor"] == "oracle" and saved["trained"] is None and saved["kv_bytes_full_cache"] is None

# How far each pinned figure may move on another CPU. The built-in model is very sensitive to its input: flipping
# 1 of 256 levels in 2 % of the demo's pixels moved its point maps by up to 0.85 (its depth by 2 %) and Acc by
# 2.6 %; another CPU's rounding (AVX-512 against AVX2, other BLAS blocking) is such a perturbation, and it has
# moved Acc by up to 4 % from the card. What aggregates depth over every pixel (AbsRel), rotations over 64
# frames (RRE) or eviction choices over every layer (the retention profile) moves far less. Measured on one
# AMD EPYC: tests/benchmarks/README.md, "The demo's figures under perturbation". The retention profile moves
# more between machines than under those perturbations (another AMD EPYC: mean age +2.7 %, recent share -18.7 %)
# and far less than when the scoring breaks (GHOST keeping its lowest-scored tokens: +128 % and -62 %).
# The rotation error is the track stage's cameras' since issue 40 (1.49 deg, not the head's 71): three
# perturbations moved it by -2 % to +6.6 % (its alignments see the perturbed depth), hence 15 %; Acc and
# Comp moved under 2 %.
TOLERANCE = {"abs_rel": 0.03, "rre_deg": 0.15, "nc": 0.05, "acc": 0.08, "comp": 0.08,
             "retained_mean_age_frames": 0.10, "retained_recent_share": 0.30}


def fused_cloud_a_second_way(run_dir) -> tuple[np.ndarray, float]:
    """fused.ply as the fuse stage's contract defines it (FuseParams' comments), computed independently of
    its code: per frame, the points (with the track stage's cameras, `source = "auto"` means the depth map
    unprojected with the self-calibrated K in the tracked camera, the depth scaled by the frame's Sim(3)
    correction; else the point head's points) whose confidence is at least the frame's 20th percentile; voxels
    of voxel_fraction x the median of the frames' median depths on the grid floor(x / voxel); one point per
    occupied voxel, the mean of its points. Returns the voxel means [V, 3] and the voxel size."""
    from ghost_pipe.stages.stream_outputs import iter_frames, read_stream_table
    job = tomllib.loads((run_dir / "job.toml").read_text())["fuse"]
    assert job.get("conf_filter", "percentile") == "percentile"
    tracked = (run_dir / "track" / "corrections.npy").is_file()
    depth_source = job.get("source", "auto") == "depth" or (job.get("source", "auto") == "auto" and tracked)
    percentile = job.get("conf_percentile", 20.0)
    voxel = job["voxel_fraction"] * float(np.median(read_stream_table(run_dir, ["depth_median"])
                                                    .column("depth_median").to_numpy()))
    if depth_source:
        K = np.array(json.loads((run_dir / "track" / "track.json").read_text())["intrinsics"]["K"])
        corrections = np.load(run_dir / "track" / "corrections.npy")
        cameras = np.load(run_dir / "track" / "cam_from_world.npy")
    kept = []
    for frame in iter_frames(run_dir, ("points", "points_conf", "depth", "depth_conf")):
        t = frame.frame_index
        if depth_source:
            scale = float(np.cbrt(np.linalg.det(corrections[t][:3, :3])))
            # Stored as the reader hands it on: scaled in float64, kept in float32 (the maps' dtype).
            depth = (np.asarray(frame.arrays["depth"], np.float64) * scale).astype(np.float32).astype(np.float64)
            v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]].astype(np.float64)
            cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
            R, tr = cameras[t][:3, :3], cameras[t][:3, 3]
            points = ((cam.reshape(-1, 3) - tr) @ R)
            conf = np.asarray(frame.arrays["depth_conf"], np.float64).reshape(-1)
        else:
            points = np.asarray(frame.arrays["points"], np.float64).reshape(-1, 3)
            conf = np.asarray(frame.arrays["points_conf"], np.float64).reshape(-1)
        keep = (conf >= np.percentile(conf, percentile)) & np.isfinite(points).all(axis=1)
        kept.append(points[keep])
    points = np.concatenate(kept)
    _, inverse, counts = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_inverse=True,
                                   return_counts=True)
    means = np.stack([np.bincount(inverse.ravel(), weights=points[:, j]) for j in range(3)], axis=1)
    return means / counts[:, None], voxel


@pytest.mark.slow        # the whole 240-frame demo: about 1.5 minutes on two cores (CI's slow run)
def test_default_demo_reproduces_the_model_cards_figures(tmp_path):
    """The README's first command, as shipped (240 frames, built-in weights), checked where a regression would
    show on any x86-64 CPU: its metrics and its eviction's retention profile against the model card (measured
    by tests/benchmarks/ship_demo_model.py) within what another CPU's rounding moves them (TOLERANCE), the KV
    memory exactly, and the fused cloud against the same cloud computed a second way (exact on any CPU). None
    of it reads the cameras' focal lengths, which this model drives to infinity on some CPUs and not on others
    (frames ~146-155: a field of view that collapses to 0)."""
    from scipy.spatial import cKDTree

    from ghost_pipe.experiments.demo import run_demo
    from ghost_pipe.model.builtin import builtin_card

    card = json.loads(builtin_card("demo").read_text())
    pinned = next(s for s in card["sections"] if s["key"] == "demo")["figures"]
    result = run_demo(tmp_path / "demo", show_progress=False)
    metrics = json.loads((result.run_dir / "metrics.json").read_text())
    retention = result.summary["retention"]
    got = {"acc": metrics["reconstruction"]["acc"], "comp": metrics["reconstruction"]["comp"],
           "nc": metrics["reconstruction"]["nc"], "abs_rel": metrics["depth"]["abs_rel"],
           "rre_deg": metrics["pose"]["rre_deg"], "retained_mean_age_frames": retention["mean_age_frames"],
           "retained_recent_share": retention["recent_share"]}
    assert result.summary["frames"] == pinned["frames"] == 240
    off = {k: f"{v:.4g} against the card's {pinned[k]:.4g} (tolerance {TOLERANCE[k]:.0%})"
           for k, v in got.items() if v != pytest.approx(pinned[k], rel=TOLERANCE[k])}
    assert not off, off
    assert result.summary["kv_bytes_peak"] == pinned["kv_bytes_peak"]
    # Where this CPU's rounding collapses a field of view, the warning names the built-in model as the cause.
    events = [json.loads(line) for line in (result.run_dir / "events.jsonl").read_text().splitlines()]
    for event in (e for e in events if e["event"] == "unusable_cameras"):
        assert event["cause"].startswith("the built-in demo model's field of view"), event

    cloud = o3d.io.read_point_cloud(str(result.run_dir / "fused.ply"))
    fused = np.asarray(cloud.points, dtype=np.float64)
    expected, voxel = fused_cloud_a_second_way(result.run_dir)
    assert len(fused) == len(expected)
    distance, _ = cKDTree(fused).query(expected)
    # float32 in the file; the two sums differ only in order.
    assert distance.max() <= 1e-5 * max(1.0, float(np.abs(expected).max())), distance.max() / voxel
