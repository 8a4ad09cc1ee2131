"""Preprocessing as the official load_and_preprocess_images."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from ghost_pipe.model.preprocess import load_and_preprocess_images, preprocess_image, target_size


def test_example_photographs_become_518x392(data_dir):
    paths = sorted((data_dir / "example_building").glob("*.jpg"))
    assert len(paths) == 9
    batch = load_and_preprocess_images(paths[:2])
    assert batch.shape == (2, 3, 392, 518)
    # Independent computation: PIL bicubic to (518, round(384*518/512/14)*14 = 392), scaled to [0, 1].
    with Image.open(paths[0]) as im:
        ref = np.asarray(im.convert("RGB").resize((518, 392), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0
    np.testing.assert_array_equal(batch[0].permute(1, 2, 0).numpy(), ref)
    # A decoded video frame (uint8 array) gives the same tensor as the file.
    with Image.open(paths[0]) as im:
        arr = np.asarray(im.convert("RGB"))
    assert torch.equal(preprocess_image(arr), batch[0])


def test_rounding_uses_python_round():
    # 1000x700 -> 700*518/1000/14 = 25.9 -> 26*14 = 364; 518x259 -> 259/14 = 18.5 -> ties to even: 18*14 = 252
    assert target_size(1000, 700) == (518, 364)
    assert target_size(518, 259) == (518, 252)
    assert target_size(300, 600, mode="pad") == (252, 518)   # 300*518/600/14 = 18.5 -> 18


def test_portrait_crop_and_pad():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(600, 300, 3), dtype=np.uint8)      # H=600, W=300
    crop = preprocess_image(img, mode="crop")
    assert crop.shape == (3, 518, 518)
    full = np.asarray(Image.fromarray(img).resize((518, 1036), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0
    np.testing.assert_array_equal(crop.permute(1, 2, 0).numpy(), full[259:259 + 518])   # centre rows
    pad = preprocess_image(img, mode="pad")
    assert pad.shape == (3, 518, 518)
    left = (518 - 252) // 2
    assert torch.all(pad[:, :, :left] == 1.0) and torch.all(pad[:, :, left + 252:] == 1.0)
    assert not torch.all(pad[:, :, left:left + 252] == 1.0)


def test_rgba_is_composited_on_white_and_bad_arrays_rejected():
    rgba = np.zeros((392, 518, 4), dtype=np.uint8)          # fully transparent black
    out = preprocess_image(rgba)
    assert torch.all(out == 1.0)
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(np.zeros((10, 10, 3), dtype=np.float32))
