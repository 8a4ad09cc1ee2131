"""Training checkpoints: model, optimizer, scheduler, step, RNG states and the run's record, as one snapshot.

The on-disk format is the project's snapshot (`ghost_pipe.io.snapshot`): tensors in safetensors, everything
else in JSON, a checksummed manifest, built under a temporary name, fsynced and renamed; never a pickle. A torn
or corrupt newest checkpoint is skipped and the one before it is used. Checkpoint index = optimizer steps done.

    OUT/checkpoints/snap-00120/{tensors.safetensors, values.json, MANIFEST.json}
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ghost_pipe.io.snapshot import latest_valid_snapshot, list_snapshots, prune_snapshots, write_snapshot
from ghost_pipe.model import StreamVGGT
from ghost_pipe.model.checkpoint import check_and_load

CHECKPOINT_DIR = "checkpoints"
KIND = "ghost-pipe-training-checkpoint/1"
KEEP = 2    # the newest two: if the newest turns out torn, the previous one is still there


def _json_plain(obj: Any) -> Any:
    """Tuples -> lists and so on, so the value is exactly what JSON gives back on reading."""
    return json.loads(json.dumps(obj))


def training_state(model: StreamVGGT, optimizer: torch.optim.Optimizer,
                   scheduler: torch.optim.lr_scheduler.LRScheduler, run: dict[str, Any]) -> dict[str, Any]:
    """A flat dict of tensors and JSON values holding everything a resumed run needs."""
    state: dict[str, Any] = {f"model.{k}": v for k, v in model.state_dict().items()}
    opt = optimizer.state_dict()
    for index, per_param in opt["state"].items():
        for name, value in per_param.items():
            state[f"optimizer.state.{index}.{name}"] = value if isinstance(value, torch.Tensor) else _json_plain(value)
    state["optimizer.param_groups"] = _json_plain(opt["param_groups"])
    state["scheduler"] = _json_plain(scheduler.state_dict())
    state["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, rng in enumerate(torch.cuda.get_rng_state_all()):
            state[f"rng.cuda.{i}"] = rng
    for key, value in run.items():
        state[f"run.{key}"] = _json_plain(value)
    return state


def save_checkpoint(out_dir: str | Path, step: int, model: StreamVGGT, optimizer: torch.optim.Optimizer,
                    scheduler: torch.optim.lr_scheduler.LRScheduler, run: dict[str, Any]) -> Path:
    root = Path(out_dir) / CHECKPOINT_DIR
    path = write_snapshot(root, step, training_state(model, optimizer, scheduler, run),
                          meta={"kind": KIND, "step": step})
    prune_snapshots(root, keep=KEEP)
    return path


def has_checkpoints(out_dir: str | Path) -> bool:
    return bool(list_snapshots(Path(out_dir) / CHECKPOINT_DIR))


def load_latest_checkpoint(out_dir: str | Path,
                           warn: Callable[[Path, str], None] | None = None) -> tuple[int, dict[str, Any]] | None:
    """(step, flat state) of the newest checkpoint that verifies, or None."""
    found = latest_valid_snapshot(
        Path(out_dir) / CHECKPOINT_DIR,
        accept=lambda meta: None if meta.get("kind") == KIND else f"not a training checkpoint ({meta.get('kind')})",
        warn=warn,
    )
    if found is None:
        return None
    step, state, _ = found
    return step, state


def run_record(state: dict[str, Any]) -> dict[str, Any]:
    """The `run` values saved with `save_checkpoint` (config, losses, elapsed time, ...)."""
    return {k[len("run."):]: v for k, v in state.items() if k.startswith("run.")}


def restore_training_state(state: dict[str, Any], model: StreamVGGT, optimizer: torch.optim.Optimizer,
                           scheduler: torch.optim.lr_scheduler.LRScheduler) -> None:
    """Load a checkpoint's state into freshly built objects of the same recipe; strict on model keys."""
    check_and_load(model, {k[len("model."):]: v for k, v in state.items() if k.startswith("model.")},
                   source="training checkpoint")
    per_param: dict[int, dict[str, Any]] = {}
    prefix = "optimizer.state."
    for key, value in state.items():
        if key.startswith(prefix):
            index, name = key[len(prefix):].split(".", 1)
            per_param.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": per_param, "param_groups": state["optimizer.param_groups"]})
    for group in optimizer.param_groups:
        group["betas"] = tuple(group["betas"])      # JSON stored the tuple as a list
    scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["rng.torch"])
    cuda_states = sorted((int(k.rsplit(".", 1)[1]), v) for k, v in state.items() if k.startswith("rng.cuda."))
    if cuda_states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([v for _, v in cuda_states][: torch.cuda.device_count()])
