"""Loading checkpoints in every supported layout; strict key checks with a clear message."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from ghost_pipe.model import CheckpointError, load_streamvggt
from tests.conftest import random_frames


@pytest.fixture(scope="module")
def reference():
    model = load_streamvggt(None, preset="tiny", seed=11)
    frames = random_frames(2, seed=2)
    state = model.new_state()
    outs = [model.step(f, state) for f in frames]
    return model, frames, outs


def _stream(model, frames):
    state = model.new_state()
    return [model.step(f, state) for f in frames]


def _fake_track_head() -> dict[str, torch.Tensor]:
    return {"track_head.tracker.fmap_norm.weight": torch.ones(3), "track_head.feature_extractor.norm.bias": torch.zeros(3)}


@pytest.mark.parametrize("layout", ["flat_pth", "nested_model", "safetensors", "ddp_prefix"])
def test_layouts_round_trip(tmp_path, reference, layout):
    model, frames, outs = reference
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    sd.update(_fake_track_head())   # official files carry the track head; it must be accepted and dropped
    if layout == "flat_pth":
        path = tmp_path / "checkpoints.pth"
        torch.save(sd, path)
    elif layout == "nested_model":
        path = tmp_path / "train_ckpt.pth"
        torch.save({"model": sd, "epoch": 3}, path)
    elif layout == "ddp_prefix":
        path = tmp_path / "model.pt"
        torch.save({f"module.{k}": v for k, v in sd.items()}, path)
    else:
        path = tmp_path / "weights.safetensors"
        save_file(sd, str(path))
    loaded = load_streamvggt(path, preset="tiny")
    assert not any(k.startswith("track_head") for k in loaded.state_dict())
    for a, b in zip(_stream(loaded, frames), outs):
        assert torch.equal(a.points, b.points) and torch.equal(a.pose_enc, b.pose_enc)


def test_missing_and_unexpected_keys_are_named(tmp_path, reference):
    model = reference[0]
    sd = dict(model.state_dict())
    removed = sorted(sd)[:7]
    for k in removed:
        del sd[k]
    sd["aggregator.bogus.weight"] = torch.zeros(2)
    path = tmp_path / "bad.pth"
    torch.save(sd, path)
    with pytest.raises(CheckpointError) as err:
        load_streamvggt(path, preset="tiny")
    msg = str(err.value)
    assert "7 missing key(s)" in msg and "1 unexpected key(s)" in msg
    assert removed[0] in msg and "aggregator.bogus.weight" in msg and str(path) in msg


def test_wrong_preset_and_unreadable_file(tmp_path, reference):
    model = reference[0]
    path = tmp_path / "tiny.safetensors"
    save_file(dict(model.state_dict()), str(path))
    with pytest.raises(CheckpointError, match="missing key"):
        load_streamvggt(path, preset="small")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_streamvggt(junk, preset="tiny")
    with pytest.raises(CheckpointError, match="not found"):
        load_streamvggt(tmp_path / "absent.pth", preset="tiny")


def test_random_init_is_deterministic_per_seed():
    a = load_streamvggt(None, preset="tiny", seed=4).state_dict()
    b = load_streamvggt(None, preset="tiny", seed=4).state_dict()
    c = load_streamvggt(None, preset="tiny", seed=5).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["aggregator.camera_token"], c["aggregator.camera_token"])
