"""The aggregator's 2D RoPE (ghost_pipe/model/layers/rope.py) against the reference's rotate-half formula,
written out here as the official code computes it: t * cos + cat([-b, a]) * sin within each axis' half."""

from __future__ import annotations

import math

import pytest
import torch

from ghost_pipe.model.layers.rope import RotaryTables, patch_positions


def rotate_half_reference(t: torch.Tensor, positions: torch.Tensor, freq: float) -> torch.Tensor:
    """Tables built per call as the reference builds them (f_i = 1 / freq^(2i/(D/2)) in float32, duplicated
    as [a, a]), the rows' rotation on the first half of the head vector, the columns' on the second."""
    head_dim = t.shape[-1]
    half = head_dim // 2
    inv_freq = 1.0 / (freq ** (torch.arange(0, half, 2).float() / half))

    def rotate(u: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        angles = pos[:, None].float() * inv_freq[None]
        angles = torch.cat([angles, angles], dim=-1)
        cos, sin = angles.cos().to(u.dtype), angles.sin().to(u.dtype)
        a, b = u[..., : half // 2], u[..., half // 2:]
        return u * cos + torch.cat([-b, a], dim=-1) * sin

    ty, tx = t.chunk(2, dim=-1)
    return torch.cat([rotate(ty, positions[:, 0]), rotate(tx, positions[:, 1])], dim=-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_rope_gives_the_reference_bits(dtype):
    positions = patch_positions(7, 9, 5, torch.device("cpu"))          # 5 special tokens at (0, 0)
    tables = RotaryTables(positions, 64, 100.0, torch.float32, max_pos=10)
    g = torch.Generator().manual_seed(0)
    for scale in (1e-3, 1.0, 1e3):
        t = (torch.randn(2, 4, positions.shape[0], 64, generator=g) * scale).to(dtype)
        got = tables.apply(t)
        assert got.dtype == dtype and torch.equal(got, rotate_half_reference(t, positions, 100.0))
    # A strided input, as q comes out of the qkv projection's permute when there is no qk-norm.
    qkv = torch.randn(1, positions.shape[0], 3, 4, 64, generator=g).to(dtype).permute(2, 0, 3, 1, 4)
    assert torch.equal(tables.apply(qkv[0]), rotate_half_reference(qkv[0], positions, 100.0))


def test_rope_is_a_rotation_by_the_positions_angle():
    """Closed form: in each axis' half (8 of D = 16 channels), the pair (x_j, x_{j+4}) turns by the angle
    position * f_j, f_j = freq^(-2j/8); a token at the origin (the special tokens) is unchanged. The tables'
    angles are float32 (as the reference's), hence the tolerance."""
    positions = torch.tensor([[0, 0], [3, 5]])
    tables = RotaryTables(positions, 16, 100.0, torch.float64)
    t = torch.randn(1, 1, 2, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    out = tables.apply(t)
    assert torch.equal(out[..., 0, :], t[..., 0, :])
    for axis, pos in ((0, 3), (1, 5)):
        for j in range(4):
            f = 100.0 ** (-2 * j / 8)
            x, y = t[0, 0, 1, axis * 8 + j], t[0, 0, 1, axis * 8 + j + 4]
            c, s = math.cos(pos * f), math.sin(pos * f)
            assert torch.allclose(out[0, 0, 1, axis * 8 + j], x * c - y * s, rtol=0, atol=1e-5)
            assert torch.allclose(out[0, 0, 1, axis * 8 + j + 4], y * c + x * s, rtol=0, atol=1e-5)
