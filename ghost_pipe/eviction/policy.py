"""The eviction-policy interface the KV store calls before each append (DESIGN.md "central interface").

A policy is bound to one StreamState. The model calls `begin_frame` before a frame's aggregator pass and
`end_frame` after its heads; the store calls `select` when a layer would exceed its budget. Order per layer at
frame t (GHOST.md "Step order"): evict from frames < t down to B_l - P, append frame t, attend; a policy with
`append_first` (the reference policies) is called after the append instead, down to B_l, frame t a candidate.
"""

from __future__ import annotations

import torch

from ghost_pipe.eviction.budgets import check_budgets
from ghost_pipe.model.kv_cache import LayerKVCache


class EvictionPolicy:
    name = "base"
    per_head = False
    append_first = False      # True: evict after the frame's append (the authors' code order; model/kv_cache.py)

    def __init__(self, budgets: list[int] | None) -> None:
        self.budgets = budgets
        self.tokens_per_frame: int | None = None

    # -- lifecycle -------------------------------------------------------------------------------------
    def attach(self, state) -> None:
        self.state = state
        for layer, budget in zip(state.cache.layers, self.budgets or [None] * len(state.cache.layers)):
            layer.bind(budget, per_head=self.per_head, evict=self._hook, append_first=self.append_first)
        self.validate_if_known()

    def set_tokens_per_frame(self, tokens: int) -> None:
        self.tokens_per_frame = tokens
        self.validate_if_known()

    def validate_if_known(self) -> None:
        if self.budgets is not None and self.tokens_per_frame is not None:
            check_budgets(self.budgets, self.tokens_per_frame, frames=1 if self.append_first else 2)

    def begin_frame(self, state, frame_index: int) -> None:
        """Before the aggregator runs frame `frame_index`."""

    def frame_encoded(self, state, frame_index: int, patch_tokens: torch.Tensor, grid: tuple[int, int]) -> None:
        """After the patch encoder, before the first block: patch_tokens [N_p, dim] of frame `frame_index`
        on its (rows, columns) patch grid."""

    def end_frame(self, state, out) -> None:
        """After the heads of a frame ran (signals are computed here)."""

    def _hook(self, layer: LayerKVCache, incoming: int, frame_index: int) -> torch.Tensor | None:
        target = layer.budget - incoming      # budget counted after the append
        return self.select(layer, target, frame_index)

    def select(self, layer: LayerKVCache, target: int, frame_index: int) -> torch.Tensor | None:
        """Positions of `layer` to keep (at most `target` of them), or None for all."""
        return None

    # -- persistence (what a snapshot needs beyond the caches) ---------------------------------------------
    def state_dict(self, state) -> dict:
        return {"name": self.name}

    def load_state_dict(self, state, sd: dict) -> None:
        if sd.get("name", self.name) != self.name:
            raise ValueError(f"saved state used eviction policy {sd.get('name')!r}, this state {self.name!r}")


def anchor_split(layer: LayerKVCache, target: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(anchor position indices, candidate position indices, how many candidates fit) for a shared-index layer.

    The anchor is frame 0, always retained in full ("anchor-1 mode").
    """
    is_anchor = layer.frame_index == 0
    anchor = is_anchor.nonzero().squeeze(1)
    cand = (~is_anchor).nonzero().squeeze(1)
    room = target - anchor.numel()
    if room < 0:
        raise RuntimeError(f"layer {layer.layer}: budget leaves no room beyond the anchor frame")
    return anchor, cand, min(room, cand.numel())


def top_by_score(score: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k highest scores along the last dim; ties: the older (lower index) position loses.

    Reversing first makes newer positions come first, and a stable sort keeps that order among equals.
    """
    n = score.shape[-1]
    rev = score.flip(-1)
    order = torch.sort(rev, dim=-1, descending=True, stable=True).indices[..., :k]
    return n - 1 - order
