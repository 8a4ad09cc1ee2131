"""The track stage (issue 40): cameras from the model's depth and the frames' intensity.

Closed-form ends first (a synthetic room's exact depth: the motion odometry finds is the GT relative pose, the
depth ratio a known scale, the self-calibrated focal the renderer's), then the stage in the pipeline on the
oracle (the scene's ground truth in the model's place): an exact camera head is kept (tracking must not make
it worse), a noisy one is replaced by the tracked cameras (and the self-calibrated focal), frames without texture fall back to the head and
are named, and a kill -9 during the stage resumes to the same bytes.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from ghost_pipe.stages import rgbd_alignment, self_calibration
from ghost_pipe.stages.track import TrackParams, decide_source
from tests.pipeline_support import (assert_same_outputs, cli, oracle_scene_job, run_job_data, uninterrupted_run,
                                    write_job)

SIZE = (126, 98)
NOISE = {"head_noise_rotation_deg": 2.0, "head_noise_translation": 0.02, "drift_seed": 2}


def _frame(seq: Path, i: int, index: int | None = None, depth_scale: float = 1.0) -> rgbd_alignment.AlignFrame:
    rgb = cv2.cvtColor(cv2.imread(str(seq / f"frame-{i:06d}.color.png")), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(seq / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth = np.where(depth == 65535, 0.0, depth / 1000.0).astype(np.float32) * depth_scale
    return rgbd_alignment.align_frame(i if index is None else index, rgb, depth, np.ones_like(depth), 0.0)


def _pose(seq: Path, i: int) -> np.ndarray:
    return np.loadtxt(seq / f"frame-{i:06d}.pose.txt")       # camera-to-world


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    from ghost_pipe.datasets.synthetic import write_scene
    root = tmp_path_factory.mktemp("track") / "scene"
    write_scene(root, 48, seed=3, width=SIZE[0], height=SIZE[1], gt_stride=4)
    return root


def test_odometry_finds_the_gt_motion_and_the_depth_ratio(room):
    seq = room / "seq-01"
    K = np.loadtxt(seq / "intrinsics.txt")
    source, target = _frame(seq, 0), _frame(seq, 4)
    truth = np.linalg.inv(_pose(seq, 4)) @ _pose(seq, 0)            # X_4 = M X_0
    motion, info = rgbd_alignment.align(source, target, K, np.eye(4))
    error = np.linalg.inv(truth) @ motion
    assert rgbd_alignment.rotation_deg(error) < 0.1, rgbd_alignment.rotation_deg(error)
    assert np.linalg.norm(error[:3, 3]) < 0.1 * np.linalg.norm(truth[:3, 3]) + 1e-3
    assert info.shape == (6, 6) and np.all(np.isfinite(info))
    # The target's depth 1.25x larger: the check measures that ratio on the pixels both frames see.
    scaled = _frame(seq, 4, depth_scale=1.25)
    e = rgbd_alignment.check(source, scaled, K, truth)
    assert e.depth_ratio == pytest.approx(1.25, rel=0.01) and e.depth_agreement > 0.9 and e.overlap > 0.8
    assert e.residual < 0.03
    # A wrong motion (10 degrees off) shows in the residual and the depth agreement.
    wrong = truth.copy()
    wrong[:3, :3] = cv2.Rodrigues(np.array([0.0, math.radians(10.0), 0.0]))[0] @ truth[:3, :3]
    bad = rgbd_alignment.check(source, target, K, wrong)
    assert bad.residual > 2 * e.residual and bad.depth_agreement < e.depth_agreement


@pytest.mark.parametrize("hfov", [50.0, 65.0, 80.0])
def test_self_calibration_finds_the_focal_of_another_aspect(tmp_path, hfov):
    """16:9 frames (the demo's are 9:7), the exact depth: the focal whose residual is least is the renderer's
    within 3 %, through a pixel map whose x and y scales differ (a crop)."""
    from ghost_pipe.datasets.synthetic import write_scene
    width, height = 160, 90
    true_focal = width / 2.0 / math.tan(math.radians(hfov) / 2.0)
    write_scene(tmp_path / "s", 20, seed=5, width=width, height=height, gt_stride=8, focal=true_focal)
    seq = tmp_path / "s" / "seq-01"
    # The source is 2x larger than these frames and cropped: u' = 0.5 u, v' = 0.5 v - 2 on a 320 x 188 source.
    grid = self_calibration.SourceGrid(320, 188, 0.5, 0.5, 0.0, -2.0)
    assert grid.model_matrix(2 * true_focal)[0, 0] == pytest.approx(true_focal)
    pairs = [(_frame(seq, a), _frame(seq, a + 4)) for a in (0, 5, 10, 15)]
    cal = self_calibration.calibrate(pairs, grid)
    assert cal.focal / 2.0 == pytest.approx(true_focal, rel=0.03), (cal.focal / 2.0, true_focal)
    assert cal.fov_deg == pytest.approx(hfov, abs=2.0)
    focals, residuals = zip(*cal.curve)
    assert min(residuals) == pytest.approx(cal.residual) and residuals[0] > cal.residual < residuals[-1]


def test_decide_source_keeps_a_head_as_good_as_the_alignment():
    from ghost_pipe.stages.track import Edge
    check = rgbd_alignment.EdgeCheck(0.9, 0.01, 1.0, 0.95, 1000)
    as_good = [Edge(t, 0, True, "ok", check, head_residual=0.0104) for t in range(1, 9)]
    worse = [Edge(t, 0, True, "ok", check, head_residual=0.03) for t in range(1, 9)]
    assert decide_source(TrackParams(), as_good)[0] == "head"
    assert decide_source(TrackParams(), worse)[0] == "odometry"
    assert decide_source(TrackParams(source="head"), worse)[0] == "head"
    failed = [Edge(t, 0, False, "residual", check) for t in range(1, 9)]
    assert decide_source(TrackParams(), failed)[0] == "head"


def _job(name: str, scene: Path, **sections) -> dict:
    return oracle_scene_job(name, scene, SIZE[0], 16, **sections)


def _run(tmp: Path, data: dict) -> Path:
    return run_job_data(tmp, data)


def test_an_exact_head_is_kept(room, tmp_path):
    run = _run(tmp_path, _job("exact", room))
    summary = json.loads((run / "track" / "track.json").read_text())
    assert summary["source"] == "head", summary["source_reason"]
    assert not (run / "track" / "corrections.npy").exists()
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["trajectory"]["ate_rmse"] <= 1e-4 and metrics["trajectory"]["cameras"] == "head"
    assert metrics["source"] == "points"        # auto: the head's cameras, so the point head's points


@pytest.mark.slow     # two runs, 24 s; CI runs it in its slow pass
def test_the_streams_depth_scale_kept_as_it_is_gives_rigid_edges(room, tmp_path):
    """[track] depth_scale = "stream": every frame keeps the stream's depth scale (1 in track's table), and on
    the oracle's exact depth (one scale throughout) the tracked cameras are as good as measured scales make
    them: ATE within 1.2x of the default's and under a tenth of the noisy head's."""
    measured = _run(tmp_path / "m", _job("measured", room, oracle=NOISE))
    rigid = _run(tmp_path / "r", _job("rigid", room, oracle=NOISE, track={"depth_scale": "stream", "source": "odometry"}))
    import pyarrow.parquet as pq
    assert set(pq.read_table(rigid / "track" / "frames.parquet").column("depth_scale").to_pylist()) == {1.0}
    a, b = (json.loads((r / "metrics.json").read_text())["trajectory"]["ate_rmse"] for r in (measured, rigid))
    head = json.loads((rigid / "metrics.json").read_text())["trajectory_head"]["ate_rmse"]
    assert b <= 1.2 * a + 1e-4 and b < head / 10, (a, b, head)


def test_a_noisy_head_is_replaced_by_the_tracked_cameras(room, tmp_path):
    run = _run(tmp_path, _job("noise", room, oracle=NOISE))
    summary = json.loads((run / "track" / "track.json").read_text())
    assert summary["source"] == "odometry" and summary["edges_failed"] == 0, summary["source_reason"]
    assert summary["head_residual_ratio"] > 1.5
    metrics = json.loads((run / "metrics.json").read_text())
    tracked, head = metrics["trajectory"], metrics["trajectory_head"]
    assert tracked["cameras"] == "tracked" and head["cameras"] == "head"
    assert tracked["ate_rmse"] <= head["ate_rmse"] / 3, (tracked["ate_rmse"], head["ate_rmse"])
    assert tracked["rpe_rotation_deg"] <= head["rpe_rotation_deg"] / 5
    assert metrics["pose"]["rre_deg"] < 1.0 and metrics["source"] == "depth"
    # The self-calibrated focal (the model's grid is the scene's: decode only resizes) is the renderer's.
    true_focal = np.loadtxt(room / "seq-01" / "intrinsics.txt")[0, 0]
    assert summary["intrinsics"]["focal_px"] == pytest.approx(true_focal, rel=0.03)
    rows = pq.read_table(run / "track" / "frames.parquet").to_pylist()
    assert len(rows) == 48 and all(r["edge_ok"] for r in rows)
    assert all(abs(r["depth_scale"] - 1.0) < 0.03 for r in rows)       # the oracle's depth has one scale


@pytest.mark.slow     # 15-50 s on two cores; CI runs it in its slow pass
def test_frames_without_texture_fall_back_to_the_head_and_are_named(room, tmp_path):
    import shutil
    scene = tmp_path / "scene"
    shutil.copytree(room, scene)
    flat = [20, 21, 22]
    for i in flat:                                    # a lens cap: one grey, no gradient to align on
        path = scene / "seq-01" / f"frame-{i:06d}.color.png"
        cv2.imwrite(str(path), np.full_like(cv2.imread(str(path)), 128))
    job = write_job(tmp_path / "flat.toml", _job("flat", scene, oracle=NOISE))
    result = cli("run", str(job), "--root", str(tmp_path / "out"))
    assert result.exit_code == 0, result.output
    run = tmp_path / "out" / "flat"
    summary = json.loads((run / "track" / "track.json").read_text())
    assert summary["failed_frames"] == flat and summary["fallbacks"]["head"] == len(flat)
    assert summary["source"] == "odometry"
    assert "3 of 48 frames' edges failed" in result.output and "frame 20" in result.output
    rows = {r["frame_index"]: r for r in pq.read_table(run / "track" / "frames.parquet").to_pylist()}
    assert all(rows[f]["fallback"] == "head" and "textured" in rows[f]["reason"] for f in flat)
    assert rows[23]["edge_ok"] and rows[19]["edge_ok"]


@pytest.mark.slow     # 15-50 s on two cores; CI runs it in its slow pass
def test_kill_during_track_resumes_to_the_same_bytes(room, tmp_path):
    data = _job("killed", room, oracle=NOISE)
    reference = uninterrupted_run(tmp_path / "ref", data)
    job = write_job(tmp_path / "killed.toml", data)
    out = tmp_path / "out"
    assert cli("run", str(job), "--root", str(out), "--until", "stream").exit_code == 0
    run = out / "killed"
    proc = subprocess.Popen([str(Path(sys.executable).with_name("ghost-pipe")), "run", str(job), "--root",
                             str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 120
    events = run / "events.jsonl"
    while time.monotonic() < deadline:
        text = events.read_text() if events.exists() else ""
        if '"event": "track_calibrated"' in text.split('"event": "job_start"')[-1]:
            break
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the track stage never calibrated")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (run / "track" / "track.json").exists()
    result = cli("run", str(job), "--root", str(out))
    assert result.exit_code == 0, result.output
    assert_same_outputs(reference, run)
    for name in ("track.json", "frames.parquet", "corrections.npy", "cam_from_world.npy"):
        assert (run / "track" / name).read_bytes() == (reference / "track" / name).read_bytes(), name


def test_a_known_camera_is_used_as_it_is(room, tmp_path):
    """[input] intrinsics given: no self-calibration; the alignment and every later stage use that camera."""
    K = np.loadtxt(room / "seq-01" / "intrinsics.txt")
    known = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    run = _run(tmp_path, _job("known", room, oracle=NOISE, input={"intrinsics": known}))
    summary = json.loads((run / "track" / "track.json").read_text())
    assert summary["intrinsics"]["method"] == "known" and "curve" not in summary["intrinsics"]
    assert summary["source"] == "odometry"
    np.testing.assert_allclose(summary["intrinsics"]["K"], K, atol=1e-9)    # decode only resized: the same grid
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["trajectory"]["ate_rmse"] <= metrics["trajectory_head"]["ate_rmse"] / 3


def test_a_flat_calibration_curve_is_told_from_a_clear_minimum():
    """Calibration.contrast: the demo's curve (a clear minimum: 0.0141 at 103 px, 0.0185 at 150 and 0.0197 at
    60, the issue's figures, and higher beyond) is not flat; one whose far focals explain the pairs within 15 %
    is, and the track stage then warns (FLAT_CONTRAST)."""
    from ghost_pipe.stages.self_calibration import FLAT_CONTRAST, Calibration
    clear = Calibration(focal=103.4, fov_deg=62.7, residual=0.0141,
                        curve=[(40.0, 0.0260), (60.0, 0.0197), (103.4, 0.0141), (150.0, 0.0185), (220.0, 0.0240)])
    assert clear.contrast() == pytest.approx(0.0240 / 0.0141 - 1.0)
    assert clear.contrast() > FLAT_CONTRAST
    flat = Calibration(focal=123.0, fov_deg=114.0, residual=0.02846,
                       curve=[(109.1, 0.03061), (123.0, 0.02846), (233.7, 0.02935), (301.2, 0.03278)])
    assert flat.contrast() == pytest.approx(0.03278 / 0.02846 - 1.0) and flat.contrast() < FLAT_CONTRAST
    assert math.isnan(Calibration(focal=100.0, fov_deg=60.0, residual=0.01, curve=[(100.0, 0.01)]).contrast())
