"""Camera metrics: relative rotation error (RRE) over frame pairs, in degrees.

Relative rotations R_j R_i^T do not depend on the world frame, so no alignment is needed and a wrong first
frame is not charged to every pair (the pairwise form of the relative pose error of VGGT / CO3D's RRA).
"""

from __future__ import annotations

import torch


def rotation_angle_deg(rotation: torch.Tensor) -> torch.Tensor:
    """Angle of rotation matrices [..., 3, 3] in degrees, as atan2(sin, cos): acos((trace - 1) / 2) alone loses
    about 0.03 deg to float32 rounding near zero, where a good model's errors are."""
    cos = (rotation.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    skew = rotation - rotation.transpose(-1, -2)                  # 2 sin(angle) [axis]_x
    sin = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1).norm(dim=-1) / 2.0
    return torch.rad2deg(torch.atan2(sin, cos))


def relative_rotation_errors(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    """Mean error (degrees) of the relative rotations R_j R_i^T, over all pairs i < j and consecutive pairs.

    pred, gt [S, 3, 3] camera-from-world rotations (any world frame for each, the same for all its frames).
    """
    pred, gt = torch.as_tensor(pred).double(), torch.as_tensor(gt).double()
    rel_pred = pred[None] @ pred[:, None].transpose(-1, -2)      # [i, j] = R_j R_i^T
    rel_gt = gt[None] @ gt[:, None].transpose(-1, -2)
    error = rotation_angle_deg(rel_pred.transpose(-1, -2) @ rel_gt)
    S = pred.shape[0]
    i, j = torch.triu_indices(S, S, offset=1)
    return {"all_pairs": float(error[i, j].mean()), "consecutive": float(error.diagonal(offset=1).mean())}
