from __future__ import annotations

from pathlib import Path

import pytest
import torch

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module of tiny models: a second thread gains little, and on a shared two-core
    machine OpenMP threads spinning at barriers can make a step 20x slower whenever another process is busy."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_model():
    from ghost_pipe.model import load_streamvggt
    torch.manual_seed(0)
    return load_streamvggt(None, preset="tiny", seed=1)


def random_frames(n: int, height: int = 56, width: int = 70, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, height, width, generator=g)
