"""Held-out clips streamed the way the demo streams them: one frame per `StreamVGGT.step`, the cache bounded by
an eviction policy at a budget of so many frames' tokens a layer, every frame kept (stride 1).

Why a second held-out measure: phases 1-4 of the demo model improved the whole-clip held-out figures
(evaluation.py: 8-16 frames, full context) while the demo (240 frames under GHOST at 12 frames a layer) got
worse. This one measures the path the demo takes, on several scenes never trained on, without the demo's
fusion and meshing, so a candidate can be compared with the shipped weights in a few minutes and on more
than the demo's one scene (the demo's figures are chaotic: one field of view collapsing moves them by tens
of per cent).

    depth       AbsRel with one median scale per clip (a scale that drifts along the stream counts)
    rotation    mean relative-rotation error over all pairs and consecutive pairs of frames with a finite
                camera, against the identity's on the same pairs (evaluation.py's definitions)
    nonfinite   frames whose predicted camera is not finite (they are left out of the rotation means)
"""

from __future__ import annotations

import torch

from ghost_pipe.eviction import policy_state
from ghost_pipe.model import StreamVGGT
from ghost_pipe.stages.metrics.pose import relative_rotation_errors
from ghost_pipe.training.config import TrainConfig
from ghost_pipe.training.data import held_out_clip_spec, render_training_clip
from ghost_pipe.training.evaluation import median_scaled_depth_errors, rotation_keys

# Held-out clip indices of this measure start here, apart from evaluation.py's (0 .. eval_clips - 1), so the
# two never share a scene.
FIRST_CLIP = 1000


@torch.no_grad()
def evaluate_streamed(model: StreamVGGT, num_clips: int, frames: int, height: int, width: int, policy: str = "ghost",
                      frames_per_layer: int = 12, device: str | torch.device = "cpu", supersample: int = 1,
                      on_clip=None) -> dict:
    """Means over `num_clips` held-out clips of `frames` consecutive frames at height x width, streamed under
    `policy` at `frames_per_layer` frames' tokens a layer ("full": no eviction), and the identity's rotation
    errors on the same frames; per-clip rows under "per_clip". supersample: TrainConfig.supersample (3: the
    demo's frames, 3x renders brought down). on_clip(clip, outputs) -> dict: more figures of a clip from its
    rendered clip and the model's step outputs (a benchmark's: the track stage's cameras), under "extra"."""
    # The clip recipe (size, frames, stride 1); the preset is the model's own config (checks the patch size).
    cfg = TrainConfig(preset=model.cfg, frames=frames, height=height, width=width, stride_range=(1, 1),
                      supersample=supersample)
    per_frame = model.cfg.tokens_per_frame(height, width)
    budget = None if policy == "full" else frames_per_layer * per_frame * model.cfg.depth
    rows = []
    for index in range(FIRST_CLIP, FIRST_CLIP + num_clips):
        clip = render_training_clip(held_out_clip_spec(cfg, index), cfg, device)
        state = policy_state(model, policy, budget, "uniform" if budget else None, image_size=(height, width))
        outs = [model.step(image, state) for image in clip.images]
        depth = torch.stack([o.depth for o in outs]).float()
        extrinsic = torch.stack([o.extrinsic for o in outs]).float()
        finite = torch.isfinite(extrinsic).flatten(1).all(1) & \
            torch.isfinite(torch.stack([o.intrinsic for o in outs])).flatten(1).all(1)
        rotation = extrinsic[:, :3, :3]
        gt = clip.cam_from_first[:, :3, :3][finite]
        identity = torch.eye(3, device=gt.device).expand_as(gt)
        rows.append({
            "spec": clip.spec.to_dict(),
            "model": {**median_scaled_depth_errors(depth, clip.depth, clip.valid),
                      **rotation_keys(relative_rotation_errors(rotation[finite], gt)),
                      "nonfinite": int((~finite).sum())},
            "identity": rotation_keys(relative_rotation_errors(identity, gt)),
            **({"extra": on_clip(clip, outs)} if on_clip is not None else {}),
        })
    summary = {name: {key: sum(r[name][key] for r in rows) / len(rows) for key in rows[0][name]}
               for name in ("model", "identity")}
    return {"clips": num_clips, "frames": frames, "policy": policy, "frames_per_layer": frames_per_layer,
            **summary, "per_clip": rows}
