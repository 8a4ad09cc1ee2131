"""Per-layer key/value store for streaming attention: the one interface the model has with eviction.

Keys are stored after k-norm and RoPE, once, when they are made (the official code re-normalises, re-rotates
and re-concatenates the whole cache every step; MODEL.md s.2 shows the two are equal). Buffers are
preallocated and grow geometrically, so an append copies only the new frame; `keep` compacts in place, which
is all an eviction policy needs.

Each retained position carries (frame index, token index within the frame), so a policy can reason in frames
and tokens and a report can show which frames a layer still remembers.
"""

from __future__ import annotations

import torch


class LayerKVCache:
    """Retained keys/values of one attention layer: k, v [1, heads, length, head_dim], plus their positions."""

    def __init__(self, num_heads: int, head_dim: int, capacity: int = 0) -> None:
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.initial_capacity = capacity   # a budget-sized store asks for its size up front
        self.length = 0
        self._k: torch.Tensor | None = None
        self._v: torch.Tensor | None = None
        self._frame: torch.Tensor | None = None   # [capacity] int64: source frame of each position
        self._token: torch.Tensor | None = None   # [capacity] int64: token index inside its frame

    # ---- reading -------------------------------------------------------------------------------------
    @property
    def keys(self) -> torch.Tensor:
        """[1, heads, length, head_dim] view of the retained keys (post k-norm, post RoPE)."""
        return self._k[:, :, : self.length] if self._k is not None else torch.empty(1, self.num_heads, 0, self.head_dim)

    @property
    def values(self) -> torch.Tensor:
        return self._v[:, :, : self.length] if self._v is not None else torch.empty(1, self.num_heads, 0, self.head_dim)

    @property
    def frame_ids(self) -> torch.Tensor:
        """[length] source frame index of each retained position."""
        return self._frame[: self.length] if self._frame is not None else torch.empty(0, dtype=torch.long)

    @property
    def token_ids(self) -> torch.Tensor:
        """[length] token index (0 = camera token, then registers, then patches) within its frame."""
        return self._token[: self.length] if self._token is not None else torch.empty(0, dtype=torch.long)

    @property
    def capacity(self) -> int:
        return 0 if self._k is None else self._k.shape[2]

    def nbytes(self) -> int:
        """Bytes held by the retained K and V (not the spare capacity)."""
        if self._k is None:
            return 0
        return 2 * self.length * self.num_heads * self.head_dim * self._k.element_size()

    # ---- writing -------------------------------------------------------------------------------------
    def append(self, k: torch.Tensor, v: torch.Tensor, frame_index: int) -> None:
        """Add one frame's (or one iteration's) positions. k, v: [1, heads, n, head_dim]."""
        n = k.shape[2]
        self._reserve(self.length + n, k)
        end = self.length + n
        self._k[:, :, self.length:end].copy_(k)
        self._v[:, :, self.length:end].copy_(v)
        self._frame[self.length:end] = frame_index
        # Token indices continue across appends of the same frame (the camera head appends once per iteration).
        first = 0
        if self.length and int(self._frame[self.length - 1]) == frame_index:
            first = int(self._token[self.length - 1]) + 1
        self._token[self.length:end] = torch.arange(first, first + n, device=self._token.device)
        self.length = end

    def keep(self, indices: torch.Tensor) -> None:
        """Retain only `indices` (positions into the current cache, any order; kept in ascending order).

        Compacts in place into the front of the same buffers: no reallocation.
        """
        idx = torch.sort(indices.to(device=self._k.device, dtype=torch.long)).values if self._k is not None else indices
        n = int(idx.numel())
        if self._k is None or n == self.length:
            return
        self._k[:, :, :n] = self._k[:, :, : self.length].index_select(2, idx)
        self._v[:, :, :n] = self._v[:, :, : self.length].index_select(2, idx)
        self._frame[:n] = self._frame[: self.length].index_select(0, idx)
        self._token[:n] = self._token[: self.length].index_select(0, idx)
        self.length = n

    def _reserve(self, needed: int, like: torch.Tensor) -> None:
        if self._k is not None and needed <= self.capacity:
            return
        # Geometric growth: amortised O(1) per appended position, never a per-step copy of the whole cache.
        new_cap = max(needed, self.initial_capacity, 2 * self.capacity)
        shape = (1, self.num_heads, new_cap, self.head_dim)
        k = torch.empty(shape, dtype=like.dtype, device=like.device)
        v = torch.empty(shape, dtype=like.dtype, device=like.device)
        frame = torch.empty(new_cap, dtype=torch.long, device=like.device)
        token = torch.empty(new_cap, dtype=torch.long, device=like.device)
        if self._k is not None:
            k[:, :, : self.length] = self._k[:, :, : self.length]
            v[:, :, : self.length] = self._v[:, :, : self.length]
            frame[: self.length] = self._frame[: self.length]
            token[: self.length] = self._token[: self.length]
        self._k, self._v, self._frame, self._token = k, v, frame, token

    # ---- persistence ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Tensors (retained part only, contiguous, on CPU) and plain values."""
        return {
            "k": self.keys.detach().cpu().contiguous(),
            "v": self.values.detach().cpu().contiguous(),
            "frame_ids": self.frame_ids.cpu().contiguous(),
            "token_ids": self.token_ids.cpu().contiguous(),
            "capacity": self.capacity,
        }

    def load_state_dict(self, sd: dict, device: torch.device | str = "cpu") -> None:
        k, v = sd["k"].to(device), sd["v"].to(device)
        self.length = 0
        self._k = None
        if k.shape[2] == 0 and int(sd.get("capacity", 0)) == 0:
            return
        # Same capacity as when saved, so later growth happens at the same step as in an uninterrupted run.
        self._reserve(max(int(sd.get("capacity", 0)), k.shape[2]), k)
        n = k.shape[2]
        self._k[:, :, :n] = k
        self._v[:, :, :n] = v
        self._frame[:n] = sd["frame_ids"].to(device)
        self._token[:n] = sd["token_ids"].to(device)
        self.length = n
