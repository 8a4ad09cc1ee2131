"""Transformer building blocks shared by DINOv2, the aggregator and the camera head."""
