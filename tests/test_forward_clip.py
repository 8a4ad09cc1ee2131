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


def test_chunked_clip_is_the_windowed_clip_and_stops_gradients_at_chunk_boundaries(tiny_model):
    """A clip given chunk by chunk through a ChunkCarry predicts what the windowed whole-clip pass predicts
    (chunks that split the window, one that holds all of it, a last short chunk), and a loss on a later chunk
    sends no gradient into an earlier chunk's frames, while the whole-clip pass does (truncated gradients)."""
    frames = random_frames(9, seed=5)
    window = 3
    whole = tiny_model.forward_clip(frames, context_frames=window)
    for chunk in (2, 4, 9):
        carry = tiny_model.new_chunk_carry()
        parts = [tiny_model.forward_clip(frames[c:c + chunk], context_frames=window, carry=carry)
                 for c in range(0, len(frames), chunk)]
        for name in ("depth", "points_conf", "pose_enc"):
            torch.testing.assert_close(torch.cat([p[name] for p in parts]).detach(), whole[name].detach(),
                                       rtol=1e-4, atol=1e-5, msg=f"{name} in chunks of {chunk}")
        # The carry holds frame 0 and the window's newest frames but one: what frame 9 would need.
        assert carry.windows[0].frames.tolist() == [0, 7, 8]

    images = frames.clone().requires_grad_(True)
    carry = tiny_model.new_chunk_carry()
    first = tiny_model.forward_clip(images[:4], context_frames=window, carry=carry)
    carry.detach()
    second = tiny_model.forward_clip(images[4:], context_frames=window, carry=carry)
    (second["pose_enc"].square().sum() + second["depth"].mean()).backward()
    assert images.grad[:4].abs().max() == 0 and images.grad[4:].abs().max() > 0
    assert first["pose_enc"].requires_grad                  # the first chunk's graph is its own, not freed
    images.grad = None
    out = tiny_model.forward_clip(images, context_frames=window)
    (out["pose_enc"][4:].square().sum() + out["depth"][4:].mean()).backward()
    assert images.grad[1:4].abs().max() > 0                 # frames 1-3 reach frame 4 through the window
    tiny_model.zero_grad(set_to_none=True)


def test_a_chunked_clip_needs_a_bounded_context(tiny_model):
    import pytest

    with pytest.raises(ValueError, match="bounded context"):
        tiny_model.forward_clip(random_frames(2), carry=tiny_model.new_chunk_carry())
