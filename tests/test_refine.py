"""The refine stage on exact geometry: the oracle streams a synthetic room with a seeded drift, refine closes the
loops its path makes. How the issue proves it (issue 27): ATE after refine at most 1/5 of before, the fused
cloud within 1.5x of the drift-free oracle's Acc and Comp, a forced false loop rejected and harmless, kill -9
during refine then resume byte-identical, refine disabled leaving the later stages as they were."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.pipeline_support import (assert_same_outputs, cli_subprocess, job_dict, oracle_scene_job, run_job_data,
                                    uninterrupted_run, write_job)

DRIFT = {"drift_rotation_deg": 2.0, "drift_translation": 0.02, "drift_scale": 0.02, "drift_seed": 1}
SIZE = (84, 64)


def _job(name: str, scene: Path, **sections) -> dict:
    return oracle_scene_job(name, scene, SIZE[0], 128, **sections)


def _run(tmp: Path, data: dict) -> Path:
    return run_job_data(tmp, data)


def _fused_errors(run_dir: Path, scene: Path) -> tuple[float, float]:
    """Acc and Comp (metres) of fused.ply against the scene's GT cloud, after EVALUATION.md's last step:
    point-to-point ICP from the identity (with scale, threshold 0.1 m). The cloud is in frame 0's camera,
    which the oracle's world and refine's gauge share, in GT units; ICP takes out what no loop can observe
    (the first lap's drift as a whole)."""
    import open3d as o3d
    from scipy.spatial import cKDTree
    read = lambda p: o3d.t.io.read_point_cloud(str(p)).point.positions.numpy().astype(np.float64)  # noqa: E731
    gt = read(scene / "seq-01" / "gt_cloud.ply")
    first = np.loadtxt(scene / "seq-01" / "frame-000000.pose.txt")
    pts = read(run_dir / "fused.ply") @ first[:3, :3].T + first[:3, 3]
    reg = o3d.pipelines.registration.registration_icp(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(gt)), 0.1, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True))
    pts = pts @ reg.transformation[:3, :3].T + reg.transformation[:3, 3]
    return float(cKDTree(gt).query(pts)[0].mean()), float(cKDTree(pts).query(gt)[0].mean())


def _false_pairs(scene: Path, count: int = 2) -> list[tuple[int, int]]:
    """Keyframe pairs >= 150 frames apart whose GT cameras are > 1 m apart and look > 90 degrees away from each
    other: they do not see the same place."""
    poses = [np.loadtxt(scene / "seq-01" / f"frame-{i:06d}.pose.txt") for i in range(0, 640, 10)]
    pairs = []
    for a in range(len(poses)):
        for b in range(a + 15, len(poses)):
            far = np.linalg.norm(poses[a][:3, 3] - poses[b][:3, 3]) > 1.0
            away = poses[a][:3, 2] @ poses[b][:3, 2] < 0
            if far and away and all(abs(10 * a - i) > 60 for i, _ in pairs):
                pairs.append((10 * a, 10 * b))
                break
        if len(pairs) == count:
            return pairs
    raise AssertionError("the scene has no false pairs")


@pytest.fixture(scope="module")
def loop_scene(tmp_path_factory) -> Path:
    """640 frames of a room whose camera path comes back to its start after about 390 frames (seed 3)."""
    from ghost_pipe.datasets.synthetic import write_scene
    root = tmp_path_factory.mktemp("loop") / "scene"
    write_scene(root, 640, seed=3, width=SIZE[0], height=SIZE[1], gt_stride=4)
    return root


@pytest.mark.slow
def test_refine_closes_a_drifting_loop_and_rejects_a_false_one(loop_scene, tmp_path):
    """~2.5 minutes on two shared cores: three 640-frame runs."""
    clean = _run(tmp_path, _job("clean", loop_scene, refine={"enabled": False}))
    drifted = _run(tmp_path, _job("drifted", loop_scene, oracle=DRIFT))
    metrics = json.loads((drifted / "metrics.json").read_text())
    before, after = metrics["trajectory_before_refine"]["ate_rmse"], metrics["trajectory"]["ate_rmse"]
    assert after <= before / 5, (before, after)
    loops = pq.read_table(drifted / "refine" / "loops.parquet").to_pylist()
    accepted = [lp for lp in loops if lp["accepted"]]
    assert len(accepted) >= 3 and all(lp["match_frame"] - lp["query_frame"] >= 150 for lp in accepted)
    acc, comp = _fused_errors(drifted, loop_scene)
    acc0, comp0 = _fused_errors(clean, loop_scene)
    assert acc <= 1.5 * acc0 and comp <= 1.5 * comp0, (acc, comp, acc0, comp0)

    pairs = _false_pairs(loop_scene)
    forced = _run(tmp_path, _job("forced", loop_scene, oracle=DRIFT,
                                 refine={"forced_pairs": ",".join(f"{a}-{b}" for a, b in pairs)}))
    rows = pq.read_table(forced / "refine" / "loops.parquet").to_pylist()
    tried = [r for r in rows if r["forced"]]
    assert [(r["query_frame"], r["match_frame"]) for r in tried] == pairs
    assert all(not r["accepted"] and "not the same place" in r["reason"] for r in tried), tried
    # Rejected, so no worse: the same corrections, the same cloud.
    corrections = [np.load(run / "refine" / "corrections.npy") for run in (forced, drifted)]
    assert np.array_equal(*corrections)
    assert (forced / "fused.ply").read_bytes() == (drifted / "fused.ply").read_bytes()


# A short drifting run on which refine does work: loops forced by a low similarity and a short exclusion.
SHORT = {"min_frames": 20, "keyframe_interval": 4, "exclusion_frames": 16, "similarity": -1.0, "max_loops": 3,
         "suppression_frames": 0, "window": 3}


@pytest.fixture(scope="module")
def short_scene(tmp_path_factory) -> Path:
    from ghost_pipe.datasets.synthetic import write_scene
    root = tmp_path_factory.mktemp("short") / "scene"
    write_scene(root, 40, seed=3, width=SIZE[0], height=SIZE[1], gt_stride=4)
    return root


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_kill_during_refine_then_resume_is_byte_identical(short_scene, tmp_path):
    data = _job("killed", short_scene, oracle=DRIFT, refine=SHORT, stream={"chunk_size": 16},
                mesh={"method": "tsdf", "voxel_size": 0.03, "weight_threshold": 1.0})
    reference = uninterrupted_run(tmp_path / "reference", data)
    assert (reference / "refine" / "corrections.npy").is_file()
    assert len(pq.read_table(reference / "refine" / "loops.parquet")) == 3
    root = tmp_path / "out"
    job = write_job(tmp_path / "killed.toml", data)
    result = cli_subprocess("run", str(job), "--root", str(root), env={"GHOST_PIPE_FAULT": "refine_loop:2"})
    assert result.returncode == -9, result.stderr
    run_dir = root / "killed"
    assert not (run_dir / "refine").exists() and not (run_dir / "manifests" / "refine.json").exists()
    done = cli_subprocess("resume", "killed", "--root", str(root))
    assert done.returncode == 0, done.stderr
    assert not [p for p in run_dir.rglob("*") if ".tmp-" in p.name]
    assert_same_outputs(run_dir, reference)
    for name in ("corrections.npy", "cam_from_world.npy", "frames.parquet", "loops.parquet", "refine.json"):
        assert (run_dir / "refine" / name).read_bytes() == (reference / "refine" / name).read_bytes(), name


def test_refine_disabled_or_short_writes_nothing_and_later_stages_read_the_stream(short_scene, tmp_path):
    """enabled = false (and a run shorter than min_frames) leaves no refine/ folder; the later stages then read
    the stream as they did before refine existed (refine_outputs hands the stream's arrays through)."""
    mesh = {"method": "tsdf", "voxel_size": 0.03, "weight_threshold": 1.0}
    off = _run(tmp_path, _job("off", short_scene, oracle=DRIFT, refine={**SHORT, "enabled": False}, mesh=mesh))
    short = _run(tmp_path, _job("short", short_scene, oracle=DRIFT, refine={**SHORT, "min_frames": 41}, mesh=mesh))
    on = _run(tmp_path, _job("on", short_scene, oracle=DRIFT, refine=SHORT, mesh=mesh))
    assert not (off / "refine").exists() and not (short / "refine").exists()
    manifest = json.loads((off / "manifests" / "refine.json").read_text())
    assert manifest["summary"]["skipped"] == "[refine] enabled = false" and manifest["outputs"] == {}
    metrics = json.loads((off / "metrics.json").read_text())
    assert "trajectory" in metrics and "trajectory_before_refine" not in metrics
    for name in ("fused.ply", "mesh.ply"):
        assert (off / name).read_bytes() == (short / name).read_bytes()
        assert (on / name).read_bytes() != (off / name).read_bytes()
    assert "trajectory_before_refine" in json.loads((on / "metrics.json").read_text())
    # Without refine/, the one reader hands over the stream's own arrays, untouched.
    from ghost_pipe.stages import refine_outputs, stream_outputs
    for plain, read in zip(stream_outputs.iter_frames(off), refine_outputs.iter_frames(off)):
        assert all(read.arrays[k] is plain.arrays[k] or np.array_equal(read.arrays[k], plain.arrays[k])
                   for k in plain.arrays)
    table = stream_outputs.read_stream_table(off)
    cams = refine_outputs.cameras(off, table)
    assert np.array_equal(cams[1], np.asarray(table.column("world_from_cam").to_pylist()).reshape(-1, 4, 4))


def test_refined_reader_moves_points_cameras_and_depth_consistently(short_scene, tmp_path):
    """Through refine_outputs, a frame's depth unprojected with its refined camera gives its refined points."""
    from ghost_pipe.stages import refine_outputs
    run_dir = _run(tmp_path, _job("reader", short_scene, oracle=DRIFT, refine=SHORT))
    refinement = refine_outputs.load(run_dir)
    assert refinement is not None and len(refinement.corrections) == 40
    for frame in refine_outputs.iter_frames(run_dir, frames=[0, 17, 39]):
        from_depth, _ = frame.world_points("depth")
        points, _ = frame.world_points("points")
        ok = np.isfinite(points).all(1)
        assert np.allclose(from_depth[ok], points[ok], atol=1e-4)
        assert np.allclose(frame.arrays["cam_from_world"][:3, :3] @ frame.arrays["cam_from_world"][:3, :3].T,
                           np.eye(3), atol=1e-12)
    assert math.isclose(refinement.scale(0), 1.0, abs_tol=1e-6)
    # The report's trajectory: the refined path, the camera head's beside it, every loop drawn and counted.
    from ghost_pipe.report.data import load_run
    from ghost_pipe.report.geometry import trajectory
    loops = refine_outputs.read_loops(run_dir)
    plot = trajectory(load_run(run_dir))
    accepted = sum(lp["accepted"] for lp in loops)
    assert f"{accepted} loops accepted" in plot.caption and f"{len(loops) - accepted} rejected" in plot.caption
    labels = {line.get_label() for ax in plot.figure.axes for line in ax.get_lines()}
    assert "camera head" in labels and ("loop accepted" in labels or "loop rejected" in labels)
    # The report's summary says what refine did: the loops counted as loops.parquet has them, the ATE before
    # and after as metrics.json has them.
    from ghost_pipe.report.html import _summary
    run = load_run(run_dir)
    outcome = dict(_summary(run))["refine"]
    assert outcome.startswith(f"{len(loops)} loop candidates: {accepted} accepted"), outcome
    if len(loops) > accepted:
        assert f", {len(loops) - accepted} rejected (" in outcome
    before, after = run.metrics["trajectory_before_refine"], run.metrics["trajectory"]
    assert f"ATE {before['ate_rmse']:.4f} -> {after['ate_rmse']:.4f} m" in outcome
    # Every trajectory table of the report has its units (the before-refine one had none).
    import re
    from ghost_pipe.report.html import _metrics
    groups = [g for g in run.metrics if g.startswith("trajectory")]
    assert "trajectory_before_refine" in groups
    assert len(re.findall(r"<tr><th>ate_rmse</th><td[^>]*>[^<]*</td><td>m</td>", _metrics(run))) == len(groups)
    # The graph it optimised is on disk: its keyframes those of refine/frames.parquet, one odometry edge between
    # consecutive ones and one loop edge per accepted loop; optimised again from the file alone (no window
    # runs), it gives the nodes the stage wrote.
    import pyarrow.parquet as pq
    from ghost_pipe.stages.pose_graph import optimise, read_graph
    data = json.loads((run_dir / "refine" / "pose_graph.json").read_text())
    keyframes, initial, edges, iterations = read_graph(data)
    frames = pq.read_table(run_dir / "refine" / "frames.parquet").to_pydict()
    assert keyframes == [f for f, k in zip(frames["frame_index"], frames["keyframe"]) if k]
    kinds = [e["kind"] for e in data["edges"]]
    assert kinds == ["odometry"] * (len(keyframes) - 1) + ["loop"] * accepted
    assert all(e["kernel"] == {"name": "huber", "k": 1.345} for e in data["edges"] if e["kind"] == "loop")
    again, record = optimise(initial, edges, iterations)
    np.testing.assert_allclose(again, np.array([n["optimised"] for n in data["nodes"]]), atol=1e-9)
    assert record["error_final"] == pytest.approx(data["optimiser"]["error_final"], rel=1e-9, abs=1e-12)


def test_refine_with_the_model_runs_fresh_windows_and_records_its_verdicts(tmp_path):
    """The model path: descriptors from the tiny model's own tokens, fresh window runs from an empty state; with
    random weights the loops are whatever they are, but each is measured and judged, and the outputs are whole."""
    from tests.pipeline_support import BUILDING
    from ghost_pipe.stages.stream_outputs import read_descriptors
    data = job_dict("model", BUILDING, decode={"max_frames": 9}, stream={"chunk_size": 6},
                    refine={"min_frames": 8, "keyframe_interval": 2, "exclusion_frames": 6, "similarity": -1.0,
                            "max_loops": 2, "suppression_frames": 0, "window": 2, "window_step": 1})
    run_dir = _run(tmp_path, data)
    descriptors = read_descriptors(run_dir)
    assert descriptors.shape == (9, 128) and np.allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)
    loops = pq.read_table(run_dir / "refine" / "loops.parquet").to_pylist()
    assert len(loops) == 2 and all(lp["reason"] for lp in loops)
    assert all(len(lp["window_frames"]) >= 3 for lp in loops)      # two frames a side, clipped at frame 0
    cams = np.load(run_dir / "refine" / "cam_from_world.npy")
    assert cams.shape == (9, 4, 4) and np.isfinite(cams).all()
    summary = json.loads((run_dir / "manifests" / "refine.json").read_text())["summary"]
    assert summary["window_steps"] == sum(len(lp["window_frames"]) for lp in loops) and summary["candidates"] == 2
