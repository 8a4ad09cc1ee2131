"""Building the model and loading official checkpoints unchanged (DESIGN.md: flat state dict, strict keys)."""

from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import Iterable

import torch

from ghost_pipe.model.config import ModelConfig, get_config
from ghost_pipe.model.heap_reuse import keep_freed_memory
from ghost_pipe.model.streamvggt import StreamVGGT


# What a missing checkpoint's error says to do (here, in the job check and in bench's).
MISSING_CHECKPOINT_HINT = ("`ghost-pipe fetch-checkpoint` downloads the official StreamVGGT one (`--from FILE` checks "
                           "one downloaded by hand), or name one on the Hub as hf://OWNER/REPO/FILE")

DROPPED_PREFIXES = ("track_head.",)   # accepted in a checkpoint, not built: streaming never uses it (MODEL.md s.7)


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: unreadable, or its keys/shapes do not match the model."""


def build_model(preset: str | ModelConfig = "vggt-1b", device: str | torch.device = "cpu") -> StreamVGGT:
    """The architecture with uninitialised weights, built without running any default initialiser (the
    full-size model has 1.19 B parameters; kaiming init of them would take minutes on a CPU)."""
    cfg = get_config(preset)
    with torch.device("meta"):
        model = StreamVGGT(cfg)
    model = model.to_empty(device=device)
    model.aggregator.reset_buffers()
    return model.eval()


def _init_value(name: str, z: torch.Tensor) -> torch.Tensor:
    """Rule "parity init v1" (fixtures/README.md): a deterministic scale for each kind of tensor."""
    leaf = name.rsplit(".", 1)[-1]
    if leaf == "gamma":
        return 0.2 + 0.02 * z
    if leaf == "bias":
        return 0.02 * z
    if leaf == "weight" and z.ndim == 1:
        return 1.0 + 0.1 * z
    if leaf == "pos_embed":
        return 0.1 * z
    if leaf.endswith("token") or leaf.endswith("tokens"):
        return z
    return z / math.sqrt(math.prod(z.shape[1:]))


def parity_init(model: StreamVGGT, seed: int = 0, schema: Iterable[tuple[str, tuple[int, ...]]] | None = None) -> None:
    """Fill every weight by rule "parity init v1" with one generator, drawing in `schema` order.

    `schema` is the official state-dict order (name, shape), track head included: every row draws, so the
    numbers match the official fixture. Without it the model's own state-dict order is used.
    """
    params = model.state_dict()
    rows = list(schema) if schema is not None else [(n, tuple(t.shape)) for n, t in params.items()]
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, shape in rows:
            value = _init_value(name, torch.randn(shape, generator=g, dtype=torch.float32))
            if name in params:
                params[name].copy_(value)
            elif not name.startswith(DROPPED_PREFIXES):
                raise CheckpointError(f"schema entry {name} has no parameter in the model")


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A flat state dict from .pth/.pt (flat, or nested under "model"/"state_dict") or .safetensors."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found; {MISSING_CHECKPOINT_HINT}")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file
            sd = load_file(str(path))
        else:
            try:
                sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError:
                sd = torch.load(path, map_location="cpu", weights_only=True)   # legacy (non-zip) format
    except CheckpointError:
        raise
    except pickle.UnpicklingError as exc:
        message = str(exc)
        if "Unsupported global" not in message:      # not a refused object: a damaged or foreign file
            raise CheckpointError(f"{path}: not a readable checkpoint (its pickle data is malformed)") from None
        # torch's own message advises weights_only=False, which would run code from the file: never that.
        raise CheckpointError(f"{path}: holds Python objects besides tensors, which ghost-pipe does not load "
                              "(loading them could run code from the file); save the model's state dict alone "
                              "(torch.save(model.state_dict(), ...)) or as .safetensors, then point to that") from None
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file for the user
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    for key in ("model", "state_dict"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
            break
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise CheckpointError(f"{path}: expected a state dict of tensors, found {type(sd).__name__}")
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}   # saved from DistributedDataParallel
    return sd


def check_schema(path: str | Path, preset: str | ModelConfig) -> None:
    """Read `path` (memory-mapped where possible) and check its keys and shapes against `preset`, without
    building the model's weights (meta device): CheckpointError with what is wrong."""
    with torch.device("meta"):
        model = StreamVGGT(get_config(preset))
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    _check_keys(expected, read_shapes(path), source=str(path))


def read_shapes(path: str | Path) -> dict[str, tuple[int, ...]]:
    """Key -> shape of a checkpoint without reading its tensors' data: a .safetensors file's header, or a
    .pth's pickle with its storages memory-mapped (pages never touched). What `plan` needs to check a 4.8 GB
    checkpoint in a second."""
    path = Path(path)
    if path.suffix == ".safetensors" and path.is_file():
        try:
            from safetensors import safe_open
            with safe_open(str(path), framework="pt") as f:
                return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file for the user
            raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    return {k: tuple(v.shape) for k, v in read_state_dict(path).items()}


def _check_keys(expected: dict[str, tuple], sd: dict, source: str) -> dict:
    """`sd`: key -> tensor, or key -> shape (read_shapes)."""
    sd = {k: v for k, v in sd.items() if not k.startswith(DROPPED_PREFIXES)}
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    if missing or unexpected:
        def first(keys: list[str]) -> str:
            return ", ".join(keys[:5]) + (" ..." if len(keys) > 5 else "")
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s) ({first(missing)})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s) ({first(unexpected)})")
        raise CheckpointError(f"{source}: does not match model preset: " + "; ".join(parts)
                              + ". Is it a StreamVGGT/VGGT checkpoint of the same preset?")
    def shape_of(value) -> tuple:
        return tuple(value.shape) if hasattr(value, "shape") else tuple(value)
    wrong = [f"{k} {shape_of(sd[k])} != {shape}" for k, shape in expected.items() if shape_of(sd[k]) != shape]
    if wrong:
        raise CheckpointError(f"{source}: {len(wrong)} tensor(s) have the wrong shape ({'; '.join(wrong[:3])})")
    return sd


def check_and_load(model: StreamVGGT, sd: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Strict key and shape check (track-head keys dropped), then copy into the model."""
    expected = model.state_dict()
    sd = _check_keys({k: tuple(t.shape) for k, t in expected.items()}, sd, source)
    with torch.no_grad():
        for k, t in expected.items():
            t.copy_(sd[k])


def load_streamvggt(
    path: str | Path | None,
    preset: str | ModelConfig = "vggt-1b",
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    seed: int = 0,
) -> StreamVGGT:
    """The model with weights from `path` (official `checkpoints.pth`, VGGT-1B `model.pt`, or safetensors), or,
    with `path=None`, a fixed random initialisation (rule "parity init v1" with `seed`).

    dtype: None or torch.float32, fp32 weights and compute (on CUDA the step runs under bf16 autocast
    regardless, fp16 where the GPU has no bf16, as the official inference); torch.bfloat16, the same autocast
    on the CPU too (the aggregator in bf16, its weights held in bf16; the heads in fp32 with fp32 weights:
    fast where the CPU has AMX or AVX512-BF16); any other dtype casts every weight (heads included).

    On the CPU this also keeps the process's freed memory for reuse (`heap_reuse.keep_freed_memory`: the
    step's large activations would otherwise be mapped afresh at every step, 5-11 % of vggt-1b's step at
    518x392)."""
    if torch.device(device).type == "cpu":
        keep_freed_memory()
    model = build_model(preset, device="cpu")
    if path is None:
        parity_init(model, seed)
    else:
        check_and_load(model, read_state_dict(path), source=str(path))
    if dtype == torch.bfloat16:
        model.cpu_autocast = torch.bfloat16
        if torch.device(device).type == "cpu":
            # The trunk's weights held in bf16: autocast would round each fp32 weight to bf16 on every
            # step (no grad, so its cast cache is off), the same values at several times the memory traffic.
            model.aggregator.to(torch.bfloat16)
    elif dtype not in (None, torch.float32):
        model = model.to(dtype)
    return model.to(device).eval()


def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bf16 natively (AMX or AVX512-BF16; Linux's /proc/cpuinfo flags)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f" {flag}" in flags for flag in ("amx_bf16", "avx512_bf16"))
