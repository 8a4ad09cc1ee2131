"""Training losses in the style of VGGT (sec. 3.3) and DUSt3R (eq. 2-3), on one clip.

Scale: the ground truth is divided by one number per clip, the mean distance to the origin of the valid
first-frame points (the origin is camera 0, so this is the mean range of frame 0's pixels). As VGGT, only the
ground truth is normalised and the prediction is regressed to it directly, so the network learns to output a
fixed unit (DESIGN.md: "scale is normalised, model units"); a prediction-side normalisation would leave the
scale free and the streamed outputs would not share one. Unlike VGGT, which normalises by all frames, the
scale comes from frame 0 alone: the model is frame-causal, and frame 0's scale is the only one it can know
when it predicts frame 0; every later frame is then expressed in units fixed before it was seen.

Regression terms are confidence-weighted, c * err - alpha * log(c) (DUSt3R eq. 3), averaged over valid
pixels, plus VGGT's confidence-weighted image-gradient term. The camera loss is L1 on the 9-value encoding:
translation (in the same normalised units), quaternion (sign-invariant: q and -q are the same rotation) and
field of view (from the intrinsics), weighted 1 : 1 : 0.5 as VGGT.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ghost_pipe.model.pose_encoding import rotation_to_quat
from ghost_pipe.training.data import TrainingClip

FOV_WEIGHT = 0.5   # VGGT's weight of the focal/FoV term against translation and rotation


@dataclass(frozen=True)
class LossWeights:
    alpha: float = 0.2
    camera: float = 1.0
    depth: float = 1.0
    points: float = 1.0
    gradient: float = 1.0


def scene_scale(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean distance to the origin of frame 0's valid points. points [S, H, W, 3], valid [S, H, W] -> []."""
    distance = points[0].norm(dim=-1)
    mask = valid[0]
    if not bool(mask.any()):
        raise ValueError("the first frame has no valid ground-truth pixel; its scale is undefined")
    return distance[mask].mean()


def gt_pose_encoding(cam_from_first: torch.Tensor, intrinsic: torch.Tensor, height: int, width: int,
                     scale: torch.Tensor | float) -> torch.Tensor:
    """Ground truth in the model's encoding: [S, 9] = [t / scale, quaternion xyzw, fov_h, fov_w].

    The field of view follows from the intrinsics, fov = 2 atan((size / 2) / focal), the inverse of
    `pose_encoding_to_extri_intri` (which puts the principal point at the image centre, as the generator does).
    """
    S = cam_from_first.shape[0]
    t = cam_from_first[:, :3, 3] / scale
    q = rotation_to_quat(cam_from_first[:, :3, :3])
    fov_h = 2.0 * torch.atan((height / 2.0) / intrinsic[1, 1])
    fov_w = 2.0 * torch.atan((width / 2.0) / intrinsic[0, 0])
    fov = torch.stack([fov_h, fov_w]).to(t.dtype).expand(S, 2)
    return torch.cat([t, q.to(t.dtype), fov], dim=-1)


def confidence_weighted(error: torch.Tensor, conf: torch.Tensor, valid: torch.Tensor, alpha: float) -> torch.Tensor:
    """mean over valid pixels of conf * error - alpha * log(conf) (DUSt3R eq. 3). All [S, H, W]."""
    return (conf * error - alpha * torch.log(conf))[valid].mean()


def gradient_term(pred: torch.Tensor, gt: torch.Tensor, conf: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Confidence-weighted L2 error of horizontal and vertical finite differences (VGGT's gradient loss).

    pred, gt [S, H, W, C]; conf, valid [S, H, W]. A difference counts where both of its pixels are valid and
    is weighted by the confidence of its first pixel. Zero for a prediction off by a constant.
    """
    total, count = pred.new_zeros(()), 0
    for dim in (1, 2):                                                     # rows (vertical), columns
        n = pred.shape[dim] - 1
        d_pred = pred.narrow(dim, 1, n) - pred.narrow(dim, 0, n)
        d_gt = gt.narrow(dim, 1, n) - gt.narrow(dim, 0, n)
        both = valid.narrow(dim, 1, n) & valid.narrow(dim, 0, n)
        error = (d_pred - d_gt).norm(dim=-1) * conf.narrow(dim, 0, n)
        total = total + error[both].sum()
        count += int(both.sum())
    return total / max(count, 1)


def quaternion_distance(q_pred: torch.Tensor, q_gt: torch.Tensor) -> torch.Tensor:
    """Sign-invariant L1 distance [...]: min(|q - g|_1, |q + g|_1), since q and -q are one rotation."""
    return torch.minimum((q_pred - q_gt).abs().sum(-1), (q_pred + q_gt).abs().sum(-1))


def camera_loss(pose_enc: torch.Tensor, gt_enc: torch.Tensor) -> dict[str, torch.Tensor]:
    """L1 terms on translation, rotation and field of view, each averaged over frames. Both [S, 9]."""
    return {
        "translation": (pose_enc[:, :3] - gt_enc[:, :3]).abs().sum(-1).mean(),
        "rotation": quaternion_distance(pose_enc[:, 3:7], gt_enc[:, 3:7]).mean(),
        "fov": (pose_enc[:, 7:9] - gt_enc[:, 7:9]).abs().sum(-1).mean(),
    }


def clip_loss(pred: dict[str, torch.Tensor], clip: TrainingClip, weights: LossWeights = LossWeights(),
              scale: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The total loss of one clip's `forward_clip` output and its parts (as floats, for logging). scale:
    the ground truth's unit when `clip` is a chunk of a longer clip (the whole clip's scene_scale, from its
    frame 0); None: this clip's own."""
    pred = {k: v.float() for k, v in pred.items()}       # losses in fp32 even when the forward ran in bf16
    S, H, W = clip.depth.shape
    valid = clip.valid
    if scale is None:
        scale = scene_scale(clip.points, valid)
    depth_gt = (clip.depth / scale).nan_to_num(0.0)      # invalid pixels are masked; keep their values finite
    points_gt = (clip.points / scale).nan_to_num(0.0)
    depth_error = (pred["depth"] - depth_gt).abs()
    depth = confidence_weighted(depth_error, pred["depth_conf"], valid, weights.alpha)
    points_error = (pred["points"] - points_gt).norm(dim=-1)
    points = confidence_weighted(points_error, pred["points_conf"], valid, weights.alpha)
    if weights.gradient:
        depth = depth + weights.gradient * gradient_term(pred["depth"][..., None], depth_gt[..., None],
                                                         pred["depth_conf"], valid)
        points = points + weights.gradient * gradient_term(pred["points"], points_gt, pred["points_conf"], valid)
    gt_enc = gt_pose_encoding(clip.cam_from_first, clip.intrinsic, H, W, scale)
    cam = camera_loss(pred["pose_enc"], gt_enc)
    camera = cam["translation"] + cam["rotation"] + FOV_WEIGHT * cam["fov"]
    total = weights.camera * camera + weights.depth * depth + weights.points * points
    parts = {"loss": total, "depth": depth, "points": points, "camera": camera,
             **{f"camera_{k}": v for k, v in cam.items()}}
    return total, {k: float(v.detach()) for k, v in parts.items()}

