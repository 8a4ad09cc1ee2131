"""A pre-rendered pool of training clips on disk, so the training loop spends its time on the model.

Rendering a clip ray-casts every pixel of every frame (about 45 ms for 8 frames at 126 x 98 on one core here,
more for larger clips and on a busy machine): the pool renders `size` clips once, deterministically from the
run seed (pool clip i is `train_clip_spec(cfg, i, 0)`), in shards of safetensors, so steps never wait for the
renderer and the mean-depth baseline can be taken over exactly the data trained on. A run draws its clips from
the pool by (seed, step, item), so resuming still needs nothing but the step counter. `ClipSource` is what the
loop asks for clips: the pool when `cfg.pool_size` > 0, else the renderer, a fresh clip per step.

    POOL/MANIFEST.json                     what the pool holds (render options, generator version, shard list)
    POOL/shard-00000.safetensors           images uint8, depth, points, cam_from_first, intrinsic, per clip

A pool is keyed by everything that changes what it holds; a pool whose manifest differs is refused, not reused.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm
from safetensors import safe_open
from safetensors.torch import load_file

from ghost_pipe.datasets.synthetic import GENERATOR_VERSION
from ghost_pipe.io.atomic import commit_file, save_safetensors, tmp_name
from ghost_pipe.training.config import TrainConfig
from ghost_pipe.training.data import (ClipSpec, TrainingClip, calibration_clip_spec, render_training_clip,
                                      train_clip_spec)
from ghost_pipe.training.evaluation import mean_depth_map

MANIFEST = "MANIFEST.json"
SHARD_CLIPS = 32
_POOL_STREAM = 4     # the generator tag of pool draws (data.py uses 1-3)


class PoolError(RuntimeError):
    """A pool folder that holds other clips than the run asks for."""


def pool_key(cfg: TrainConfig, size: int) -> dict:
    return {"format": "ghost-pipe-clip-pool/1", "generator_version": GENERATOR_VERSION, "seed": cfg.seed,
            "size": size, "frames": cfg.frames, "height": cfg.height, "width": cfg.width,
            "stride_range": list(cfg.stride_range), "fov_range_deg": list(cfg.fov_range_deg),
            # Supersampled images are other pixels; direct renders keep the key earlier pools were made with.
            **({"supersample": cfg.supersample} if cfg.supersample != 1 else {})}


def _shard_name(index: int) -> str:
    return f"shard-{index:05d}.safetensors"


def build_pool(pool_dir: str | Path, cfg: TrainConfig, size: int, device: str | torch.device = "cpu",
               progress: Callable[[int], None] | None = None) -> Path:
    """Render the pool into `pool_dir` (shards already written are kept: an interrupted build continues)."""
    pool_dir = Path(pool_dir)
    pool_dir.mkdir(parents=True, exist_ok=True)
    key = pool_key(cfg, size)
    manifest_path = pool_dir / MANIFEST
    if manifest_path.exists():
        existing = json.loads(manifest_path.read_text())
        if existing.get("key") != key:
            raise PoolError(f"{pool_dir}: holds a pool made with {existing.get('key')}, not {key}; "
                            "use another folder or delete it")
        if existing.get("complete"):
            return pool_dir
    shards = []
    for shard in range(0, (size + SHARD_CLIPS - 1) // SHARD_CLIPS):
        path = pool_dir / _shard_name(shard)
        shards.append(path.name)
        if path.exists():
            if progress:
                progress(min(SHARD_CLIPS, size - shard * SHARD_CLIPS))
            continue
        tensors: dict[str, torch.Tensor] = {}
        specs = []
        for i in range(shard * SHARD_CLIPS, min(size, (shard + 1) * SHARD_CLIPS)):
            clip = render_training_clip(train_clip_spec(cfg, i, 0), cfg, device)
            tensors[f"{i}.images"] = (clip.images * 255.0).round().clamp(0, 255).to(torch.uint8).cpu()
            tensors[f"{i}.depth"] = clip.depth.float().cpu().contiguous()
            tensors[f"{i}.points"] = clip.points.float().cpu().contiguous()
            tensors[f"{i}.cam_from_first"] = clip.cam_from_first.float().cpu().contiguous()
            tensors[f"{i}.intrinsic"] = clip.intrinsic.float().cpu().contiguous()
            specs.append(clip.spec.to_dict())
            if progress:
                progress(1)
        tmp = tmp_name(path)
        save_safetensors(tensors, tmp, metadata={"specs": json.dumps(specs)})
        commit_file(tmp, path)
        manifest_path.write_text(json.dumps({"key": key, "shards": shards, "complete": False}, indent=1))
    manifest_path.write_text(json.dumps({"key": key, "shards": shards, "complete": True}, indent=1))
    return pool_dir


class ClipPool:
    """The pool in memory (8 frames at 126x98: 0.3 MB of uint8 images, about 1.9 MB with depth and points)."""

    def __init__(self, pool_dir: str | Path, cfg: TrainConfig, size: int) -> None:
        pool_dir = Path(pool_dir)
        manifest = json.loads((pool_dir / MANIFEST).read_text())
        if manifest.get("key") != pool_key(cfg, size) or not manifest.get("complete"):
            raise PoolError(f"{pool_dir}: not a complete pool for this recipe ({pool_key(cfg, size)})")
        self.cfg = cfg
        self.clips: list[dict[str, torch.Tensor]] = []
        self.specs: list[ClipSpec] = []
        for name in manifest["shards"]:
            tensors = load_file(str(pool_dir / name))
            with safe_open(str(pool_dir / name), "pt") as f:
                specs = json.loads(f.metadata()["specs"])
            first = min(int(k.split(".")[0]) for k in tensors)
            for j, spec in enumerate(specs):
                i = first + j
                self.clips.append({k: tensors[f"{i}.{k}"] for k in
                                   ("images", "depth", "points", "cam_from_first", "intrinsic")})
                self.specs.append(ClipSpec(**spec))
        if len(self.clips) != size:
            raise PoolError(f"{pool_dir}: {len(self.clips)} clips, the manifest says {size}")

    def __len__(self) -> int:
        return len(self.clips)

    def index_for(self, step: int, item: int) -> int:
        rng = np.random.default_rng([_POOL_STREAM, self.cfg.seed, step, item])
        return int(rng.integers(0, len(self.clips)))

    def clip(self, index: int, device: str | torch.device) -> TrainingClip:
        c = self.clips[index]
        depth = c["depth"].to(device)
        return TrainingClip(
            images=c["images"].to(device).float() / 255.0, depth=depth, points=c["points"].to(device),
            valid=torch.isfinite(depth) & (depth > 0), cam_from_first=c["cam_from_first"].to(device),
            intrinsic=c["intrinsic"].to(device), spec=self.specs[index])

    def draw(self, step: int, item: int, device: str | torch.device) -> TrainingClip:
        return self.clip(self.index_for(step, item), device)


class ClipSource:
    """Where a run's training clips come from: the pre-rendered pool (cfg.pool_size > 0) or the renderer."""

    def __init__(self, cfg: TrainConfig, pool_dir: Path, device: torch.device, progress: bool = True) -> None:
        self.cfg, self.device, self.pool = cfg, device, None
        if cfg.pool_size:
            bar = tqdm(total=cfg.pool_size, desc="clip pool", unit="clip", disable=None if progress else True)
            try:
                build_pool(pool_dir, cfg, cfg.pool_size, progress=bar.update)
            finally:
                bar.close()
            self.pool = ClipPool(pool_dir, cfg, cfg.pool_size)

    def train(self, step: int, item: int) -> TrainingClip:
        if self.pool is not None:
            return self.pool.draw(step, item, self.device)
        return render_training_clip(train_clip_spec(self.cfg, step, item), self.cfg, self.device)

    def calibration(self, index: int) -> TrainingClip:
        if self.pool is not None:
            return self.pool.clip(index % len(self.pool), self.device)
        return render_training_clip(calibration_clip_spec(self.cfg, index), self.cfg, self.device)

    def mean_depth(self, baseline_clips: int) -> tuple[torch.Tensor, int]:
        """The training data's mean depth map and the number of clips it averages (the whole pool if any)."""
        if self.pool is None:
            n = max(1, baseline_clips)
            return mean_depth_map(self.cfg, n, self.device), n
        total = torch.zeros(self.cfg.height, self.cfg.width, dtype=torch.float64)
        count = torch.zeros_like(total)
        for clip in self.pool.clips:
            depth = clip["depth"].double()
            valid = torch.isfinite(depth) & (depth > 0)
            total += torch.where(valid, depth, 0.0).sum(0)
            count += valid.sum(0)
        return (total / count.clamp(min=1)).float().to(self.device), len(self.pool)
