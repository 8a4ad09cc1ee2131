"""Held-out evaluation against the trivial baselines (issue 12's bars are stated against these): the mean depth
map of the training data, a constant depth, the identity rotation.

    depth     AbsRel after one median scale per clip (the model's unit is arbitrary), and delta < 1.25;
              baseline: the mean GT depth map of a few training clips, median-scaled the same way
    rotation  mean angle (degrees) between predicted and true relative rotations R_j R_i^T, over all frame
              pairs i < j and over consecutive pairs; baseline: the identity for every frame
"""

from __future__ import annotations

import torch

from ghost_pipe.model import StreamVGGT
from ghost_pipe.model.device import as_float64, float64_device
from ghost_pipe.model.pose_encoding import pose_encoding_to_extri_intri
from ghost_pipe.stages.metrics.pose import relative_rotation_errors
from ghost_pipe.training.config import TrainConfig
from ghost_pipe.training.data import held_out_clip_spec, render_training_clip, train_clip_spec
from ghost_pipe.training.device import autocast


def median_scaled_depth_errors(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> dict[str, float]:
    """AbsRel and delta < 1.25 of `pred` scaled by median(gt) / median(pred) over the clip's valid pixels."""
    p, g = as_float64(pred[valid]), as_float64(gt[valid])
    p = p * (g.median() / p.median())
    ratio = torch.maximum(p / g, g / p)
    return {"abs_rel": float(((p - g).abs() / g).mean()), "delta1": float((ratio < 1.25).double().mean())}


def mean_depth_map(cfg: TrainConfig, num_clips: int, device: torch.device) -> torch.Tensor:
    """The training set's mean depth map [H, W] (metres), estimated from the first `num_clips` training clips."""
    total = torch.zeros(cfg.height, cfg.width, dtype=torch.float64, device=float64_device(device))
    count = torch.zeros_like(total)
    for step in range(num_clips):
        clip = render_training_clip(train_clip_spec(cfg, step, 0), cfg, device)
        total += torch.where(clip.valid, clip.depth, 0.0).sum(0).to(total.device)
        count += clip.valid.sum(0).to(total.device)
    return (total / count.clamp(min=1)).float()


@torch.no_grad()
def evaluate_held_out(model: StreamVGGT, cfg: TrainConfig, num_clips: int, mean_depth: torch.Tensor,
                      device: torch.device) -> dict:
    """Metrics of `model` and of the baselines on held-out clips 0 .. num_clips - 1, averaged over clips."""
    was_training = model.training
    model.eval()
    rows = []
    for index in range(num_clips):
        spec = held_out_clip_spec(cfg, index)
        clip = render_training_clip(spec, cfg, device)
        with autocast(device):
            out = model.forward_clip(clip.images, cfg.context_frames)
        pose_enc = out["pose_enc"].float()
        extrinsic, _ = pose_encoding_to_extri_intri(pose_enc, cfg.height, cfg.width)
        gt_rotation = clip.cam_from_first[:, :3, :3]
        identity = torch.eye(3, device=device).expand_as(gt_rotation)
        baseline_depth = mean_depth.to(device).expand_as(clip.depth)
        rows.append({
            "spec": spec.to_dict(),
            "model": {**median_scaled_depth_errors(out["depth"].float(), clip.depth, clip.valid),
                      **rotation_keys(relative_rotation_errors(extrinsic[:, :3, :3], gt_rotation))},
            "baseline": {**median_scaled_depth_errors(baseline_depth, clip.depth, clip.valid),
                         **rotation_keys(relative_rotation_errors(identity, gt_rotation))},
            # A constant depth (any constant: the median scaling makes them equal), the weakest baseline.
            "constant": median_scaled_depth_errors(torch.ones_like(clip.depth), clip.depth, clip.valid),
        })
    model.train(was_training)
    summary = {name: {key: _mean([r[name][key] for r in rows]) for key in rows[0][name]}
               for name in ("model", "baseline", "constant")} if rows else {"model": {}, "baseline": {}, "constant": {}}
    return {"clips": num_clips, **summary, "per_clip": rows}


def rotation_keys(errors: dict[str, float]) -> dict[str, float]:
    """relative_rotation_errors' figures under the held-out keys (rotation_deg_all_pairs, ..._consecutive)."""
    return {f"rotation_deg_{k}": v for k, v in errors.items()}


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)    # a NaN from a diverged model stays visible
