"""Pose encoding -> matrices, against closed forms."""

from __future__ import annotations

import math

import torch

from ghost_pipe.model.pose_encoding import pose_encoding_to_extri_intri, quat_to_rotation, rotation_to_quat


def test_quaternion_about_z_and_unnormalised():
    a = 0.7
    q = torch.tensor([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)], dtype=torch.float64)   # x, y, z, w
    expected = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(quat_to_rotation(q), expected)
    torch.testing.assert_close(quat_to_rotation(3.5 * q), expected)   # s = 2/|q|^2: scale does not matter


def test_extrinsic_and_intrinsic_from_fov():
    enc = torch.tensor([1.0, -2.0, 3.0, 0, 0, 0, 1.0, 2 * math.atan(0.5), 2 * math.atan(0.25)])
    ext, K = pose_encoding_to_extri_intri(enc, height=392, width=518)
    torch.testing.assert_close(ext, torch.tensor([[1.0, 0, 0, 1], [0, 1, 0, -2], [0, 0, 1, 3]]))
    # fy = (H/2)/tan(fov_h/2) = 196/0.5, fx = (W/2)/tan(fov_w/2) = 259/0.25
    torch.testing.assert_close(K, torch.tensor([[1036.0, 0, 259], [0, 392, 196], [0, 0, 1]]))


def test_rotation_to_quat_round_trip():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(200, 4, generator=g, dtype=torch.float64)
    R = quat_to_rotation(q)
    q2 = rotation_to_quat(R)
    torch.testing.assert_close(quat_to_rotation(q2), R)
    assert torch.all(q2[:, 3] >= 0)
    torch.testing.assert_close(q2.norm(dim=-1), torch.ones(200, dtype=torch.float64))
