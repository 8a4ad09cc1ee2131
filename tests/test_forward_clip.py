"""The differentiable whole-clip pass (training) equals streaming the frames one by one."""

from __future__ import annotations

import torch

from tests.conftest import random_frames


def test_forward_clip_matches_streaming_and_has_gradients(tiny_model):
    frames = random_frames(3, seed=9)
    state = tiny_model.new_state()
    streamed = [tiny_model.step(f, state) for f in frames]
    out = tiny_model.forward_clip(frames)
    for name, attr in (("depth", "depth"), ("depth_conf", "depth_conf"), ("points", "points"),
                       ("points_conf", "points_conf"), ("pose_enc", "pose_enc")):
        ref = torch.stack([getattr(s, attr) for s in streamed])
        torch.testing.assert_close(out[name].detach(), ref, rtol=1e-4, atol=1e-5, msg=name)
    loss = out["depth"].mean() + out["pose_enc"].square().mean()
    loss.backward()
    grads = [p.grad for p in tiny_model.parameters() if p.requires_grad]
    assert all(g is not None for g in grads[:10])
    assert tiny_model.camera_head.trunk[0].attn.qkv.weight.grad.abs().sum() > 0
    tiny_model.zero_grad(set_to_none=True)


def test_windowed_clip_matches_streaming_under_the_recent_policy(tiny_model):
    """context_frames = N is the stream whose cache the `recent` policy bounds at N + 1 frames' tokens a layer
    (frame 0 and the newest N frames): a second computation of the same context, by the eviction engine."""
    from ghost_pipe.eviction.registry import make_policy

    frames = random_frames(7, seed=3)
    per_frame = tiny_model.cfg.tokens_per_frame(56, 70)
    depth = tiny_model.cfg.depth
    for window in (2, 4):
        state = tiny_model.new_state(make_policy("recent", (window + 1) * per_frame * depth, depth),
                                     image_size=(56, 70))
        streamed = [tiny_model.step(f, state) for f in frames]
        out = tiny_model.forward_clip(frames, context_frames=window)
        for name in ("depth", "points", "pose_enc"):
            ref = torch.stack([getattr(s, name) for s in streamed])
            torch.testing.assert_close(out[name].detach(), ref, rtol=1e-4, atol=1e-4, msg=f"{name} at {window}")
        # The window changes what later frames see: the full cache's pass differs from frame window + 1 on.
        full = tiny_model.forward_clip(frames)["pose_enc"].detach()
        torch.testing.assert_close(full[:window + 1], out["pose_enc"][:window + 1].detach(), rtol=1e-4, atol=1e-5)
        assert (full[window + 1:] - out["pose_enc"][window + 1:].detach()).abs().max() > 1e-3
    out["pose_enc"].square().mean().backward()
    assert tiny_model.aggregator.global_blocks[0].attn.qkv.weight.grad.abs().sum() > 0
    tiny_model.zero_grad(set_to_none=True)
