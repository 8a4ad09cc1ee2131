"""The training recipe as data: every number that changes what a run computes, saved in each checkpoint."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ghost_pipe.model import get_config

# Options that only change how long a session runs or where, not what a step computes: a resumed run may change
# them freely (everything else must match the checkpoint, or the run would not continue identically).
SESSION_OPTIONS = frozenset({"minutes", "checkpoint_minutes", "device", "eval_clips", "baseline_clips"})


class TrainConfigError(ValueError):
    """A recipe that cannot run (bad size, bad range) or that contradicts the checkpoint being resumed."""


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "small"
    steps: int | None = None            # schedule length (optimizer steps); None: fitted to the time budget
    frames: int = 8                     # frames per clip (S)
    height: int = 98                    # network input, multiples of the patch size
    width: int = 126
    batch: int = 1                      # clips per optimizer step (gradients accumulated clip by clip)
    lr: float = 3e-4                    # peak learning rate
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int | None = None     # None: 5 % of the schedule
    min_lr_ratio: float = 0.01          # the cosine ends at lr * min_lr_ratio
    grad_clip: float = 1.0              # max global gradient norm
    seed: int = 0                       # initialisation and the training clip stream
    # Camera motion per clip: frame stride drawn uniformly from this range (the scene paths turn once every
    # 300-500 frames, so stride 1 is a slow pan and stride 8 a fast one).
    stride_range: tuple[int, int] = (1, 8)
    # Horizontal field of view drawn per clip (degrees); the generator's default (7-Scenes) is 62.7 deg (2 atan(320 / 525)).
    fov_range_deg: tuple[float, float] = (55.0, 70.0)
    alpha: float = 0.2                  # weight of -log(confidence) (DUSt3R eq. 3; VGGT sec. 3.3)
    camera_weight: float = 1.0          # VGGT: L = L_camera + L_depth + L_pmap (no track head here)
    depth_weight: float = 1.0
    points_weight: float = 1.0
    gradient_weight: float = 1.0        # the confidence-weighted image-gradient term of VGGT's depth/point loss
    # Steps over which the camera and point terms ramp in linearly from 0 (depth first: issue 12's probes saw
    # the full loss stall while depth alone moved); 0 = all terms from the start.
    ramp_steps: int = 0
    layer_scale: float = 0.01           # LayerScale start (init.py); 1.0 learns faster on shallow stacks
    pool_size: int = 0                  # clips pre-rendered once (pool.py) and drawn from; 0: a fresh clip a step
    # Start from these weights (a model.safetensors of an earlier run of the same preset) instead of the
    # initialisation: a second phase with another clip recipe (longer clips, faster camera motion).
    init_weights: str = ""
    # Global attention's context in training and held-out clips: 0 = every earlier frame (the full cache);
    # N = frame 0 and the newest N frames, what the `recent` policy at N + 1 frames a layer keeps. The demo
    # streams 240 frames under GHOST at 12 frames a layer: clips longer than that window teach the camera
    # head to place a frame whose earlier neighbours have left the cache (phases 1-4 trained on full context
    # and lost on the long streamed path).
    context_frames: int = 0
    # Images rendered at this many times the clip's size and brought down as decode brings a video's frames
    # down (Lanczos, 8-bit), the ground truth rendered at the clip's size, as the demo's 378 x 294 renders
    # reach the model at 126 x 98. 1: direct renders. Measured on the shipped weights: the same streamed
    # held-out figures either way (tests/benchmarks/README.md), so the direct renders stay the default.
    supersample: int = 1
    # Truncated gradients through a detached cache: with context_frames N > 0, a clip goes through the model
    # this many frames at a time, each chunk's backward run before the next chunk's forward and the carried
    # keys and values detached, so memory is bounded by the chunk, not the clip, and clips as long as the
    # demo's stream (240 frames) fit in memory (a 120-frame clip in one pass held 14 GB). The forward
    # outputs equal the one-pass clip's; only gradients across a chunk boundary are dropped. 0: one pass.
    chunk_frames: int = 0

    def __post_init__(self) -> None:
        try:
            model = get_config(self.preset)
        except ValueError as exc:
            raise TrainConfigError(str(exc)) from None
        p = model.patch_size
        if self.height < p or self.width < p or self.height % p or self.width % p:
            raise TrainConfigError(f"--height {self.height} / --width {self.width} must be positive multiples of {p}")
        checks = [
            (self.frames >= 2, f"--frames {self.frames}: a clip needs at least 2 frames (relative poses)"),
            (self.steps is None or self.steps >= 1, f"--steps {self.steps} must be at least 1"),
            (self.batch >= 1, f"--batch {self.batch} must be at least 1"),
            (math.isfinite(self.lr) and self.lr > 0, f"--lr {self.lr} must be a positive number"),
            (self.warmup_steps is None or self.warmup_steps >= 0, f"warmup_steps {self.warmup_steps} < 0"),
            (1 <= self.stride_range[0] <= self.stride_range[1],
             f"stride_range {self.stride_range} is not 1 <= lo <= hi"),
            (0 < self.fov_range_deg[0] <= self.fov_range_deg[1] < 180,
             f"fov_range_deg {self.fov_range_deg} is not within (0, 180) degrees"),
            (self.alpha > 0, f"alpha {self.alpha} must be positive"),
            (self.grad_clip > 0, f"grad_clip {self.grad_clip} must be positive"),
            (self.ramp_steps >= 0, f"ramp_steps {self.ramp_steps} < 0"),
            (self.layer_scale > 0, f"layer_scale {self.layer_scale} must be positive"),
            (self.pool_size >= 0, f"pool_size {self.pool_size} < 0"),
            (self.context_frames >= 0, f"--context-frames {self.context_frames} < 0"),
            (self.supersample >= 1, f"--supersample {self.supersample} must be at least 1"),
            (self.chunk_frames >= 0, f"--chunk-frames {self.chunk_frames} < 0"),
            (not self.chunk_frames or self.context_frames > 0,
             f"--chunk-frames {self.chunk_frames} needs --context-frames: a chunk carries a bounded window "
             "of earlier frames (the full cache would carry the whole clip)"),
        ]
        for ok, message in checks:
            if not ok:
                raise TrainConfigError(message)

    def resolved(self, steps: int) -> TrainConfig:
        """The config with the schedule fixed: `steps` and a concrete warmup."""
        warmup = self.warmup_steps if self.warmup_steps is not None else max(1, round(0.05 * steps))
        return replace(self, steps=steps, warmup_steps=min(warmup, steps))

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in data.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TrainConfigError(f"unknown training option(s) {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    def for_resume(self, explicit: dict[str, Any]) -> TrainConfig:
        """This (saved) config, after checking that options the user gave again agree with it."""
        differing = []
        for key, value in explicit.items():
            if key in SESSION_OPTIONS:
                continue
            saved = getattr(self, key)
            if key == "steps" and value is None:
                continue
            if (tuple(value) if isinstance(value, list) else value) != saved:
                differing.append(f"{key}={value!r} (checkpoint: {saved!r})")
        if differing:
            raise TrainConfigError("--resume continues the checkpoint's recipe; these options differ: "
                                   + ", ".join(differing))
        return self
