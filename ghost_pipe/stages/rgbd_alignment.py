"""Dense photometric alignment of two frames from the model's depth and the frames' intensity: one edge of the
track stage (stages/track.py), and the residual the self-calibration minimises (stages/self_calibration.py).

Open3D's legacy RGB-D odometry (`compute_rgbd_odometry`, Steinbruecker et al. 2011 with the colour term) does
the alignment: the source frame's depth back-projects its pixels, the target's intensity is compared after the
warp, coarse to fine over a 3-level pyramid. Chosen over the tensor API's `rgbd_odometry_multi_scale` by
measurement (spec/TRACKING.md: the colour term with the right focal tracked the demo at ATE 0.024 m; the hybrid
term, which adds the depth residual at a fixed weight, did worse on predicted depth, 0.221 m with the model's
focal, because the predicted depth's per-frame errors then pull the pose). Its own verdict is not trusted
(isl-org/Open3D#3781: it reports success for frames that do not overlap): `check` measures every edge here.

Conventions: `motion` maps the source camera's points into the target camera's (X_t = M X_s), both in the
source depth's units; K is the model grid's (pixel centres at integers, principal point near W/2, H/2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Iterations over the 3-level pyramid, coarse first: half Open3D's default 20/10/5, measured on the demo (AMD
# EPYC): the same ATE (0.0345 against 0.0360 m with the true focal) in 0.9x the time, as each frame starts from
# the last motion. `depth_diff_max` 0.1 x the median depth (Open3D's 0.03 in metres rejects most of a room in
# normalised model units).
PYRAMID_ITERATIONS = (10, 5, 3)
DEPTH_DIFF_FRACTION = 0.1
# An intensity step (0-1 per pixel) the alignment can lock on: sensor noise on a flat wall stays below it.
TEXTURE_GRADIENT = 0.01


@dataclass(frozen=True)
class AlignFrame:
    """What alignment reads of one frame: intensity [H, W] float32 in [0, 1], depth [H, W] float32 in the model's
    units with 0 where it is masked (low confidence or not finite)."""

    index: int
    intensity: np.ndarray
    depth: np.ndarray
    texture: float = 1.0      # share of pixels whose intensity gradient is at least TEXTURE_GRADIENT

    @property
    def median_depth(self) -> float:
        valid = self.depth[self.depth > 0]
        return float(np.median(valid)) if len(valid) else math.nan


def align_frame(index: int, rgb: np.ndarray, depth: np.ndarray, conf: np.ndarray, mask_share: float) -> AlignFrame:
    """An AlignFrame from a decoded RGB frame (uint8 [H, W, 3]) and the model's depth and its confidence: the
    `mask_share` least-confident pixels (and any non-finite or non-positive depth) masked out."""
    depth = np.asarray(depth, dtype=np.float32).copy()
    conf = np.asarray(conf, dtype=np.float32)
    bad = ~np.isfinite(depth) | (depth <= 0) | ~np.isfinite(conf)
    if mask_share > 0 and (~bad).any():
        bad |= conf < np.percentile(conf[~bad], 100.0 * mask_share)
    depth[bad] = 0.0
    # ITU-R BT.601 luma, as Open3D's RGB -> intensity conversion.
    rgb = np.asarray(rgb, dtype=np.float32) / 255.0
    intensity = (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]).astype(np.float32)
    gy, gx = np.gradient(intensity)
    texture = float((np.hypot(gx, gy) >= TEXTURE_GRADIENT).mean())
    return AlignFrame(index, np.ascontiguousarray(intensity), np.ascontiguousarray(depth), texture)


def _rgbd(frame: AlignFrame):
    import open3d as o3d
    image = o3d.geometry.RGBDImage()
    image.color = o3d.geometry.Image(frame.intensity)
    image.depth = o3d.geometry.Image(frame.depth)
    return image


def _pinhole(K: np.ndarray, width: int, height: int):
    import open3d as o3d
    return o3d.camera.PinholeCameraIntrinsic(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                             float(K[1, 2]))


def align(source: AlignFrame, target: AlignFrame, K: np.ndarray, init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion source -> target (4 x 4, X_t = M X_s, the source depth's units) by Open3D's colour-term
    odometry from `init`, and its 6 x 6 information matrix (Open3D's J^T J at the solution)."""
    import open3d as o3d
    h, w = source.depth.shape
    scale = source.median_depth
    option = o3d.pipelines.odometry.OdometryOption(
        o3d.utility.IntVector(list(PYRAMID_ITERATIONS)), DEPTH_DIFF_FRACTION * scale, 0.0, 1e3 * scale)
    _ok, motion, info = o3d.pipelines.odometry.compute_rgbd_odometry(
        _rgbd(source), _rgbd(target), _pinhole(K, w, h), np.asarray(init, dtype=np.float64),
        o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm(), option)
    return np.asarray(motion, dtype=np.float64), np.asarray(info, dtype=np.float64)


@dataclass(frozen=True)
class EdgeCheck:
    """What one alignment measured, on the source pixels the motion takes inside the target with a depth there:
    `overlap` their share of the source's valid pixels; `residual` their mean absolute intensity difference
    after the warp; `depth_ratio` the median ratio of the target's depth to the warped source depth (the target
    depth's scale relative to the source's: the Sim(3) part of the edge); `depth_agreement` the share of them
    whose depths agree within `DEPTH_DIFF_FRACTION` once that ratio is divided out."""

    overlap: float
    residual: float
    depth_ratio: float
    depth_agreement: float
    pixels: int


def check(source: AlignFrame, target: AlignFrame, K: np.ndarray, motion: np.ndarray,
          stride: int = 1) -> EdgeCheck:
    """Measure `motion` (source -> target) on the two frames (EdgeCheck); every `stride`-th pixel."""
    depth = source.depth[::stride, ::stride].astype(np.float64)
    h, w = source.depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride].astype(np.float64)
    valid = depth > 0
    total = int(valid.sum())
    if total == 0:
        return EdgeCheck(0.0, math.inf, math.nan, 0.0, 0)
    z = depth[valid]
    x = (u[valid] - K[0, 2]) / K[0, 0] * z
    y = (v[valid] - K[1, 2]) / K[1, 1] * z
    pts = np.stack([x, y, z], axis=1) @ motion[:3, :3].T + motion[:3, 3]
    zt = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ut = K[0, 0] * pts[:, 0] / zt + K[0, 2]
        vt = K[1, 1] * pts[:, 1] / zt + K[1, 2]
    inside = (zt > 0) & (ut >= 0) & (ut <= w - 1) & (vt >= 0) & (vt <= h - 1)
    if not inside.any():
        return EdgeCheck(0.0, math.inf, math.nan, 0.0, 0)
    ut, vt, zt = ut[inside], vt[inside], zt[inside]
    target_depth = target.depth[np.rint(vt).astype(int), np.rint(ut).astype(int)].astype(np.float64)
    seen = target_depth > 0
    if seen.sum() < 16:
        return EdgeCheck(float(seen.sum()) / total, math.inf, math.nan, 0.0, int(seen.sum()))
    ratio = float(np.median(target_depth[seen] / zt[seen]))
    agree = np.abs(target_depth[seen] / ratio - zt[seen]) <= DEPTH_DIFF_FRACTION * zt[seen]
    source_intensity = source.intensity[::stride, ::stride][valid][inside][seen].astype(np.float64)
    warped = bilinear(target.intensity, ut[seen], vt[seen])
    return EdgeCheck(overlap=float(seen.sum()) / total, residual=float(np.abs(warped - source_intensity).mean()),
                     depth_ratio=ratio, depth_agreement=float(agree.mean()), pixels=int(seen.sum()))


def bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """`image` [H, W] sampled at (u, v) (pixel centres at integers, inside the image), bilinearly."""
    h, w = image.shape
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    a, b = u - u0, v - v0
    img = image.astype(np.float64)
    return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1]
            + (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])


def rotation_deg(motion: np.ndarray) -> float:
    """The rotation angle of a 4 x 4 motion, degrees."""
    cos = (np.trace(motion[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))
