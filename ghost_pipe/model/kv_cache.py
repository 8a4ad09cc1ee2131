"""Key/value stores for streaming attention: the one interface the model has with eviction.

Keys are stored after k-norm and RoPE, once, when they are made (the official code re-normalises, re-rotates
and re-concatenates the whole cache every step; MODEL.md s.2 shows the two are equal). Buffers are
preallocated (at the budget when there is one), and without one grow by a fixed block of GROWTH_FRAMES appends'
positions, so what is allocated never exceeds what is held by more than one block (doubling would reserve up
to twice the cache: out of memory near frame 513 at 518x392 on an 80 GB GPU). A growth copies the layer once;
attention reads the whole cache every frame anyway, so the copies cost 1/GROWTH_FRAMES of that traffic. An
append copies only the new positions; `keep` compacts in place, which is all an eviction policy needs.

Each retained position carries (frame index, token index within the frame), so a policy can reason in frames
and tokens and a report can show which frames a layer still remembers. A per-head policy keeps a different
set per head; its index tensors are then [heads, n] instead of [n].
"""

from __future__ import annotations

from typing import Protocol

import torch

GROWTH_FRAMES = 16     # an unbounded store grows by this many appends' positions at a time


class EvictionHook(Protocol):
    def __call__(self, layer: "LayerKVCache", incoming: int, frame_index: int) -> torch.Tensor | None:
        """Called before `incoming` positions of `frame_index` are appended (or, bound with append_first,
        after they were, with incoming = 0: the new positions are candidates too). Returns the positions to
        keep ([n], or [heads, n] for a per-head policy), or None to keep everything."""


class LayerKVCache:
    """Retained keys/values of one attention layer: k, v [1, heads, length, head_dim], plus their positions."""

    def __init__(self, num_heads: int, head_dim: int, layer: int = 0, budget: int | None = None,
                 per_head: bool = False, capacity: int = 0) -> None:
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.layer = layer
        self.budget = budget              # most positions held after a step; None = unbounded
        self.per_head = per_head          # per-head index sets (keysim)
        self.initial_capacity = capacity
        self.evict: EvictionHook | None = None
        self.append_first = False         # the authors' code order: append, evict (new positions too), attend
        self.length = 0
        self._k: torch.Tensor | None = None
        self._v: torch.Tensor | None = None
        self._frame: torch.Tensor | None = None   # [capacity] or [heads, capacity] int64
        self._token: torch.Tensor | None = None
        # (frame, token) of the last position, known on the host after an append; None after an eviction or a
        # load, read back from the buffers then. Reading it from the device at every append would stop the
        # host once per layer per step on CUDA, which only an eviction (whose choice syncs anyway) needs.
        self._last: tuple[int, int] | None = None

    # ---- reading -------------------------------------------------------------------------------------
    @property
    def keys(self) -> torch.Tensor:
        """[1, heads, length, head_dim] view of the retained keys (post k-norm, post RoPE)."""
        if self._k is None:
            return torch.empty(1, self.num_heads, 0, self.head_dim)
        return self._k[:, :, : self.length]

    @property
    def values(self) -> torch.Tensor:
        if self._v is None:
            return torch.empty(1, self.num_heads, 0, self.head_dim)
        return self._v[:, :, : self.length]

    @property
    def frame_index(self) -> torch.Tensor:
        """Source frame of each retained position, in storage order: [length] ([heads, length] per head)."""
        if self._frame is None:
            return torch.empty((self.num_heads, 0) if self.per_head else (0,), dtype=torch.long)
        return self._frame[..., : self.length]

    @property
    def token_index(self) -> torch.Tensor:
        """Token within its frame (0 = camera, 1..4 = registers, 5.. = patches row-major), as `frame_index`."""
        if self._token is None:
            return torch.empty((self.num_heads, 0) if self.per_head else (0,), dtype=torch.long)
        return self._token[..., : self.length]

    @property
    def capacity(self) -> int:
        return 0 if self._k is None else self._k.shape[2]

    @property
    def nbytes(self) -> int:
        """Bytes of the retained K and V (numel x element size; spare capacity not counted)."""
        if self._k is None:
            return 0
        return 2 * self.length * self.num_heads * self.head_dim * self._k.element_size()

    @property
    def alloc_nbytes(self) -> int:
        """Bytes allocated for K and V (the capacity, held or not)."""
        if self._k is None:
            return 0
        return 2 * self.capacity * self.num_heads * self.head_dim * self._k.element_size()

    def bind(self, budget: int | None, per_head: bool = False, evict: EvictionHook | None = None,
             append_first: bool = False) -> None:
        """The one way a policy meets the store: its budget (None = unbounded), whether index sets are per
        head, the hook `append` calls when the budget would be exceeded, and when: before the append (GHOST.md,
        the paper's Alg. 1) or after it (`append_first`, the GHOST and InfiniteVGGT code: the new frame's
        positions are candidates, and its queries attend to what survives). Re-binding is allowed."""
        self.budget = budget
        self.per_head = per_head
        self.evict = evict
        self.append_first = append_first

    def set_budget(self, budget: int | None) -> None:
        """A new budget for the bound policy (keysim's dynamic allocation moves budgets between frames)."""
        self.budget = budget

    # ---- writing -------------------------------------------------------------------------------------
    def append(self, k: torch.Tensor, v: torch.Tensor, frame_index: int) -> None:
        """Add one frame's (or one camera iteration's) positions. k, v: [1, heads, n, head_dim].

        With a budget, the eviction hook runs first so that the cache never holds more than the budget
        after the append (GHOST.md "Step order"); bound with append_first, it runs after the append instead,
        on every position held (the buffers then hold up to budget + n between the two).
        """
        n = k.shape[2]
        if (self.evict is not None and self.budget is not None and not self.append_first
                and self.length + n > self.budget and self.length):
            kept = self.evict(self, n, frame_index)
            if kept is not None:
                self.keep(kept)
        first = 0
        if self.length:
            last_frame, last_token = self._last_position()
            if last_frame == frame_index:
                # Token indices continue across appends of the same frame (the camera head appends per iteration).
                first = last_token + 1
        self._reserve(self.length + n, k, incoming=n)
        end = self.length + n
        self._k[:, :, self.length:end].copy_(k)
        self._v[:, :, self.length:end].copy_(v)
        self._frame[..., self.length:end] = frame_index
        self._token[..., self.length:end] = torch.arange(first, first + n, device=self._token.device)
        self.length = end
        self._last = (frame_index, first + n - 1)
        if self.append_first and self.evict is not None and self.budget is not None and self.length > self.budget:
            kept = self.evict(self, 0, frame_index)
            if kept is not None:
                self.keep(kept)

    def keep(self, indices: torch.Tensor) -> None:
        """Retain only `indices` (positions into the current cache; [n], or [heads, n] for a per-head cache).

        Kept in ascending (temporal) order, compacted in place into the front of the same buffers.
        """
        if self._k is None:
            return
        idx = torch.sort(indices.to(device=self._k.device, dtype=torch.long), dim=-1).values
        n = int(idx.shape[-1])
        L = self.length
        if idx.ndim == 1:
            if n == L:
                return
            self._k[:, :, :n] = self._k[:, :, :L].index_select(2, idx)
            self._v[:, :, :n] = self._v[:, :, :L].index_select(2, idx)
            self._frame[..., :n] = self._frame[..., :L].index_select(-1, idx)
            self._token[..., :n] = self._token[..., :L].index_select(-1, idx)
        else:
            if not self.per_head:
                raise ValueError("per-head indices given to a cache whose positions are shared by all heads")
            g = idx[None, :, :, None].expand(1, self.num_heads, n, self.head_dim)
            self._k[:, :, :n] = torch.gather(self._k[:, :, :L], 2, g)
            self._v[:, :, :n] = torch.gather(self._v[:, :, :L], 2, g)
            self._frame[:, :n] = torch.gather(self._frame[:, :L], 1, idx)
            self._token[:, :n] = torch.gather(self._token[:, :L], 1, idx)
        self.length = n
        self._last = None

    def _last_position(self) -> tuple[int, int]:
        if self._last is None:
            self._last = (int(self._frame[..., self.length - 1].reshape(-1)[0]),
                          int(self._token[..., self.length - 1].reshape(-1)[0]))
        return self._last

    def _reserve(self, needed: int, like: torch.Tensor, incoming: int = 0) -> None:
        if self._k is not None and needed <= self.capacity:
            return
        if self.budget is not None:
            # Bounded: grow in the same fixed blocks, but never past the budget (the store never holds more
            # after an append), so a large bound a short run never reaches (the camera head's 2,048 frames)
            # costs only what is held, and no doubling reserves twice what the budget promises.
            new_cap = max(needed, min(self.budget, needed + GROWTH_FRAMES * incoming), self.initial_capacity)
        else:
            # Fixed blocks: the need plus GROWTH_FRAMES more appends of this size (0 on a restore: exact).
            new_cap = max(needed + GROWTH_FRAMES * incoming, self.initial_capacity)
        shape = (1, self.num_heads, new_cap, self.head_dim)
        idx_shape = (self.num_heads, new_cap) if self.per_head else (new_cap,)
        k = torch.empty(shape, dtype=like.dtype, device=like.device)
        v = torch.empty(shape, dtype=like.dtype, device=like.device)
        frame = torch.empty(idx_shape, dtype=torch.long, device=like.device)
        token = torch.empty(idx_shape, dtype=torch.long, device=like.device)
        if self._k is not None:
            L = self.length
            k[:, :, :L] = self._k[:, :, :L]
            v[:, :, :L] = self._v[:, :, :L]
            frame[..., :L] = self._frame[..., :L]
            token[..., :L] = self._token[..., :L]
        self._k, self._v, self._frame, self._token = k, v, frame, token

    # ---- persistence ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Tensors (retained part only, contiguous, on CPU) and plain values. The tensors are copies, never
        views of the live buffers (a full bounded layer's retained part is the whole buffer, which
        `.contiguous()` would return as is): the stream writes a snapshot in the background while the next
        steps evict into those buffers in place."""
        return {
            "k": _host_copy(self.keys),
            "v": _host_copy(self.values),
            "frame_index": _host_copy(self.frame_index),
            "token_index": _host_copy(self.token_index),
            "capacity": self.capacity,
        }

    def load_state_dict(self, sd: dict, device: torch.device | str = "cpu") -> None:
        k, v = sd["k"].to(device), sd["v"].to(device)
        self.length = 0
        self._k = self._v = self._frame = self._token = None
        self._last = None
        capacity = int(sd.get("capacity", 0))
        if capacity == 0 and k.shape[2] == 0:
            return
        # Same capacity as when saved, so later growth happens at the same step as in an uninterrupted run.
        self._reserve(max(capacity, k.shape[2]), k)
        n = k.shape[2]
        self._k[:, :, :n] = k
        self._v[:, :, :n] = v
        self._frame[..., :n] = sd["frame_index"].to(device)
        self._token[..., :n] = sd["token_index"].to(device)
        self.length = n


def _host_copy(t: torch.Tensor) -> torch.Tensor:
    """A contiguous CPU copy of `t`, one copy whatever its device and strides."""
    return t.detach().to("cpu", copy=True, memory_format=torch.contiguous_format)


class KVCache:
    """The per-layer stores of one attention stack (the 24 global layers, or the camera-head trunk)."""

    def __init__(self, layers: list[LayerKVCache]) -> None:
        self.layers = layers

    def __len__(self) -> int:
        return len(self.layers)

    def __getitem__(self, i: int) -> LayerKVCache:
        return self.layers[i]

    def __iter__(self):
        return iter(self.layers)

    @property
    def nbytes(self) -> int:
        return sum(layer.nbytes for layer in self.layers)

    @property
    def alloc_nbytes(self) -> int:
        return sum(layer.alloc_nbytes for layer in self.layers)

    def state_dict(self) -> dict:
        sd: dict = {"num_layers": len(self.layers)}
        for i, layer in enumerate(self.layers):
            for key, value in layer.state_dict().items():
                sd[f"{i}.{key}"] = value
            sd[f"{i}.budget"] = -1 if layer.budget is None else int(layer.budget)
        return sd

    def load_state_dict(self, sd: dict, device: torch.device | str = "cpu") -> None:
        if int(sd["num_layers"]) != len(self.layers):
            raise ValueError(f"saved state has {sd['num_layers']} layers, this model {len(self.layers)}: "
                             "it was saved by another model preset")
        for i, layer in enumerate(self.layers):
            layer.load_state_dict({k: sd[f"{i}.{k}"] for k in ("k", "v", "frame_index", "token_index", "capacity")},
                                  device)
            budget = int(sd[f"{i}.budget"])
            layer.set_budget(None if budget < 0 else budget)


class ClipKVCache:
    """Autograd-friendly stand-in for LayerKVCache in whole-clip training: appends by concatenation, so no
    tensor that backward needs is written in place. Same `append` / `keys` / `values` interface."""

    def __init__(self) -> None:
        self.keys: torch.Tensor | None = None
        self.values: torch.Tensor | None = None

    def append(self, k: torch.Tensor, v: torch.Tensor, frame_index: int) -> None:
        self.keys = k if self.keys is None else torch.cat([self.keys, k], dim=2)
        self.values = v if self.values is None else torch.cat([self.values, v], dim=2)


class WindowCarry:
    """What one global layer hands from a chunk of a streamed training clip to the next (truncated
    gradients through a detached cache): the keys and values of frame 0 and of the newest frames the next
    chunk's window still reaches, detached, with their frame numbers. `Attention.windowed` reads it before a
    chunk and refills it after."""

    def __init__(self) -> None:
        self.keys: torch.Tensor | None = None      # [F, heads, P, head_dim]
        self.values: torch.Tensor | None = None
        self.frames: torch.Tensor | None = None    # [F] frame numbers within the clip
        self.next_frame = 0                       # the frame number the next chunk starts at

    def keep(self, keys: torch.Tensor, values: torch.Tensor, frames: torch.Tensor, window: int) -> None:
        """Retain, detached, frame 0 and the frames later chunks can still see: a frame t attends to frames
        t - window + 1 .. t, so after frame `last` the next chunk needs frames last - window + 2 onwards."""
        last = int(frames[-1])
        kept = (frames == 0) | (frames >= last - window + 2)
        self.keys, self.values = keys[kept].detach(), values[kept].detach()
        self.frames, self.next_frame = frames[kept], last + 1


class ChunkCarry:
    """The state a streamed training clip carries between its chunks: one WindowCarry a global layer and the
    camera head's trunk caches (which streaming never evicts), detached after each chunk's backward so the
    gradients stop at the chunk boundary."""

    def __init__(self, depth: int, trunk_depth: int) -> None:
        self.windows = [WindowCarry() for _ in range(depth)]
        self.trunk = [ClipKVCache() for _ in range(trunk_depth)]

    def detach(self) -> None:
        for cache in self.trunk:
            if cache.keys is not None:
                cache.keys, cache.values = cache.keys.detach(), cache.values.detach()
