"""Similarity transforms (Sim(3)) in numpy: x -> s R x + t, kept as 4 x 4 matrices [[s R, t], [0, 1]].

A 4 x 4 matrix makes composition a matrix product and inversion `np.linalg.inv`; `parts` takes one apart
again. Used by the oracle's drift, the refine stage (its alignments, its corrections) and the trajectory
metrics (ATE's alignment), so that one convention serves them all.

    weighted_umeyama(src, dst, w)  the closed-form least-squares Sim(3) with the optimal scale (Umeyama 1991)
    robust_sim3(...)               the same inside IRLS with a Huber kernel whose delta the caller sets
    correct_camera(cam, C)         a camera-from-world after its world moved by C, rigid again
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the axis-angle vector w (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    angle = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if angle < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + np.sin(angle) / angle * k + (1.0 - np.cos(angle)) / angle**2 * (k @ k)


def so3_log(rotation: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (angle in [0, pi])."""
    r = np.asarray(rotation, dtype=np.float64)
    skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    sin = float(np.linalg.norm(skew))
    cos = (np.trace(r) - 1.0) / 2.0
    angle = float(np.arctan2(sin, cos))
    if sin < 1e-9:
        if cos > 0:
            return skew                       # near the identity: the skew part is the vector itself
        # Near pi: the axis from the symmetric part (R + I) / 2 = a a^T.
        sym = (r + np.eye(3)) / 2.0
        axis = sym[:, int(np.argmax(np.diag(sym)))]
        return angle * axis / np.linalg.norm(axis)
    return angle / sin * skew


def orthonormalize(rotation: np.ndarray) -> np.ndarray:
    """The nearest rotation (SVD, determinant +1): products of float rotations drift off SO(3)."""
    u, _, vt = np.linalg.svd(np.asarray(rotation, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def matrix(scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = scale * np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = translation
    return m


def parts(m: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) of a Sim(3) matrix; R re-orthonormalised."""
    m = np.asarray(m, dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    return scale, orthonormalize(m[:3, :3] / scale), m[:3, 3].copy()


def inverse(m: np.ndarray) -> np.ndarray:
    s, r, t = parts(m)
    return matrix(1.0 / s, r.T, -(r.T @ t) / s)


def apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points [..., 3] moved by m (non-finite points stay non-finite)."""
    m = np.asarray(m, dtype=np.float64)
    return points @ m[:3, :3].T + m[:3, 3]


def interpolate(a: np.ndarray, b: np.ndarray, alpha: float) -> np.ndarray:
    """The Sim(3) a fraction alpha of the way from a to b: a composed with the relative transform a^-1 b
    scaled along its rotation's geodesic, its log-scale and its translation."""
    s, r, t = parts(inverse(a) @ b)
    step = matrix(s**alpha, so3_exp(alpha * so3_log(r)), alpha * t)
    return a @ step


def correct_camera(cam_from_world: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """The camera-from-world of a camera whose world points moved by `correction` C (x' = s Q x + c), rigid:
    the camera frame scales with the world (its depths are s times the stream's), so the result is
    [R Q^T | s t - R Q^T c], with R Q^T re-orthonormalised."""
    s, q, c = parts(correction)
    pose = np.asarray(cam_from_world, dtype=np.float64)
    rotation = orthonormalize(pose[:3, :3] @ q.T)
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = s * pose[:3, 3] - rotation @ c
    return out


def weighted_umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The Sim(3) m minimising sum_k w_k |s R src_k + t - dst_k|^2 (Umeyama 1991 with weights): R from the
    SVD of the weighted cross-covariance (reflection excluded), the optimal scale trace(D S) / var(src)
    (not a ratio of spreads), t from the weighted centroids. src, dst [N, 3], weights [N] >= 0."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    total = w.sum()
    if len(src) < 3 or total <= 0:
        raise ValueError(f"a Sim(3) needs at least 3 weighted points, got {len(src)} (weight {total})")
    w = w / total
    mu_src, mu_dst = w @ src, w @ dst
    xs, xd = src - mu_src, dst - mu_dst
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rotation = u @ np.diag(sign) @ vt
    var_src = float(w @ (xs**2).sum(axis=1))
    if var_src <= 0:
        raise ValueError("the source points are all at one place: no scale")
    scale = float((d * sign).sum() / var_src)
    return matrix(scale, rotation, mu_dst - scale * rotation @ mu_src)


@dataclass(frozen=True)
class RobustFit:
    """A robust Sim(3) fit: the transform, every point's residual after it, its Huber weight, the delta."""

    transform: np.ndarray
    residuals: np.ndarray
    robust_weights: np.ndarray
    delta: float
    iterations: int

    def inliers(self, factor: float = 1.0) -> np.ndarray:
        return self.residuals <= factor * self.delta


def robust_sim3(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None, delta: float,
                iterations: int = 10, tolerance: float = 1e-9) -> RobustFit:
    """Weighted Umeyama inside iteratively reweighted least squares with a Huber kernel: a point whose
    residual r exceeds `delta` gets weight delta / r. The caller sets delta from the scene's scale, so the
    same setting holds in metres and in a model's normalised units."""
    w0 = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    robust = np.ones(len(src))
    m = weighted_umeyama(src, dst, w0)
    done = 0
    for done in range(1, iterations + 1):
        r = np.linalg.norm(apply(m, src) - dst, axis=1)
        robust = np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-300))
        new = weighted_umeyama(src, dst, w0 * robust)
        change = float(np.abs(new - m).max())
        m = new
        if change < tolerance:
            break
    residuals = np.linalg.norm(apply(m, src) - dst, axis=1)
    return RobustFit(m, residuals, np.where(residuals <= delta, 1.0, delta / np.maximum(residuals, 1e-300)),
                     float(delta), done)
