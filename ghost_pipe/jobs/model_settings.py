"""The job settings a model runs with when no job file chose them: `ghost-pipe demo`'s and `ghost-pipe run INPUT`'s.

Without a checkpoint that is the built-in `demo` model (ghost_pipe/weights/) at its training resolution, one
torch thread, GHOST at about twelve frames' tokens a layer; with one, the official model at 518 px.
"""

from __future__ import annotations

from typing import Any

CPU_WIDTH = 126                 # 126 x 98, the demo model's training size: 18 x 14 patches of 7 px, 257 tokens
CHECKPOINT_WIDTH = 518          # the official preprocessing's width
BUDGET_FRAMES_PER_LAYER = 12    # GHOST keeps ~12 frames' tokens per layer: eviction from frame 12 on


def model_sections(checkpoint: str = "", width: int | None = None) -> dict[str, dict[str, Any]]:
    """[decode] width, [model], [stream], [fuse] and [mesh] for `checkpoint` (the official model) or, with
    none, the built-in demo model: TOML-ready tables that a job's own settings are merged over."""
    from ghost_pipe.model import get_config
    from ghost_pipe.model.builtin import describe_weights

    preset = "vggt-1b" if checkpoint else "demo"
    _, trained = describe_weights(preset, checkpoint)   # a checkpoint, or the preset's shipped weights
    width = width or (CHECKPOINT_WIDTH if checkpoint else CPU_WIDTH)
    cfg = get_config(preset)
    height = round(width * 3 / 4 / 14) * 14          # 4:3 input, as the synthetic scene and most videos
    budget = BUDGET_FRAMES_PER_LAYER * cfg.tokens_per_frame(height, width) * cfg.depth
    return {
        "decode": {"width": width},
        # One torch thread for the small built-in model: its ops are too small for a second thread to pay for
        # OpenMP's wake-ups (the CLI's OMP_WAIT_POLICY=PASSIVE), and the free core takes the stream's writes.
        # Measured on 2 cores: 7.45 model frames/s against 5.26 with two threads, the same metrics
        # (tests/benchmarks/README.md). The full-size model's large matmuls do use every core.
        "model": {"preset": preset, "checkpoint": checkpoint, "seed": 0, **({} if checkpoint else {"threads": 1})},
        "stream": {"policy": "ghost", "budget": budget, "allocation": "uniform", "chunk_size": 64},
        # Coarser voxels than the default keep the cloud (and its evaluation) quick on a CPU.
        "fuse": {"voxel_fraction": 1 / 96},
        # Random weights give inconsistent depth that TSDF fusion cannot surface; Poisson meshes any cloud.
        # TSDF voxels of 1/128 of the median depth: a mesh of about 10 MB at the demo's 126 x 98.
        "mesh": {"method": "tsdf" if trained else "poisson", "poisson_depth": 8, "voxel_fraction": 1 / 128},
    }
