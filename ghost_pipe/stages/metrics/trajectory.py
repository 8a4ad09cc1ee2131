"""Trajectory metrics: absolute trajectory error (ATE) and relative pose error (RPE), as `evo` computes them.

ATE: the predicted camera centres brought onto the GT centres by the least-squares Sim(3) (Umeyama with the
optimal scale, evo's `align(correct_scale=True)`), then the RMSE of the centre distances, in GT units
(evo's APE, translation part). A model's scale is arbitrary, so the scale is part of the alignment.
RPE: between consecutive evaluated frames, the relative motion's error (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) of the
Sim(3)-aligned prediction P against the GT Q: the RMSE of its translation (GT units) and the mean of its
rotation angle (degrees) (evo's RPE with delta 1 between the frames given).
"""

from __future__ import annotations

import numpy as np

from ghost_pipe.stages import sim3


def align_trajectory(pred_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray) -> np.ndarray:
    """The Sim(3) taking the predicted camera centres onto the GT's (least squares, optimal scale)."""
    return sim3.weighted_umeyama(pred_world_from_cam[:, :3, 3], gt_world_from_cam[:, :3, 3])


def trajectory_errors(pred_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray) -> dict[str, float]:
    """ATE and RPE (module docstring) of camera-to-world poses [n, 4, 4] (any world frame and scale for the
    prediction; the GT's units for the results)."""
    pred = np.asarray(pred_world_from_cam, dtype=np.float64)
    gt = np.asarray(gt_world_from_cam, dtype=np.float64)
    if len(pred) != len(gt) or len(pred) < 3:
        raise ValueError(f"trajectory metrics need >= 3 matching poses, got {len(pred)} and {len(gt)}")
    align = align_trajectory(pred, gt)
    scale, rotation, _ = sim3.parts(align)
    centres = sim3.apply(align, pred[:, :3, 3])
    ate = float(np.sqrt((np.linalg.norm(centres - gt[:, :3, 3], axis=1) ** 2).mean()))
    # The aligned prediction's poses: rotation R_align R_i, centre as moved (a rigid pose again).
    aligned = pred.copy()
    aligned[:, :3, :3] = rotation @ pred[:, :3, :3]
    aligned[:, :3, 3] = centres
    trans, angles = [], []
    for i in range(len(pred) - 1):
        rel_pred = np.linalg.inv(aligned[i]) @ aligned[i + 1]
        rel_gt = np.linalg.inv(gt[i]) @ gt[i + 1]
        error = np.linalg.inv(rel_gt) @ rel_pred
        trans.append(np.linalg.norm(error[:3, 3]))
        angles.append(np.degrees(np.linalg.norm(sim3.so3_log(sim3.orthonormalize(error[:3, :3])))))
    return {"ate_rmse": ate, "rpe_translation_rmse": float(np.sqrt(np.mean(np.square(trans)))),
            "rpe_rotation_deg": float(np.mean(angles)), "alignment_scale": scale, "frames": int(len(pred))}
