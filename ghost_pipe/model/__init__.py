"""StreamVGGT re-implementation: exact numerics of the official code, one frame per `step`."""

from ghost_pipe.model.checkpoint import CheckpointError, build_model, load_streamvggt, parity_init
from ghost_pipe.model.config import PRESETS, ModelConfig, get_config
from ghost_pipe.model.state import StreamState
from ghost_pipe.model.streamvggt import StepOutput, StreamVGGT

__all__ = ["CheckpointError", "ModelConfig", "PRESETS", "StepOutput", "StreamState", "StreamVGGT",
           "build_model", "get_config", "load_streamvggt", "parity_init"]
