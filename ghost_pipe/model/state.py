"""StreamState: everything a continued streaming run needs, in one object (DESIGN.md, central interface)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ghost_pipe.model.kv_cache import LayerKVCache


@dataclass
class StreamState:
    """Per-layer global-attention KV stores, the camera-head trunk caches and the frame counter.

    `state_dict()` is exactly what a snapshot saves: a flat dict of CPU tensors and plain values.
    `frame_signals` is per-frame metadata (small tensors) that eviction policies attach; empty by default.
    """

    global_caches: list[LayerKVCache]
    camera_caches: list[LayerKVCache]
    frames_seen: int = 0
    frame_signals: dict[str, torch.Tensor] = field(default_factory=dict)
    device: str = "cpu"

    def kv_bytes(self) -> int:
        """Bytes of retained global-attention K/V over all layers (the memory eviction bounds)."""
        return sum(c.nbytes() for c in self.global_caches)

    def camera_kv_bytes(self) -> int:
        return sum(c.nbytes() for c in self.camera_caches)

    def state_dict(self) -> dict:
        sd: dict = {"frames_seen": self.frames_seen,
                    "num_global_layers": len(self.global_caches), "num_camera_layers": len(self.camera_caches)}
        for prefix, caches in (("global", self.global_caches), ("camera", self.camera_caches)):
            for i, cache in enumerate(caches):
                for key, value in cache.state_dict().items():
                    sd[f"{prefix}.{i}.{key}"] = value
        for key, value in self.frame_signals.items():
            sd[f"signals.{key}"] = value.detach().cpu().contiguous()
        return sd

    def load_state_dict(self, sd: dict) -> None:
        if int(sd["num_global_layers"]) != len(self.global_caches) or int(sd["num_camera_layers"]) != len(self.camera_caches):
            raise ValueError(
                f"state has {sd['num_global_layers']} global / {sd['num_camera_layers']} camera layers; "
                f"this model has {len(self.global_caches)} / {len(self.camera_caches)}: saved by another model preset")
        self.frames_seen = int(sd["frames_seen"])
        for prefix, caches in (("global", self.global_caches), ("camera", self.camera_caches)):
            for i, cache in enumerate(caches):
                sub = {k: sd[f"{prefix}.{i}.{k}"] for k in ("k", "v", "frame_ids", "token_ids", "capacity")}
                cache.load_state_dict(sub, self.device)
        self.frame_signals = {k[len("signals."):]: v.to(self.device) for k, v in sd.items() if k.startswith("signals.")}
