"""The re-implementation against outputs of the official StreamVGGT code (tests/data/fixtures/README.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ghost_pipe.model import build_model, parity_init


def read_schema(path) -> list[tuple[str, tuple[int, ...]]]:
    lines = path.read_text().splitlines()[1:]
    return [(name, tuple(int(d) for d in shape.split("x"))) for name, shape, _ in (ln.split("\t") for ln in lines)]


@pytest.fixture(scope="module")
def fixture(data_dir):
    return np.load(data_dir / "fixtures" / "streamvggt_parity_seed0.npz")


def test_generator_reproduces_init_probe(fixture):
    g = torch.Generator().manual_seed(int(fixture["seed"]))
    z = torch.randn((1, 2, 1, 1024), generator=g, dtype=torch.float32)
    np.testing.assert_array_equal(z.flatten()[:16].numpy(), fixture["init_probe"])


def test_full_size_streaming_matches_official(fixture, data_dir):
    """Full-size model (1.19 B parameters, ~5 GB fp32), 4 frames streamed one at a time."""
    schema = read_schema(data_dir / "fixtures" / "streamvggt_state_dict.tsv")
    assert len(schema) == 1797
    model = build_model("vggt-1b")
    parity_init(model, int(fixture["seed"]), schema)
    state = model.new_state()
    expected = {
        "depth": fixture["depth"][..., 0], "depth_conf": fixture["depth_conf"],
        "points": fixture["pts3d_in_other_view"], "points_conf": fixture["conf"], "pose_enc": fixture["camera_pose"],
    }
    for i, image in enumerate(fixture["images"]):
        out = model.step(torch.from_numpy(image), state)
        for name, ref in expected.items():
            got = getattr(out, name).numpy()
            tol = 1e-4 * np.abs(ref[i]).max()
            assert np.abs(got - ref[i]).max() <= tol, f"frame {i} {name}: max diff {np.abs(got - ref[i]).max():.3g} > {tol:.3g}"
    # 24 global layers hold all four frames' tokens (P = 5 + 7*9 = 68); camera trunk 4 entries per frame.
    assert [c.length for c in state.cache.layers] == [4 * 68] * 24
    assert [c.length for c in state.camera_cache.layers] == [16] * 4
    del model
