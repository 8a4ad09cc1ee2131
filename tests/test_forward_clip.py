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
