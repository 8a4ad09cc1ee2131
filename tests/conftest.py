from __future__ import annotations

from pathlib import Path

import pytest
import torch

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="session")
def tiny_model():
    from ghost_pipe.model import load_streamvggt
    torch.manual_seed(0)
    return load_streamvggt(None, preset="tiny", seed=1)


def random_frames(n: int, height: int = 56, width: int = 70, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, height, width, generator=g)
