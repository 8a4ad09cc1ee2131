"""StreamState: everything a continued streaming run needs, in one object (DESIGN.md, central interface)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ghost_pipe.model.kv_cache import KVCache


@dataclass
class StreamState:
    """Global-attention KV stores (`cache.layers[l]`), camera-head trunk caches, frame counter, and the
    per-frame metadata eviction policies keep (`signals[frame]`).

    `state_dict()` is exactly what a snapshot saves: a flat dict of CPU tensors and plain values.
    """

    cache: KVCache
    camera_cache: KVCache
    frames_seen: int = 0
    signals: dict[int, Any] = field(default_factory=dict)
    device: str = "cpu"
    policy: Any = None            # the eviction policy object (None = full cache); it owns its own state

    def kv_bytes(self) -> int:
        """All KV bytes held: global layers plus the camera-head cache."""
        return self.cache.nbytes + self.camera_cache.nbytes

    def kv_alloc_bytes(self) -> int:
        """All KV bytes allocated (held plus spare capacity), global layers and camera head."""
        return self.cache.alloc_nbytes + self.camera_cache.alloc_nbytes

    def state_dict(self) -> dict:
        sd: dict = {"frames_seen": self.frames_seen}
        for prefix, store in (("cache", self.cache), ("camera_cache", self.camera_cache)):
            for key, value in store.state_dict().items():
                sd[f"{prefix}.{key}"] = value
        if self.policy is not None:
            for key, value in self.policy.state_dict(self).items():
                sd[f"policy.{key}"] = value
        return sd

    def load_state_dict(self, sd: dict) -> None:
        self.frames_seen = int(sd["frames_seen"])
        for prefix, store in (("cache", self.cache), ("camera_cache", self.camera_cache)):
            sub = {k[len(prefix) + 1:]: v for k, v in sd.items() if k.startswith(prefix + ".")}
            store.load_state_dict(sub, self.device)
        if self.policy is not None:
            self.policy.load_state_dict(self, {k[len("policy."):]: v for k, v in sd.items() if k.startswith("policy.")})
