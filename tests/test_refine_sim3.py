"""Closed-form checks of the refine stage's geometry: Sim(3) helpers, weighted Umeyama with IRLS, the pose graph."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ghost_pipe.stages import sim3


def _random_sim3(rng, scale_range=(0.5, 2.0)) -> np.ndarray:
    return sim3.matrix(rng.uniform(*scale_range), sim3.so3_exp(rng.normal(size=3)), rng.normal(size=3) * 3)


def test_so3_exp_log_round_trip_and_inverse():
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = rng.normal(size=3)
        w *= rng.uniform(0, math.pi - 1e-3) / np.linalg.norm(w)
        assert np.allclose(sim3.so3_log(sim3.so3_exp(w)), w, atol=1e-9)
    assert np.allclose(sim3.so3_log(sim3.so3_exp(np.array([0, 0, math.pi]))), [0, 0, math.pi], atol=1e-6) or \
        np.allclose(sim3.so3_log(sim3.so3_exp(np.array([0, 0, math.pi]))), [0, 0, -math.pi], atol=1e-6)
    m = _random_sim3(rng)
    assert np.allclose(sim3.inverse(m) @ m, np.eye(4), atol=1e-12)
    s, r, t = sim3.parts(m)
    assert np.allclose(sim3.matrix(s, r, t), m)


def test_interpolate_ends_and_midpoint():
    rng = np.random.default_rng(1)
    a, b = _random_sim3(rng), _random_sim3(rng)
    assert np.allclose(sim3.interpolate(a, b, 0.0), a, atol=1e-12)
    assert np.allclose(sim3.interpolate(a, b, 1.0), b, atol=1e-9)
    # Halfway: half the relative rotation's angle about its axis, the square root of its scale, half its shift.
    s, r, t = sim3.parts(sim3.inverse(a) @ b)
    s_mid, r_mid, t_mid = sim3.parts(sim3.inverse(a) @ sim3.interpolate(a, b, 0.5))
    assert np.isclose(s_mid, math.sqrt(s)) and np.allclose(t_mid, t / 2)
    assert np.allclose(sim3.so3_log(r_mid), sim3.so3_log(r) / 2, atol=1e-9)


def test_correct_camera_keeps_the_camera_rigid_and_consistent():
    rng = np.random.default_rng(2)
    cam = sim3.matrix(1.0, sim3.so3_exp(rng.normal(size=3)), rng.normal(size=3))
    c = _random_sim3(rng)
    refined = sim3.correct_camera(cam, c)
    assert np.allclose(refined[:3, :3] @ refined[:3, :3].T, np.eye(3), atol=1e-12)
    x = rng.normal(size=(10, 3))
    # A world point seen at camera depth z is, after the correction, seen at s z by the refined camera.
    s = sim3.parts(c)[0]
    assert np.allclose(sim3.apply(refined, sim3.apply(c, x)), s * sim3.apply(cam, x), atol=1e-9)


def test_weighted_umeyama_recovers_a_known_transform_exactly():
    rng = np.random.default_rng(3)
    truth = _random_sim3(rng)
    src = rng.normal(size=(200, 3))
    dst = sim3.apply(truth, src)
    assert np.allclose(sim3.weighted_umeyama(src, dst), truth, atol=1e-10)
    weights = rng.uniform(0.1, 3.0, size=200)
    assert np.allclose(sim3.weighted_umeyama(src, dst, weights), truth, atol=1e-10)


def test_weighted_umeyama_scale_is_optimal_not_a_ratio_of_spreads():
    """With noise, the least-squares scale is below the ratio of RMS spreads (which counts the noise as scale)."""
    rng = np.random.default_rng(4)
    src = rng.normal(size=(2000, 3))
    dst = 2.0 * src + rng.normal(scale=0.5, size=src.shape)
    s = sim3.parts(sim3.weighted_umeyama(src, dst))[0]
    spread = np.sqrt(((dst - dst.mean(0)) ** 2).sum(1).mean() / ((src - src.mean(0)) ** 2).sum(1).mean())
    assert abs(s - 2.0) < 0.03 and spread > s + 0.02
    # And it is the minimiser: a small change of scale only raises the squared error.
    m = sim3.weighted_umeyama(src, dst)
    err = lambda k: ((sim3.apply(sim3.matrix(k, *sim3.parts(m)[1:]), src) - dst) ** 2).sum()   # noqa: E731
    assert err(s) <= min(err(s * 1.001), err(s / 1.001))


def test_zero_weights_ignore_points_and_reflections_are_excluded():
    rng = np.random.default_rng(5)
    truth = _random_sim3(rng)
    src = rng.normal(size=(100, 3))
    dst = sim3.apply(truth, src)
    dst[:30] += 50.0
    w = np.ones(100)
    w[:30] = 0
    assert np.allclose(sim3.weighted_umeyama(src, dst, w), truth, atol=1e-10)
    mirrored = src * np.array([1, 1, -1])
    assert np.linalg.det(sim3.parts(sim3.weighted_umeyama(src, mirrored))[1]) > 0
    with pytest.raises(ValueError):
        sim3.weighted_umeyama(src[:2], dst[:2])


def test_irls_huber_recovers_the_transform_despite_outliers():
    rng = np.random.default_rng(6)
    truth = _random_sim3(rng)
    src = rng.uniform(-2, 2, size=(1000, 3))
    dst = sim3.apply(truth, src) + rng.normal(scale=1e-3, size=src.shape)
    bad = rng.choice(1000, 250, replace=False)
    dst[bad] += rng.normal(scale=2.0, size=(250, 3))                 # 25 % gross outliers
    plain = sim3.weighted_umeyama(src, dst)
    fit = sim3.robust_sim3(src, dst, None, delta=0.01, iterations=50)
    probe = rng.uniform(-2, 2, size=(100, 3))
    err = lambda m: np.abs(sim3.apply(m, probe) - sim3.apply(truth, probe)).max()   # noqa: E731
    assert err(plain) > 0.05
    assert err(fit.transform) < 5e-3
    good = np.setdiff1d(np.arange(1000), bad)
    assert fit.inliers(5.0)[good].mean() > 0.99 and fit.inliers(5.0)[bad].mean() < 0.05


def test_pose_graph_closes_a_known_loop():
    """Four nodes on a chain with identity odometry and one loop saying node 3 is node 0 moved by M:
    the gauge holds node 0, the loop is met, and the correction spreads evenly along the chain."""
    pytest.importorskip("gtsam")
    from ghost_pipe.stages.pose_graph import Edge, Sigmas, optimise
    loop = sim3.matrix(1.06, sim3.so3_exp(np.array([0.0, 0.0, 0.09])), np.array([0.3, 0.0, 0.0]))
    odo = Sigmas(0.01, 0.01, 0.01).vector()
    edges = [Edge(k, k + 1, np.eye(4), odo, False) for k in range(3)]
    # C_3^-1 C_0 = loop, so C_3 = loop^-1 (C_0 = I).
    edges.append(Edge(3, 0, loop, Sigmas(1e-4, 1e-4, 1e-4).vector(), True))
    nodes, record = optimise(np.stack([np.eye(4)] * 4), edges)
    assert np.allclose(nodes[0], np.eye(4), atol=1e-6)
    assert np.allclose(sim3.inverse(nodes[3]) @ nodes[0], loop, atol=1e-4)
    # Spread over the three equal odometry edges: each a third of the rotation, about a third of the log-scale
    # (gtsam's Sim(3) tangent couples translation and scale, so not exactly).
    steps = [sim3.parts(sim3.inverse(nodes[k]) @ nodes[k + 1]) for k in range(3)]
    for s, r, _ in steps:
        assert np.allclose(sim3.so3_log(r), [0, 0, -0.03], atol=1e-3)
        assert abs(math.log(s) + math.log(1.06) / 3) < 0.01
    assert record["error_final"] < record["error_initial"] / 10
