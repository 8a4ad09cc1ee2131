"""2D rotary position embedding of the aggregator (MODEL.md s.2, "Positions and 2D RoPE")."""

from __future__ import annotations

import torch


def patch_positions(grid_h: int, grid_w: int, num_special: int, device: torch.device) -> torch.Tensor:
    """Integer (row, col) per token: special tokens (0, 0), patch (y, x) at (y + 1, x + 1). -> [P, 2]."""
    ys, xs = torch.meshgrid(torch.arange(grid_h, device=device), torch.arange(grid_w, device=device), indexing="ij")
    patches = torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1) + 1
    special = torch.zeros(num_special, 2, dtype=patches.dtype, device=device)
    return torch.cat([special, patches], dim=0)


class RotaryTables:
    """cos/sin tables for one frame's token positions, built once per step and shared by every block.

    For a head vector of size D, the first D/2 channels rotate with the row, the last D/2 with the column;
    inside each half, frequency f_i = freq^(-2i/(D/2)) for i < D/4, duplicated as [a, a] (rotate-half style).
    """

    def __init__(self, positions: torch.Tensor, head_dim: int, freq: float, dtype: torch.dtype,
                 max_pos: int | None = None) -> None:
        """max_pos: positions.max() + 1 when the caller knows it (patch_positions: max(grid_h, grid_w) + 1);
        reading it from the tensor would stop the host at every step on CUDA."""
        half = head_dim // 2
        exponents = torch.arange(0, half, 2, device=positions.device).float() / half
        inv_freq = 1.0 / (freq ** exponents)
        if max_pos is None:
            max_pos = int(positions.max()) + 1
        angles = torch.outer(torch.arange(max_pos, device=positions.device, dtype=inv_freq.dtype), inv_freq)
        angles = angles.to(dtype)
        angles = torch.cat([angles, angles], dim=-1)
        cos, sin = angles.cos().to(dtype), angles.sin().to(dtype)
        # [P, D]: the row's table for the first half of the head vector, the column's for the second;
        # broadcast over batch and heads at use.
        self.cos = torch.cat([cos[positions[:, 0]], cos[positions[:, 1]]], dim=-1)
        self.sin = torch.cat([sin[positions[:, 0]], sin[positions[:, 1]]], dim=-1)
        self.dtype = dtype

    def apply(self, t: torch.Tensor) -> torch.Tensor:
        """t: [B, heads, P, D] -> rotated, same shape.

        Rotate-half within each axis' half, [a, b] -> a*cos - b*sin, b*cos + a*sin, written as one product
        and two in-place updates of quarter views: the same three roundings per element as the reference's
        t*cos + cat([-b, a])*sin (negation is exact, and x + (-y) is x - y), so the same bits, without its
        negated copy and three concatenations (per head vector quarter q: 0, 1 the row's; 2, 3 the column's)."""
        if t.dtype != self.dtype:
            # Tables follow the tensor's dtype, as the reference builds them per call.
            return _with_dtype(self, t.dtype).apply(t)
        out = t * self.cos
        q = t.unflatten(-1, (2, 2, -1))                 # [..., axis, quarter, D/4]
        o = out.unflatten(-1, (2, 2, -1))
        sin = self.sin.unflatten(-1, (2, 2, -1))
        o[..., 0, :].sub_(q[..., 1, :] * sin[..., 0, :])
        o[..., 1, :].add_(q[..., 0, :] * sin[..., 1, :])
        return out


def _with_dtype(tables: RotaryTables, dtype: torch.dtype) -> RotaryTables:
    other = object.__new__(RotaryTables)
    other.cos, other.sin = tables.cos.to(dtype), tables.sin.to(dtype)
    other.dtype = dtype
    return other
