"""Training and held-out clips, rendered on the training device as they are needed (no files).

Each clip comes from a fresh synthetic scene. What a clip is (scene seed, start frame, stride, focal length)
is drawn from a numpy generator keyed by (stream, run seed, step, item), so clip k of a run is the same
whether the run was interrupted or not: resuming needs only the step counter, no sampler state.

Seed ranges keep the sets apart:
    scenes below 500 000          demos, tests, `make-scene` (seed 0 by default): never trained on
    HELD_OUT_SEED_BASE + i        held-out evaluation clip i (the same for every run, so runs compare)
    [TRAIN_SEED_LOW, 2**31)       training scenes
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np
import torch

from ghost_pipe.datasets.synthetic import SyntheticScene
from ghost_pipe.model.device import as_float64
from ghost_pipe.training.config import TrainConfig

TRAIN_SEED_LOW = 1_000_000
TRAIN_SEED_HIGH = 2**31
HELD_OUT_SEED_BASE = 500_000
MAX_START_FRAME = 1000      # paths are defined for any frame; starts spread over 2-3 loops of the room
# Stream tags make the generators of different uses independent even for equal (seed, step, item).
_TRAIN_STREAM, _HELD_OUT_STREAM, _CALIBRATION_STREAM = 1, 2, 3


@dataclass(frozen=True)
class ClipSpec:
    """Which frames of which scene a clip is, and through which lens."""

    scene_seed: int
    start: int
    stride: int
    fov_w_deg: float        # horizontal field of view; square pixels, principal point at the centre

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainingClip:
    """A clip with its ground truth in the first frame's camera (metres; not yet scale-normalised)."""

    images: torch.Tensor           # [S, 3, H, W] in [0, 1]
    depth: torch.Tensor            # [S, H, W] camera z of each frame
    points: torch.Tensor           # [S, H, W, 3] in the first frame's camera coordinates
    valid: torch.Tensor            # [S, H, W] bool: pixels with a finite positive depth
    cam_from_first: torch.Tensor   # [S, 4, 4] camera i from camera 0 (OpenCV axes); [0] is the identity
    intrinsic: torch.Tensor        # [3, 3] pixels
    spec: ClipSpec

    def frames(self, start: int, stop: int) -> TrainingClip:
        """Frames start .. stop - 1, their ground truth still in frame 0's camera (a chunk of the clip)."""
        return replace(self, images=self.images[start:stop], depth=self.depth[start:stop],
                       points=self.points[start:stop], valid=self.valid[start:stop],
                       cam_from_first=self.cam_from_first[start:stop])


def _draw_spec(rng: np.random.Generator, scene_seed: int, cfg: TrainConfig) -> ClipSpec:
    lo, hi = cfg.stride_range
    return ClipSpec(
        scene_seed=scene_seed,
        start=int(rng.integers(0, MAX_START_FRAME)),
        stride=int(rng.integers(lo, hi + 1)),
        fov_w_deg=float(rng.uniform(*cfg.fov_range_deg)),
    )


def train_clip_spec(cfg: TrainConfig, step: int, item: int) -> ClipSpec:
    """Clip `item` of optimizer step `step` of the run seeded `cfg.seed`."""
    rng = np.random.default_rng([_TRAIN_STREAM, cfg.seed, step, item])
    return _draw_spec(rng, int(rng.integers(TRAIN_SEED_LOW, TRAIN_SEED_HIGH)), cfg)


def calibration_clip_spec(cfg: TrainConfig, index: int) -> ClipSpec:
    """Clips for timing steps before training (a stream of their own, so training clips are untouched)."""
    rng = np.random.default_rng([_CALIBRATION_STREAM, cfg.seed, index])
    return _draw_spec(rng, int(rng.integers(TRAIN_SEED_LOW, TRAIN_SEED_HIGH)), cfg)


def held_out_clip_spec(cfg: TrainConfig, index: int) -> ClipSpec:
    """Held-out clip `index`: independent of the run seed, so every run is measured on the same scenes."""
    rng = np.random.default_rng([_HELD_OUT_STREAM, index])
    return _draw_spec(rng, HELD_OUT_SEED_BASE + index, cfg)


def render_training_clip(spec: ClipSpec, cfg: TrainConfig, device: str | torch.device) -> TrainingClip:
    """Ray-cast the clip on `device` and re-base its ground truth on the first frame's camera."""
    focal = (cfg.width / 2.0) / math.tan(math.radians(spec.fov_w_deg) / 2.0)
    scene = SyntheticScene(spec.scene_seed, width=cfg.width, height=cfg.height, focal=focal, device=device)
    view = scene.render_clip(spec.start, cfg.frames, stride=spec.stride)
    # The renderer runs under inference mode; clones are ordinary tensors that autograd may save.
    # Re-based in float64 (on the CPU where the device has none: MPS), then back to the device in float32.
    cam_from_world = as_float64(view.cam_from_world.clone())                  # [S, 4, 4]
    first_from_world = cam_from_world[0]
    world_from_first = torch.linalg.inv(first_from_world)
    cam_from_first = cam_from_world @ world_from_first                          # world' = cam0_from_world
    rotation, translation = first_from_world[:3, :3], first_from_world[:3, 3]
    points = (as_float64(view.points.clone()) @ rotation.T + translation).to(device, torch.float32)  # [S, H, W, 3]
    depth = view.depth.clone()
    images = view.rgb.clone() if cfg.supersample == 1 else _supersampled(spec, cfg, focal, device)
    return TrainingClip(
        images=images.permute(0, 3, 1, 2).contiguous(),
        depth=depth,
        points=points,
        valid=torch.isfinite(depth) & (depth > 0),
        cam_from_first=cam_from_first.to(device, torch.float32),
        intrinsic=view.intrinsic.clone(),
        spec=spec,
    )


def _supersampled(spec: ClipSpec, cfg: TrainConfig, focal: float, device: str | torch.device) -> torch.Tensor:
    """The clip's images [S, H, W, 3] rendered at `cfg.supersample` times the size and brought down as decode
    brings frames down (datasets/crop_resize.py: 8-bit, Lanczos), the same scene and path (a block of k x k
    fine pixels centres on its coarse pixel to within (k - 1) / 2k of a pixel: nothing the losses resolve)."""
    k = cfg.supersample
    scene = SyntheticScene(spec.scene_seed, width=k * cfg.width, height=k * cfg.height, focal=k * focal, device=device)
    fine = scene.render_clip(spec.start, cfg.frames, stride=spec.stride).rgb
    frames = (fine.clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    small = [cv2.resize(f, (cfg.width, cfg.height), interpolation=cv2.INTER_LANCZOS4) for f in frames]
    return torch.from_numpy(np.stack(small)).to(device, torch.float32) / 255.0
