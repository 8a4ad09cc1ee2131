"""The training loop: AdamW, warmup + cosine, gradient clipping, checkpoints, resume, held-out evaluation.

    OUT/model.safetensors           the model's weights only (load_streamvggt(path, preset=...))
    OUT/model_card.{md,json}        what it is, how it was trained, held-out metrics against baselines
    OUT/checkpoints/snap-NNNNN/     resumable training state (see checkpointing.py)
    OUT/events.jsonl                start, calibrated, step, held_out, checkpoint(_skipped), evaluate, done
    OUT/pool/                       the pre-rendered clip pool (--pool-size; --pool-dir puts it elsewhere)

Determinism: the initialisation comes from the seed, clip k of the run is a function of (seed, step, item)
(data.py), and a checkpoint holds every other piece of state, so a run resumed from step k computes what the
uninterrupted run computes: bit for bit on a CPU; on a GPU as far as its kernels are deterministic.
"""

from __future__ import annotations

import copy
import math
import platform
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from ghost_pipe.datasets.synthetic import GENERATOR_VERSION
from ghost_pipe.io.atomic import commit_file, save_safetensors, sha256_file, tmp_name
from ghost_pipe.io.events import EventLog
from ghost_pipe.model import CheckpointError, StreamVGGT, build_model, get_config
from ghost_pipe.model.checkpoint import check_and_load, read_state_dict
from ghost_pipe.training.checkpointing import (
    has_checkpoints,
    load_latest_checkpoint,
    restore_training_state,
    run_record,
    save_checkpoint,
)
from ghost_pipe.training.config import TrainConfig, TrainConfigError
from ghost_pipe.training.data import (
    HELD_OUT_SEED_BASE,
    TRAIN_SEED_HIGH,
    TRAIN_SEED_LOW,
    TrainingClip,
    calibration_clip_spec,
    render_training_clip,
)
from ghost_pipe.training.device import autocast, autocast_dtype, training_device
from ghost_pipe.training.evaluation import evaluate_held_out
from ghost_pipe.training.init import init_for_training
from ghost_pipe.training.losses import FOV_WEIGHT, LossWeights, clip_loss, scene_scale
from ghost_pipe.training.model_card import held_out_summary, write_model_card
from ghost_pipe.training.pool import ClipSource
from ghost_pipe.training.schedule import make_scheduler

WEIGHTS_FILE = "model.safetensors"
CALIBRATION_STEPS = 4       # the first is discarded (one-off kernel and allocator set-up); median of the rest
BUDGET_FILL = 0.95          # fraction of the remaining time budget the fitted schedule plans to use


class TrainingError(RuntimeError):
    """A run that cannot start or continue: nothing to resume, an occupied output folder, a diverged loss."""


@dataclass
class TrainResult:
    out_dir: Path
    weights: Path
    card_md: Path
    card_json: Path
    config: TrainConfig
    steps_done: int
    complete: bool
    stop_reason: str
    wall_time_s: float
    losses: list[float] = field(default_factory=list)
    held_out: dict[str, Any] = field(default_factory=dict)


def build_training_model(cfg: TrainConfig) -> StreamVGGT:
    """The preset's architecture with the training initialisation (made on the CPU, so it is device-independent)."""
    model = build_model(cfg.preset, device="cpu")
    init_for_training(model, cfg.seed, cfg.layer_scale)
    if cfg.init_weights:
        try:
            check_and_load(model, read_state_dict(cfg.init_weights), source=cfg.init_weights)
        except CheckpointError as exc:
            raise TrainConfigError(f"init_weights: {exc}") from None
    return model


def loss_weights(cfg: TrainConfig, step: int | None = None) -> LossWeights:
    """The loss weights at optimizer step `step` (None: after the ramp): camera and point terms ramp in
    linearly over `cfg.ramp_steps`, so depth leads (issue 12)."""
    ramp = 1.0 if not cfg.ramp_steps or step is None else min(1.0, step / cfg.ramp_steps)
    return LossWeights(alpha=cfg.alpha, camera=cfg.camera_weight * ramp, depth=cfg.depth_weight,
                       points=cfg.points_weight * ramp, gradient=cfg.gradient_weight)


def make_optimizer(model: StreamVGGT, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices and kernels only; norms, biases, LayerScales, tokens and position
    embeddings are not decayed (decaying them pulls the model towards zero features, not simpler ones)."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        leaf = name.rsplit(".", 1)[-1]
        plain = param.ndim < 2 or leaf.endswith(("token", "tokens")) or leaf == "pos_embed"
        (no_decay if plain else decay).append(param)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas)


def train_step(model: StreamVGGT, optimizer: torch.optim.Optimizer, clips: list[TrainingClip],
               weights: LossWeights, grad_clip: float, device: torch.device,
               context_frames: int = 0, chunk_frames: int = 0) -> dict[str, float]:
    """One optimizer step over `clips` (gradients accumulated clip by clip); the mean loss parts and grad norm.
    context_frames: global attention's window (TrainConfig.context_frames); chunk_frames: truncated
    gradients (TrainConfig.chunk_frames), each chunk's loss weighted by its share of the clip's frames."""
    optimizer.zero_grad(set_to_none=True)
    total: dict[str, float] = {}
    for clip in clips:
        S = clip.images.shape[0]
        step = chunk_frames or S
        carry = model.new_chunk_carry() if chunk_frames else None
        scale = scene_scale(clip.points, clip.valid)
        for start in range(0, S, step):
            part = clip.frames(start, min(S, start + step))
            share = part.images.shape[0] / S / len(clips)
            with autocast(device):
                pred = model.forward_clip(part.images, context_frames, carry)
            loss, parts = clip_loss(pred, part, weights, scale)
            (loss * share).backward()
            if carry is not None:
                carry.detach()
            for key, value in parts.items():
                total[key] = total.get(key, 0.0) + value * share
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return {**total, "grad_norm": float(grad_norm)}


def measure_step_seconds(model: StreamVGGT, cfg: TrainConfig, device: torch.device,
                         source: ClipSource | None = None) -> float:
    """Seconds per optimizer step (clip rendering included), timed on a throw-away copy of the model so the run
    itself starts untouched; the RNG state is restored afterwards."""
    probe = copy.deepcopy(model)
    optimizer = make_optimizer(probe, cfg)
    weights = loss_weights(cfg)
    times = []
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        for k in range(CALIBRATION_STEPS):
            start = time.perf_counter()
            clips = [source.calibration(k * cfg.batch + i) if source is not None else
                     render_training_clip(calibration_clip_spec(cfg, k * cfg.batch + i), cfg, device)
                     for i in range(cfg.batch)]
            train_step(probe, optimizer, clips, weights, cfg.grad_clip, device, cfg.context_frames,
                       cfg.chunk_frames)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def train(
    out_dir: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    explicit: dict[str, Any] | None = None,
    minutes: float | None = None,
    checkpoint_minutes: float | None = 5.0,
    device: str | None = None,
    eval_clips: int = 8,
    baseline_clips: int = 8,
    max_session_steps: int | None = None,
    progress: bool = True,
    pool_dir: str | Path | None = None,
    eval_every: int = 0,
) -> TrainResult:
    """Train (or, with `resume`, continue training) a demo model into `out_dir`.

    config: the recipe of a new run (ignored with `resume`, which continues the checkpoint's recipe; `explicit`
    names options the user gave again, checked against it). minutes: this session's time budget; it stops
    training (after a checkpoint) when spent, and with `config.steps` None the schedule is fitted to it.
    checkpoint_minutes: checkpoint interval (0: after every step; None: only at the end). max_session_steps:
    stop this session after that many steps (an interruption at a known point, for tests). pool_dir: where
    the clip pool lives (default OUT/pool; shared between runs of one seed and size). eval_every: held-out
    metrics every that many steps into events.jsonl ("held_out" events: the learning curve); 0: only at the end.
    """
    session_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dev = training_device(device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = False       # benchmark picks kernels by timing: not reproducible
        torch.backends.cudnn.deterministic = True
    events = EventLog(out_dir, "train-demo-model")

    state: dict[str, Any] | None = None
    run: dict[str, Any] = {}
    step = 0
    if resume:
        found = load_latest_checkpoint(
            out_dir, warn=lambda path, why: events.emit("checkpoint_skipped", path=str(path), reason=why))
        if found is None:
            raise TrainingError(f"{out_dir / 'checkpoints'}: no usable training checkpoint to resume")
        step, state = found
        run = run_record(state)
        cfg = TrainConfig.from_dict(run["config"]).for_resume(explicit or {})
    else:
        if has_checkpoints(out_dir):
            raise TrainingError(f"{out_dir}: already holds training checkpoints; pass --resume to continue "
                                "that run, or choose another --out")
        cfg = config or TrainConfig()

    torch.manual_seed(cfg.seed)
    model = build_training_model(cfg).to(dev).train()
    pool_path = Path(pool_dir) if pool_dir is not None else out_dir / "pool"
    source = ClipSource(cfg, pool_path, dev, progress)
    mean_depth: torch.Tensor | None = None
    if cfg.steps is None:
        if minutes is None:
            raise TrainConfigError("give --steps, or --minutes to fit the schedule to a time budget")
        step_s = measure_step_seconds(model, cfg, dev, source)
        remaining = minutes * 60.0 - (time.perf_counter() - session_start)
        cfg = cfg.resolved(max(1, int(BUDGET_FILL * remaining / step_s)))
        events.emit("calibrated", step_seconds=step_s, steps=cfg.steps)
    elif cfg.warmup_steps is None:
        cfg = cfg.resolved(cfg.steps)
    optimizer = make_optimizer(model, cfg)
    scheduler = make_scheduler(optimizer, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    if state is not None:
        restore_training_state(state, model, optimizer, scheduler)
        state = None     # the checkpoint's tensors are no longer needed
    losses: list[float] = list(run.get("losses", []))
    lrs: list[float] = list(run.get("lrs", []))
    curve: list[dict[str, Any]] = list(run.get("curve", []))        # held-out metrics every eval_every steps
    prior_wall_s = float(run.get("wall_time_s", 0.0))
    sessions = int(run.get("sessions", 0)) + 1

    def record() -> dict[str, Any]:
        return {"config": cfg.to_dict(), "losses": losses, "lrs": lrs, "curve": curve, "sessions": sessions,
                "device": str(dev),
                "wall_time_s": prior_wall_s + time.perf_counter() - session_start}

    def checkpoint() -> None:
        path = save_checkpoint(out_dir, step, model, optimizer, scheduler, record())
        events.emit("checkpoint", step=step, path=str(path))

    events.emit("start", step=step, steps=cfg.steps, device=str(dev), resumed=resume, config=cfg.to_dict())
    saved_step = step if resume else None
    last_checkpoint = time.perf_counter()
    stop_reason = "schedule complete"
    session_steps = 0
    bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", disable=None if progress else True)
    try:
        while step < cfg.steps:
            if max_session_steps is not None and session_steps >= max_session_steps:
                stop_reason = f"session limit of {max_session_steps} steps"
                break
            if minutes is not None and time.perf_counter() - session_start >= minutes * 60.0:
                stop_reason = f"time budget of {minutes:g} min spent"
                break
            clips = [source.train(step, item) for item in range(cfg.batch)]
            lr = scheduler.get_last_lr()[0]
            parts = train_step(model, optimizer, clips, loss_weights(cfg, step), cfg.grad_clip, dev,
                               cfg.context_frames, cfg.chunk_frames)
            if not math.isfinite(parts["loss"]):
                raise TrainingError(f"loss is {parts['loss']} at step {step + 1}: training diverged "
                                    f"(try a lower --lr than {cfg.lr:g})")
            scheduler.step()
            step += 1
            session_steps += 1
            losses.append(parts["loss"])
            lrs.append(lr)
            events.emit("step", step=step, lr=lr, **parts)
            bar.update()
            bar.set_postfix(loss=f"{parts['loss']:.4f}", lr=f"{lr:.2e}")
            if eval_every and step % eval_every == 0:
                if mean_depth is None:
                    mean_depth, _ = source.mean_depth(baseline_clips)
                point = evaluate_held_out(model, cfg, eval_clips, mean_depth, dev)
                curve.append({"step": step, "clips": eval_clips, "model": point["model"]})
                events.emit("held_out", step=step, clips=eval_clips, model=point["model"], baseline=point["baseline"])
            if checkpoint_minutes is not None and time.perf_counter() - last_checkpoint >= checkpoint_minutes * 60.0:
                checkpoint()
                saved_step, last_checkpoint = step, time.perf_counter()
    finally:
        bar.close()
    if saved_step != step:
        checkpoint()
    wall_time_s = record()["wall_time_s"]

    if eval_clips > 0:
        events.emit("evaluate", clips=eval_clips, baseline_clips=baseline_clips)
        mean_depth, baseline_clips = source.mean_depth(baseline_clips)
        held_out = held_out_summary(evaluate_held_out(model, cfg, eval_clips, mean_depth, dev))
    else:
        held_out = held_out_summary({"clips": 0})
    weights_path = out_dir / WEIGHTS_FILE
    save_weights(model, weights_path, cfg.preset)
    card = model_card(cfg, model, weights_path, dev, step, stop_reason, wall_time_s, sessions, losses,
                      held_out, baseline_clips)
    card["curve"] = curve
    if cfg.pool_size:
        card["training_data"]["pool_dir"] = str(pool_path.resolve())
        card["training_data"]["description"] = (
            f"synthetic indoor rooms from ghost_pipe.datasets.synthetic (analytic ray casting): a pool of "
            f"{cfg.pool_size} clips, each from its own scene, rendered once (training/pool.py) and drawn from "
            f"by (seed, step, item); ground truth in the first frame's camera")
    card_md, card_json = write_model_card(out_dir, card)
    events.emit("done", step=step, complete=step >= cfg.steps, weights=str(weights_path),
                held_out={k: held_out[k] for k in ("model", "baseline")})
    return TrainResult(out_dir=out_dir, weights=weights_path, card_md=card_md, card_json=card_json, config=cfg,
                       steps_done=step, complete=step >= cfg.steps, stop_reason=stop_reason,
                       wall_time_s=wall_time_s, losses=losses, held_out=held_out)


def export_latest_weights(out_dir: str | Path) -> tuple[int, Path]:
    """OUT/model.safetensors from the run's newest valid checkpoint, without training (a run stopped by hand,
    whose weights start another phase): (its step, the weights file)."""
    out_dir = Path(out_dir)
    found = load_latest_checkpoint(out_dir)
    if found is None:
        raise TrainingError(f"{out_dir / 'checkpoints'}: no usable training checkpoint to export")
    step, state = found
    cfg = TrainConfig.from_dict(run_record(state)["config"])
    model = build_model(cfg.preset, device="cpu")
    check_and_load(model, {k[len("model."):]: v for k, v in state.items() if k.startswith("model.")},
                   source=str(out_dir))
    path = out_dir / WEIGHTS_FILE
    save_weights(model, path, cfg.preset)
    return step, path


def save_weights(model: StreamVGGT, path: Path, preset: str) -> None:
    """The model's state dict alone (fp32), the layout `load_streamvggt` reads; atomically."""
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    tmp = tmp_name(path)
    save_safetensors(tensors, tmp, metadata={"format": "ghost-pipe-weights/1", "preset": preset})
    tmp.chmod(0o644)     # a shipped artefact, readable by everyone whatever the trainer's umask
    commit_file(tmp, path)


def _mean_of(values: list[float], first: bool) -> float | None:
    if not values:
        return None
    n = max(1, len(values) // 10)
    part = values[:n] if first else values[-n:]
    return sum(part) / len(part)


def model_card(cfg: TrainConfig, model: StreamVGGT, weights_path: Path, device: torch.device, steps_done: int,
               stop_reason: str, wall_time_s: float, sessions: int, losses: list[float], held_out: dict,
               baseline_clips: int) -> dict[str, Any]:
    dtype = autocast_dtype(device)
    device_name = (torch.cuda.get_device_name(device) if device.type == "cuda"
                   else f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads")
    return {
        "name": f"ghost-pipe demo StreamVGGT ({cfg.preset})",
        "preset": cfg.preset,
        "parameters": sum(p.numel() for p in model.parameters()),
        "architecture": get_config(cfg.preset).to_dict(),
        "weights": {"file": weights_path.name, "bytes": weights_path.stat().st_size,
                    "sha256": sha256_file(weights_path), "dtype": "float32"},
        "load": f"load_streamvggt('{weights_path.name}', preset='{cfg.preset}')",
        "training_data": {
            "description": ("synthetic indoor rooms from ghost_pipe.datasets.synthetic (analytic ray casting), "
                            "rendered on the training device, one fresh scene per clip; ground truth in the "
                            "first frame's camera"),
            "generator_version": GENERATOR_VERSION,
            "train_scene_seeds": [TRAIN_SEED_LOW, TRAIN_SEED_HIGH - 1],
            "held_out_scene_seeds": ([HELD_OUT_SEED_BASE, HELD_OUT_SEED_BASE + held_out["clips"] - 1]
                                     if held_out["clips"] else None),
            "frames": cfg.frames, "height": cfg.height, "width": cfg.width,
            "stride_range": list(cfg.stride_range), "fov_range_deg": list(cfg.fov_range_deg),
            "clips_seen": steps_done * cfg.batch,
            "mean_depth_baseline_clips": baseline_clips,
        },
        "recipe": cfg.to_dict(),
        "training": {
            "steps_done": steps_done, "steps_planned": cfg.steps, "complete": steps_done >= cfg.steps,
            "stop_reason": stop_reason,
            "schedule": (f"AdamW (betas {cfg.betas[0]}, {cfg.betas[1]}; weight decay {cfg.weight_decay} on "
                         f"matrices), peak lr {cfg.lr:g}, linear warmup {cfg.warmup_steps} steps, cosine to "
                         f"{cfg.lr * cfg.min_lr_ratio:g} at step {cfg.steps}; grad-norm clip {cfg.grad_clip}"),
            "losses": (f"confidence-weighted depth and first-frame points (alpha {cfg.alpha}, gradient term "
                       f"x{cfg.gradient_weight}) + camera L1 (translation + sign-invariant quaternion + "
                       f"{FOV_WEIGHT} fov) x{cfg.camera_weight}; GT scale = mean range of frame 0's points"),
            "device": str(device), "device_name": device_name,
            "precision": f"{str(dtype).replace('torch.', '')} autocast" if dtype else "float32",
            "torch": torch.__version__,
            "wall_time_s": round(wall_time_s, 1), "sessions": sessions,
            "first_loss": _mean_of(losses, first=True), "last_loss": _mean_of(losses, first=False),
        },
        "held_out": held_out,
    }


__all__ = ["TrainResult", "TrainingError", "build_training_model", "export_latest_weights", "make_optimizer",
           "measure_step_seconds",
           "save_weights", "train", "train_step"]
