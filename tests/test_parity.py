"""The re-implementation against outputs of the official StreamVGGT code (tests/data/fixtures/README.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ghost_pipe.model import build_model, parity_init

pytestmark = pytest.mark.usefixtures("all_torch_threads")     # the full-size model: every core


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


@pytest.fixture(scope="module")
def parity_model(fixture, data_dir):
    """The full-size model (1.19 B parameters, ~5 GB fp32) with the official fixture's weights."""
    schema = read_schema(data_dir / "fixtures" / "streamvggt_state_dict.tsv")
    assert len(schema) == 1797
    model = build_model("vggt-1b")
    parity_init(model, int(fixture["seed"]), schema)
    yield model
    del model


def test_full_size_streaming_matches_official(fixture, parity_model):
    """4 frames streamed one at a time."""
    model = parity_model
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


@pytest.mark.slow
def test_reference_policies_at_full_size(fixture, parity_model, data_dir):
    """`ghost-reference` and `keysim-reference` on the official-size model, budget 3 frames a layer (dynamic
    allocation; eviction from frame 3): frames 0-2 are the official code's outputs (nothing evicted yet),
    frame 3 on differ from the official full cache, and every output is within 1e-4 (relative to its
    range) of reference_policies_98x126.npz (how it was made: make_reference_policies_fixture.py there)."""
    from tests.data.fixtures.make_reference_policies_fixture import OUTPUTS, POLICIES, STORED, reference_frames, stream
    stored = np.load(data_dir / "fixtures" / "reference_policies_98x126.npz")
    frames = reference_frames(fixture)
    official = {"depth": fixture["depth"][..., 0], "points": fixture["pts3d_in_other_view"]}
    for policy in POLICIES:
        outs = stream(parity_model, frames, policy)
        for t in range(3):
            ref = official["depth"][t]
            assert np.abs(outs[t].depth.numpy() - ref).max() <= 1e-4 * np.abs(ref).max(), (policy, t)
        changed = np.abs(outs[3].depth.numpy() - official["depth"][3]).max() / np.abs(official["depth"][3]).max()
        assert changed > 1e-3, f"{policy}: eviction did not change frame 3 ({changed:.2g})"
        for row, t in enumerate(STORED):
            for name in OUTPUTS:
                ref = stored[f"{policy}/{name}"][row]
                got = getattr(outs[t], name).numpy()
                assert np.abs(got - ref).max() <= 1e-4 * np.abs(ref).max(), (policy, t, name)
