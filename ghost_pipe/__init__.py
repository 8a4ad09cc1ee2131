"""ghost-pipe: long-video 3D reconstruction with StreamVGGT and GHOST KV-cache eviction."""

__version__ = "0.1.0"
