"""ATE and RPE (stages/metrics/trajectory.py) against evo's on the same trajectories, and the oracle's drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ghost_pipe.stages import sim3
from ghost_pipe.stages.metrics.trajectory import trajectory_errors
from ghost_pipe.stages.oracle import OracleParams, drift_walk


def _trajectories(seed: int = 0, n: int = 120):
    """A smooth GT path (camera-to-world) and a prediction in another world frame and scale, with noise."""
    rng = np.random.default_rng(seed)
    gt = []
    for t in range(n):
        angle = 2 * math.pi * t / n
        pose = np.eye(4)
        pose[:3, :3] = sim3.so3_exp(np.array([0.1 * math.sin(angle), angle, 0.05]))
        pose[:3, 3] = [2 * math.cos(angle), 0.2 * math.sin(3 * angle), 1.5 * math.sin(angle)]
        gt.append(pose)
    gt = np.stack(gt)
    world = sim3.matrix(0.37, sim3.so3_exp(rng.normal(size=3)), rng.normal(size=3))     # any world, any scale
    pred = []
    for pose in gt:
        noisy = pose.copy()
        noisy[:3, :3] = sim3.so3_exp(rng.normal(scale=0.01, size=3)) @ pose[:3, :3]
        noisy[:3, 3] += rng.normal(scale=0.02, size=3)
        moved = world @ noisy
        s, r, t = sim3.parts(moved)
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = r, t
        pred.append(out)
    return np.stack(pred), gt


def _evo(poses: np.ndarray):
    from evo.core.trajectory import PosePath3D
    return PosePath3D(poses_se3=[p.copy() for p in poses])


@pytest.mark.parametrize("seed", [0, 1])
def test_ate_and_rpe_equal_evos(seed):
    evo = pytest.importorskip("evo")    # noqa: F841  (the test extra)
    from evo.core import metrics
    pred, gt = _trajectories(seed)
    ours = trajectory_errors(pred, gt)
    est, ref = _evo(pred), _evo(gt)
    rotation, translation, scale = est.align(ref, correct_scale=True)
    assert math.isclose(scale, ours["alignment_scale"], rel_tol=1e-9)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert math.isclose(ape.get_statistic(metrics.StatisticsType.rmse), ours["ate_rmse"], rel_tol=1e-9)
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
    rpe.process_data((ref, est))
    assert math.isclose(rpe.get_statistic(metrics.StatisticsType.rmse), ours["rpe_translation_rmse"], rel_tol=1e-7)
    rpe_rot = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames,
                          all_pairs=False)
    rpe_rot.process_data((ref, est))
    assert math.isclose(rpe_rot.get_statistic(metrics.StatisticsType.mean), ours["rpe_rotation_deg"], rel_tol=1e-6)


def test_ate_is_zero_for_a_similar_copy_and_in_gt_units():
    _, gt = _trajectories(2)
    moved = np.stack([sim3.matrix(3.0, np.eye(3), np.array([1.0, 2, 3])) @ p for p in gt])
    moved[:, :3, :3] = gt[:, :3, :3]
    assert trajectory_errors(moved, gt)["ate_rmse"] < 1e-9
    shifted = gt.copy()
    shifted[::2, :3, 3] += [0.1, 0, 0]          # alternate frames off by 10 cm: ATE of that order, in metres
    assert 0.02 < trajectory_errors(shifted, gt)["ate_rmse"] < 0.1


def test_oracle_drift_grows_at_the_given_rates_and_is_seeded():
    n = 301
    centres = np.stack([[math.cos(t / 50), 0.0, math.sin(t / 50)] for t in range(n)])
    p = OracleParams(drift_rotation_deg=2.0, drift_translation=0.02, drift_scale=0.02, drift_seed=4)
    drift = drift_walk(p, centres, scene_scale=2.0)
    assert np.array_equal(drift[0], np.eye(4))
    assert np.array_equal(drift, drift_walk(p, centres, scene_scale=2.0))
    assert not np.array_equal(drift, drift_walk(OracleParams(2.0, 0.02, 0.02, drift_seed=5), centres, 2.0))
    s, r, _ = sim3.parts(drift[100])
    angle = math.degrees(np.linalg.norm(sim3.so3_log(r)))
    assert 1.0 < angle <= 2.0 + 1e-9                # a wandering axis: at most the rate, of its order
    assert 0.005 < abs(math.log(s)) <= 0.02 + 1e-9
    # Only rotation: each frame's camera stays where it was, the drift grows.
    only_rotation = drift_walk(OracleParams(drift_rotation_deg=2.0), centres, 2.0)
    assert np.allclose(sim3.apply(only_rotation[1], centres[1]), centres[1])
    assert OracleParams().drifts is False
