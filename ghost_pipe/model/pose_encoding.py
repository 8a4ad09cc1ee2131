"""The 9-value pose encoding "absT_quaR_FoV" and its conversion to matrices (MODEL.md s.5)."""

from __future__ import annotations

import torch

from ghost_pipe.model.device import as_float64


def quat_to_rotation(q: torch.Tensor) -> torch.Tensor:
    """Scalar-last quaternion [..., 4] (x, y, z, w), not necessarily unit -> rotation [..., 3, 3].

    Uses s = 2 / |q|^2, so a non-normalised network output still gives a rotation.
    """
    i, j, k, r = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    m = torch.stack([
        1 - s * (j * j + k * k), s * (i * j - k * r), s * (i * k + j * r),
        s * (i * j + k * r), 1 - s * (i * i + k * k), s * (j * k - i * r),
        s * (i * k - j * r), s * (j * k + i * r), 1 - s * (i * i + j * j),
    ], dim=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def pose_encoding_to_extri_intri(pose_enc: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[..., 9] -> extrinsic [..., 3, 4] (camera-from-world, OpenCV axes), intrinsic [..., 3, 3] in pixels
    of the network input (principal point at the image centre, zero skew)."""
    t, q, fov_h, fov_w = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7], pose_enc[..., 8]
    extrinsic = torch.cat([quat_to_rotation(q), t[..., None]], dim=-1)
    fy = (height / 2.0) / torch.tan(fov_h / 2.0)
    fx = (width / 2.0) / torch.tan(fov_w / 2.0)
    intrinsic = torch.zeros(pose_enc.shape[:-1] + (3, 3), dtype=pose_enc.dtype, device=pose_enc.device)
    intrinsic[..., 0, 0] = fx
    intrinsic[..., 1, 1] = fy
    intrinsic[..., 0, 2] = width / 2.0
    intrinsic[..., 1, 2] = height / 2.0
    intrinsic[..., 2, 2] = 1.0
    return extrinsic, intrinsic


def rotation_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation [..., 3, 3] -> unit quaternion [..., 4] scalar-last (x, y, z, w), w >= 0."""
    m = as_float64(R.reshape(-1, 3, 3))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # The four candidate magnitudes; pick the largest for numerical stability (Shepperd's method).
    cand = torch.stack([1 + tr, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                        1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1)
    best = cand.argmax(-1)
    out = torch.empty(m.shape[0], 4, dtype=torch.float64, device=m.device)
    for b in range(4):
        sel = best == b
        if not sel.any():
            continue
        mm, c = m[sel], cand[sel, b]
        s = 2.0 * torch.sqrt(c.clamp_min(1e-12))
        if b == 0:
            q = torch.stack([(mm[:, 2, 1] - mm[:, 1, 2]) / s, (mm[:, 0, 2] - mm[:, 2, 0]) / s,
                             (mm[:, 1, 0] - mm[:, 0, 1]) / s, s / 4], -1)
        elif b == 1:
            q = torch.stack([s / 4, (mm[:, 0, 1] + mm[:, 1, 0]) / s, (mm[:, 0, 2] + mm[:, 2, 0]) / s,
                             (mm[:, 2, 1] - mm[:, 1, 2]) / s], -1)
        elif b == 2:
            q = torch.stack([(mm[:, 0, 1] + mm[:, 1, 0]) / s, s / 4, (mm[:, 1, 2] + mm[:, 2, 1]) / s,
                             (mm[:, 0, 2] - mm[:, 2, 0]) / s], -1)
        else:
            q = torch.stack([(mm[:, 0, 2] + mm[:, 2, 0]) / s, (mm[:, 1, 2] + mm[:, 2, 1]) / s, s / 4,
                             (mm[:, 1, 0] - mm[:, 0, 1]) / s], -1)
        out[sel] = q
    out = out / out.norm(dim=-1, keepdim=True)
    out = torch.where(out[:, 3:4] < 0, -out, out)
    return out.to(R.device, R.dtype).reshape(R.shape[:-2] + (4,))
