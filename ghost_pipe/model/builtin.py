"""Weights that ship inside the package: the `demo` preset trained on synthetic rooms (issue 12).

    ghost_pipe/weights/demo.safetensors     the weights (load_streamvggt's safetensors layout)
    ghost_pipe/weights/MODEL_CARD.md        what it is, how it was trained, held-out figures against baselines
    ghost_pipe/weights/model_card.json      the same as data (tests pin the demo's metrics to it)

A preset without shipped weights (vggt-1b, small, tiny) has none here: vggt-1b needs the official checkpoint.
"""

from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
_SHIPPED = {"demo": "demo.safetensors"}


def builtin_weights(preset: str) -> Path | None:
    """The shipped weights file of `preset`, or None when the preset ships none (or the file is missing)."""
    name = _SHIPPED.get(preset)
    if name is None:
        return None
    path = WEIGHTS_DIR / name
    return path if path.is_file() else None


def builtin_weights_run(preset: str, checkpoint: str | None) -> Path | None:
    """The shipped weights a job's `[model]` runs: the preset's built-in file when it names no checkpoint
    (a checkpoint, or a preset that ships none: None). One answer for the settings, the stream's warnings
    and the demo's summary."""
    return None if checkpoint else builtin_weights(preset)


def builtin_card(preset: str) -> Path | None:
    """The shipped model card (JSON) beside the weights of `preset`."""
    return WEIGHTS_DIR / "model_card.json" if builtin_weights(preset) is not None else None


def describe_weights(preset: str, checkpoint: str | None) -> tuple[str, bool]:
    """What a job's `[model]` runs, in words, and whether those weights are trained: the checkpoint path, the
    preset's shipped weights, or the fixed random initialisation (whose numbers only exercise the machinery)."""
    if checkpoint:
        return str(checkpoint), True
    shipped = builtin_weights(preset)
    if shipped is not None:
        return f"built-in {preset} weights ({shipped.name}, trained on synthetic rooms; see MODEL_CARD.md)", True
    return "fixed random weights (no checkpoint): the numbers only exercise the machinery", False
