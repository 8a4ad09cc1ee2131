"""The evaluation protocol on inputs whose answers are known in closed form (EVALUATION.md 1, 2, 5)."""

from __future__ import annotations

import numpy as np
import pytest

from ghost_pipe.datasets.synthetic import SyntheticScene
from ghost_pipe.stages.metrics import (
    align_long3d,
    align_reconstruction,
    central_crop,
    chamfer_long3d,
    depth_metrics,
    gt_point_maps,
    reconstruction_metrics,
)


def plane_grid(n: int = 40, spacing: float = 0.01, z: float = 0.0) -> np.ndarray:
    """An n x n grid on the plane z = const."""
    u, v = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    return np.stack([u.ravel(), v.ravel(), np.full(n * n, z)], axis=1)


def box_surface(seed: int = 0, count: int = 3000) -> np.ndarray:
    """Random points on the faces of a 1 m cube: distinct normals, so NC means something."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 1, size=(count, 3))
    axis = rng.integers(0, 3, size=count)
    points[np.arange(count), axis] = rng.integers(0, 2, size=count)
    return points


def rotation_z(degrees: float) -> np.ndarray:
    t = np.deg2rad(degrees)
    return np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])


# ---------------------------------------------------------------- section 1: Acc / Comp / NC

def test_identical_clouds_score_zero_distance_and_unit_normal_consistency():
    points = box_surface()
    metrics = reconstruction_metrics(points, points.copy())
    assert set(metrics) == {"acc", "acc_med", "comp", "comp_med", "nc", "nc_med"}
    for key in ("acc", "acc_med", "comp", "comp_med"):
        assert metrics[key] == 0.0
    assert metrics["nc"] == pytest.approx(1.0, abs=1e-9)
    assert metrics["nc_med"] == pytest.approx(1.0, abs=1e-9)


def test_a_known_offset_is_measured_exactly():
    gt = plane_grid()
    pred = gt + [0.0, 0.0, 0.003]  # 3 mm off the plane, less than the 1 cm grid spacing
    metrics = reconstruction_metrics(pred, gt)
    for key in ("acc", "acc_med", "comp", "comp_med"):
        assert metrics[key] == pytest.approx(0.003, abs=1e-12)
    assert metrics["nc"] == pytest.approx(1.0, abs=1e-9)


def test_accuracy_and_completeness_have_their_directions():
    gt = plane_grid(n=20)
    extra = np.array([[0.05, 0.05, 0.5]])  # 0.5 m above grid point (5, 5): only GT has it
    gt_with_extra = np.concatenate([gt, extra])
    metrics = reconstruction_metrics(gt, gt_with_extra)
    assert metrics["acc"] == 0.0  # every predicted point lies on the GT
    assert metrics["comp"] == pytest.approx(0.5 / len(gt_with_extra))  # the GT point nobody predicted
    assert metrics["comp_med"] == 0.0


def test_normal_consistency_of_a_tilted_plane_is_the_cosine():
    pred = plane_grid(n=30, spacing=0.02)
    tilt = np.deg2rad(30)
    about_x = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    metrics = reconstruction_metrics(pred, pred @ about_x.T)
    assert metrics["nc"] == pytest.approx(np.cos(tilt), abs=1e-9)
    assert metrics["nc_med"] == pytest.approx(np.cos(tilt), abs=1e-9)


def test_normal_consistency_averages_both_directions():
    pred = plane_grid(n=20)  # a floor, 400 points
    v, w = np.meshgrid(np.arange(30) * 0.01, np.arange(30) * 0.01)
    wall = np.stack([np.full(900, 2.0), v.ravel(), w.ravel()], axis=1)  # 900 GT points nobody predicted
    metrics = reconstruction_metrics(pred, np.concatenate([pred, wall]))
    # pred -> GT: every floor point finds the GT floor (NC1 = 1). GT -> pred: the wall's normals are
    # perpendicular to the floor's (NC2 = 400 / 1300, median 0). Each direction is reduced on its own,
    # then the two are averaged: NC = (NC1 + NC2) / 2 and NC_med = (1 + 0) / 2.
    assert metrics["nc"] == pytest.approx((1.0 + 400 / 1300) / 2, abs=1e-9)
    assert metrics["nc_med"] == pytest.approx(0.5, abs=1e-9)


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="N x 3"):
        reconstruction_metrics(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="empty"):
        reconstruction_metrics(np.zeros((0, 3)), np.zeros((4, 3)))


# ---------------------------------------------------------------- section 1: Long3D Chamfer

def test_long3d_chamfer_is_the_sum_of_clipped_means():
    gt = plane_grid(n=60, spacing=0.01, z=0.0)
    assert chamfer_long3d(gt, gt.copy()) == 0.0
    # The 5 cm voxel grid is anchored at each cloud's own bounds, so a rigid shift moves every voxel
    # centroid by exactly the shift: both directions see 1 cm.
    assert chamfer_long3d(gt + [0, 0, 0.01], gt) == pytest.approx(0.02, abs=1e-9)
    assert chamfer_long3d(gt + [0, 0, 3.0], gt) == pytest.approx(2.0)  # each term clipped at 1 m
    assert chamfer_long3d(gt + [0, 0, 3.0], gt, max_distance=10.0) == pytest.approx(6.0)


def test_long3d_chamfer_subsampling_is_seeded():
    rng = np.random.default_rng(1)
    cloud = rng.uniform(0, 2, size=(5000, 3))
    first = chamfer_long3d(cloud, cloud + 0.001, max_points=1000)
    assert first == chamfer_long3d(cloud, cloud + 0.001, max_points=1000)
    assert first > 0.002  # the two clouds are sub-sampled differently


# ---------------------------------------------------------------- section 2: alignment

@pytest.fixture(scope="module")
def scene_maps():
    """GT point maps of four frames of a synthetic room, and the scene for independent checks."""
    scene = SyntheticScene(seed=1, width=64, height=48)
    indices = np.array([0, 15, 30, 45])
    views = [scene.render(int(i)) for i in indices]
    depths = np.stack([v.depth.numpy() for v in views])
    depths[0, :5, :7] = 0.0  # some invalid GT pixels
    points, valid = gt_point_maps(depths, scene.intrinsic, scene.cam_from_world(indices))
    world = np.stack([v.points.numpy() for v in views])
    return scene, indices, points, valid, world


def test_gt_point_maps_are_in_the_first_camera_frame(scene_maps):
    scene, indices, points, valid, world = scene_maps
    assert valid.shape == (4, 48, 64) and not valid[0, :5, :7].any() and valid[1:].all()
    # Independent route: the renderer's world hit points, moved into camera 0 by its pose.
    first_from_world = scene.cam_from_world(indices[0])[0]
    expected = world @ first_from_world[:3, :3].T + first_from_world[:3, 3]
    assert np.abs(points[valid] - expected[valid]).max() < 1e-4


def test_central_crop_matches_the_protocol():
    rows, cols = central_crop(392, 518)
    assert (rows.start, rows.stop - 1, cols.start, cols.stop - 1) == (84, 307, 147, 370)


def test_scale_and_depth_shift_are_undone_exactly(scene_maps):
    _, _, gt, valid, _ = scene_maps
    pred = 0.37 * gt + [0.0, 0.0, 0.8]  # a model's units and a z offset
    pred[0, :5, :7] = 1e6  # garbage where the GT is invalid must not matter
    aligned = align_reconstruction(pred, gt, valid, crop_size=32)
    assert aligned.scale == pytest.approx(1 / 0.37, rel=1e-5)
    assert np.abs(aligned.pred - aligned.gt).max() < 1e-5
    assert len(aligned.pred) == valid[:, 8:40, 16:48].sum()  # the central 32 x 32 crop, masked
    assert aligned.gt_shift_z == pytest.approx(np.median(gt[..., 2][valid]), rel=1e-6)
    metrics = reconstruction_metrics(aligned.pred, aligned.gt)
    assert metrics["acc"] < 1e-5 and metrics["comp"] < 1e-5


def test_a_similarity_transform_is_undone_by_median_scale_and_icp(scene_maps):
    _, _, gt, valid, _ = scene_maps
    pred = 2.5 * (gt @ rotation_z(2.0).T + [0.02, -0.01, 0.0]) + [0.0, 0.0, -0.3]
    before = reconstruction_metrics(pred[valid], gt[valid])
    aligned = align_reconstruction(pred, gt, valid, crop_size=32)
    after = reconstruction_metrics(aligned.pred, aligned.gt)
    assert before["acc"] > 1.0
    assert after["acc"] < 2e-3 and after["comp"] < 2e-3  # metres, the scene spans several metres
    assert after["nc"] > 0.99
    assert aligned.icp_fitness == pytest.approx(1.0)


def test_non_finite_predictions_are_dropped(scene_maps):
    _, _, gt, valid, _ = scene_maps
    pred = gt.copy()
    pred[2, 20:24, 30:34] = np.nan
    aligned = align_reconstruction(pred, gt, valid, crop_size=32)
    assert len(aligned.pred) == valid[:, 8:40, 16:48].sum() - 16
    assert np.isfinite(aligned.pred).all()


def test_long3d_alignment_is_rigid_icp_only():
    gt = box_surface(seed=2, count=4000)
    pred = gt @ rotation_z(1.0).T + [0.02, 0.0, -0.01]
    aligned = align_long3d(pred, gt)
    assert aligned.scale == 1.0
    assert reconstruction_metrics(aligned.pred, aligned.gt)["acc"] < 1e-3


# ---------------------------------------------------------------- section 5: video depth

def test_depth_metrics_on_a_hand_computed_sequence():
    # Frame 1: prediction exactly half the GT (2 m). Frame 2: the GT is 4 m where the prediction says 1.
    gt = [np.full((2, 5), 2.0), np.array([[2.0, 2.0, 4.0, 4.0, 4.0], [0.0, 70.0, 80.0, np.nan, -1.0]])]
    pred = [np.full((2, 5), 1.0), np.array([[1.0, 1.0, 1.0, 1.0, 1.0], [9.0, 9.0, 9.0, 9.0, 9.0]])]
    metrics = depth_metrics(pred, gt)
    # Valid: 10 + 5 pixels (0, >= 70 m, NaN and negative GT are not). One L1 scale for the sequence:
    # the weighted median of g / p is 2 (12 of 15 pixels), so 3 pixels are off by 2 m at 4 m.
    assert metrics["valid_pixels"] == 15
    assert metrics["scale"] == pytest.approx(2.0, abs=1e-3)
    assert metrics["abs_rel"] == pytest.approx(3 * 0.5 / 15, abs=1e-3)
    assert metrics["delta_1_25"] == pytest.approx(12 / 15)


def test_depth_metrics_resize_predictions_and_can_skip_alignment():
    gt = [np.full((8, 10), 3.0)]
    pred = [np.full((4, 5), 3.3, np.float32)]  # half resolution; bicubic keeps a constant map constant
    metrics = depth_metrics(pred, gt, align="none")
    assert metrics["abs_rel"] == pytest.approx(0.1, abs=1e-6)
    assert metrics["delta_1_25"] == 1.0 and metrics["valid_pixels"] == 80
    assert depth_metrics(pred, gt)["abs_rel"] == pytest.approx(0.0, abs=1e-6)


def test_icp_matches_open3ds_registration_icp():
    """The k-d tree ICP against Open3D's registration_icp (same criteria) on a rotated, shifted surface."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation
    from ghost_pipe.stages.metrics.alignment import ICP_MAX_ITERATIONS, icp_point_to_point
    rng = np.random.default_rng(5)
    u, v = rng.uniform(-1, 1, (2, 4000))
    target = np.stack([u, v, 0.3 * np.sin(2 * u) * np.cos(3 * v)], axis=1)
    R = Rotation.from_euler("xyz", [2.0, -1.5, 3.0], degrees=True).as_matrix()
    source = (target - [0.02, -0.01, 0.015]) @ R + rng.normal(0, 0.002, target.shape)
    ours, fitness = icp_point_to_point(source, target, 0.1)

    def cloud(p):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    ref = o3d.pipelines.registration.registration_icp(
        cloud(source), cloud(target), 0.1, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=False),
        o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                                          max_iteration=ICP_MAX_ITERATIONS))
    assert np.allclose(ours, np.asarray(ref.transformation), atol=1e-6)
    assert fitness == pytest.approx(ref.fitness, abs=1e-4)


def test_icp_on_a_collapsed_cloud_is_bounded():
    """An untrained model's cloud: 60,000 points inside a ball far smaller than the correspondence radius.
    Every point has every other within the radius; the nearest-neighbour search stays O(N log N)."""
    from ghost_pipe.stages.metrics.alignment import icp_point_to_point
    rng = np.random.default_rng(0)
    blob = rng.normal(0, 1e-4, (60_000, 3))
    transform, fitness = icp_point_to_point(blob, blob + 1e-5, 0.1)
    assert fitness == 1.0 and np.abs(transform[:3, 3]).max() < 1e-4
    assert np.allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-9)


def test_metrics_of_a_collapsed_prediction_in_closed_form():
    """A wrong checkpoint's cloud: 100,000 copies of three points against a 1 m box's surface. Acc is the
    mean of the three points' distances to the box (weighted by their copies), Comp each GT point's distance
    to the nearest of the three, computed here by brute force; it must not cost O(copies x queries) (that
    ran for 17 minutes in evaluate: a k-d tree cannot split copies of a point)."""
    gt = box_surface(count=20_000)
    three = np.array([[0.5, 0.5, 0.5], [0.2, 0.3, 0.1], [2.0, 0.5, 0.5]])
    copies = np.repeat(three, [50_000, 30_000, 20_000], axis=0)
    pred = copies[np.random.default_rng(1).permutation(len(copies))]
    m = reconstruction_metrics(pred, gt)
    to_gt = np.sqrt(((three[:, None, :] - gt[None]) ** 2).sum(-1)).min(axis=1)
    assert m["acc"] == pytest.approx((50_000 * to_gt[0] + 30_000 * to_gt[1] + 20_000 * to_gt[2]) / 100_000, rel=1e-12)
    to_pred = np.sqrt(((gt[:, None, :] - three[None]) ** 2).sum(-1)).min(axis=1)
    assert m["comp"] == pytest.approx(to_pred.mean(), rel=1e-12)
    assert m["comp_med"] == pytest.approx(np.median(to_pred), rel=1e-12)
    assert 0.0 <= m["nc"] <= 1.0


def test_distinct_points_keep_a_cloud_without_copies_as_it_is():
    from ghost_pipe.stages.metrics.reconstruction import distinct_points
    cloud = box_surface(count=500)
    same, index = distinct_points(cloud)
    assert same is cloud and np.array_equal(index, np.arange(500))
    doubled = np.concatenate([cloud[:10], cloud, cloud[::-1]])
    uniq, index = distinct_points(doubled)
    np.testing.assert_array_equal(uniq, cloud)            # first appearances, in order
    np.testing.assert_array_equal(uniq[index], doubled)
