"""Streaming state: save after frame k, restore into a new state, continue -> identical outputs."""

from __future__ import annotations


import torch
from safetensors.torch import load as st_load, save as st_save

from tests.conftest import random_frames

FIELDS = ("depth", "depth_conf", "points", "points_conf", "pose_enc", "extrinsic", "intrinsic")


def test_resume_is_bit_identical(tiny_model):
    frames = random_frames(6, seed=3)
    state = tiny_model.new_state()
    straight = [tiny_model.step(f, state) for f in frames]

    for k in (1, 3):
        first = tiny_model.new_state()
        for f in frames[:k]:
            tiny_model.step(f, first)
        sd = first.state_dict()
        # Through a real serialisation: tensors via safetensors bytes, plain values as they are.
        tensors = {n: v for n, v in sd.items() if isinstance(v, torch.Tensor)}
        plain = {n: v for n, v in sd.items() if not isinstance(v, torch.Tensor)}
        restored_sd = {**st_load(st_save(tensors)), **plain}
        resumed = tiny_model.new_state()
        resumed.load_state_dict(restored_sd)
        assert resumed.frames_seen == k
        for i, f in enumerate(frames[k:], start=k):
            out = tiny_model.step(f, resumed)
            for name in FIELDS:
                assert torch.equal(getattr(out, name), getattr(straight[i], name)), f"resume at {k}, frame {i}: {name}"


def test_first_frame_uses_its_own_special_tokens(tiny_model):
    """Slot 0 of camera/register tokens for frame 0 only: the same image as a later frame gives other outputs."""
    img = random_frames(1, seed=5)[0]
    state = tiny_model.new_state()
    a = tiny_model.step(img, state)
    fresh = tiny_model.new_state()
    fresh.load_state_dict(state.state_dict())
    b = tiny_model.step(img, fresh)
    assert not torch.allclose(a.pose_enc, b.pose_enc)


def test_cache_grows_by_one_frame_per_step(tiny_model):
    state = tiny_model.new_state()
    for t, f in enumerate(random_frames(3)):
        tiny_model.step(f, state)
        P = 5 + (56 // 14) * (70 // 14)
        for cache in state.cache.layers:
            assert cache.length == (t + 1) * P
            assert torch.equal(cache.frame_index, torch.arange(t + 1).repeat_interleave(P))
        for cache in state.camera_cache.layers:   # one entry per refinement iteration
            assert cache.length == 4 * (t + 1)
            assert torch.equal(cache.token_index[-4:], torch.arange(4))
