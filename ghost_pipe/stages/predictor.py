"""The predictor: what streams a job's frames. The job's network (StreamVGGT of a preset, its checkpoint or
the built-in weights) or the oracle (the input's ground truth, stages/oracle.py), behind one interface, chosen
in one place (`load_predictor`). The stream stage steps it over the video; refine runs it fresh on windows;
`ghost-pipe plan` measures it.

    ModelParams               [model]: preset, predictor, checkpoint, device, seed, threads, dtype
    Predictor                 what both answer: device, has_kv_cache, new_state(), step(image, state)
    load_model(m)             the network (a checkpoint problem is a one-line StageError)
    load_predictor(run, m, oracle_input, drift=True)   the network or the oracle, as [model] predictor says
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import torch

from ghost_pipe.model.device import resolve_device
from ghost_pipe.stages.context import StageError
from ghost_pipe.stages.params import check_choices, param


class Predictor(Protocol):
    """The interface the stages step: StreamVGGT and the OraclePredictor both satisfy it."""

    device: torch.device
    has_kv_cache: bool              # False: the oracle, whose state is a frame counter (no policy to bind)

    def new_state(self, policy=None, image_size: tuple[int, int] | None = None): ...

    def step(self, image: torch.Tensor, state): ...


@dataclass(frozen=True)
class ModelParams:
    preset: str = param("vggt-1b", "the model's architecture preset (model/config.py PRESETS, e.g. vggt-1b, demo)")
    predictor: Literal["model", "oracle"] = param(
        "model", "model: the preset's network; oracle: the input's ground truth (stages/oracle.py)")
    checkpoint: str = param(
        "", "official checkpoints.pth / model.pt / .safetensors, or hf://OWNER/REPO/FILE; \"\" = the preset's "
            "shipped weights, or fixed random weights")
    device: str = param("auto", "torch device; auto = cuda, then mps, then cpu")
    seed: int = param(0, "random-weight seed (only without a checkpoint)")
    # Not part of the stage key: bit-identical resume on a CPU also needs the same thread count (0: the count
    # chosen is remembered per machine and shape, stages/cpu_threads.py, so a resume here gets the same one).
    threads: int = param(0, "CPU threads for torch; 0 = the faster of 1 and torch's default here, measured once")
    dtype: Literal["fp32", "bf16", "auto"] = param(
        "fp32", "CPU compute: fp32, bf16 (autocast, heads fp32), auto (bf16 where the CPU has AMX / AVX512-BF16); "
                "CUDA runs the official autocast")

    def validate(self) -> None:
        from ghost_pipe.model import get_config
        try:
            get_config(self.preset)
        except ValueError as exc:
            raise ValueError(f"[model] {exc}") from None
        check_choices(self, "model")
        if self.threads < 0:
            raise ValueError(f"[model] threads must be >= 0 (0: chosen by measuring), got {self.threads}")

    def cpu_dtype(self) -> str:
        """fp32 or bf16: what a CPU step computes in ("auto": bf16 where the CPU multiplies it natively)."""
        if self.dtype != "auto":
            return self.dtype
        from ghost_pipe.model.checkpoint import cpu_has_bf16
        return "bf16" if cpu_has_bf16() else "fp32"


def load_model(m: ModelParams):
    """The model of a job; CheckpointError (wrong keys, unreadable file) becomes a one-line StageError."""
    from ghost_pipe.model import CheckpointError, load_streamvggt
    from ghost_pipe.model.builtin import builtin_weights
    from ghost_pipe.io.hub import HubError, resolve_checkpoint
    try:
        path = resolve_checkpoint(m.checkpoint) if m.checkpoint else builtin_weights(m.preset)
        dtype = torch.bfloat16 if m.cpu_dtype() == "bf16" else None
        return load_streamvggt(path, preset=m.preset, device=resolve_device(m.device), seed=m.seed, dtype=dtype)
    except (CheckpointError, HubError) as exc:
        raise StageError(str(exc)) from None


def load_predictor(run_dir: str | Path, m: ModelParams, oracle_input: tuple | None, drift: bool = True) -> Predictor:
    """The job's predictor: the network, or with `[model] predictor = "oracle"` the input's ground truth
    (`oracle_input`: input path, kind, DecodeParams, OracleParams; `drift=False`: without the [oracle] drift, as
    a fresh run of a model on a window would answer)."""
    if m.predictor == "oracle":
        from ghost_pipe.stages.oracle import OraclePredictor
        if oracle_input is None:
            raise StageError("[model] predictor = \"oracle\" needs the job's input (its ground truth)")
        path, kind, decode, oracle = oracle_input
        return OraclePredictor(run_dir, path, kind, decode, oracle if drift else None)
    return load_model(m)
