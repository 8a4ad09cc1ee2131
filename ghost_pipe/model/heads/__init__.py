"""Prediction heads: camera (pose encoding) and DPT (depth, points)."""
