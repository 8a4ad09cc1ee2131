"""Intrinsics at the source resolution: the decode stage's source -> model pixel map, checked against the
evaluator's own GT transforms (an independent implementation of each preprocessing mode), and an oracle
run whose source-resolution intrinsics are the scene's true camera."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from ghost_pipe.datasets.crop_resize import crop_resize_frame
from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.stages.inputs import DecodeParams, model_size, open_source, source_to_model
from ghost_pipe.stages.evaluate import gt_at_model_resolution
from tests.pipeline_support import oracle_run


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    root = tmp_path_factory.mktemp("src")
    write_scene(root / "scene", 1, seed=5, width=200, height=150)
    source, _ = open_source(root / "scene" / "seq-01", "7scenes")
    return source[0]


@pytest.mark.parametrize("mode,width", [("crop", 126), ("crop", 70), ("pad", 126), ("eval", 126)])
def test_pixel_map_moves_intrinsics_as_the_evaluator_does(frame, mode, width):
    p = DecodeParams(width=width, mode=mode)
    height, model_w = model_size(frame.width, frame.height, p)
    sx, sy, ox, oy = source_to_model(frame, p, height, model_w)
    K = frame.intrinsic
    if mode == "eval":
        expected = crop_resize_frame(frame, model_w, height).intrinsic
    else:
        expected = gt_at_model_resolution(frame, p, height, model_w)[1]
    mapped = np.array([[K[0, 0] * sx, 0, K[0, 2] * sx + ox], [0, K[1, 1] * sy, K[1, 2] * sy + oy], [0, 0, 1]])
    np.testing.assert_allclose(mapped, expected, atol=1e-6)


@pytest.mark.parametrize("mode,width", [("crop", 126), ("crop", 70), ("pad", 126), ("eval", 126)])
def test_the_inverse_map_gives_back_the_whole_source_camera(frame, mode, width):
    """unmap_intrinsics undoes map_intrinsics: the model-grid camera of each mode taken back is the source
    camera of the whole image (the crop's offset, or the padding, removed)."""
    from ghost_pipe.datasets.calibration import map_intrinsics, unmap_intrinsics
    p = DecodeParams(width=width, mode=mode)
    height, model_w = model_size(frame.width, frame.height, p)
    pixel_map = source_to_model(frame, p, height, model_w)
    K = frame.intrinsic
    back = unmap_intrinsics(map_intrinsics(K, *pixel_map), *pixel_map)
    np.testing.assert_allclose(back, K, rtol=0, atol=1e-9)


def test_oracle_run_reports_the_true_source_camera(tmp_path):
    """Frames rendered at 252 x 196 and decoded to 126 x 98: the model-resolution intrinsics are halved (to
    pixel-centre accuracy), the source-resolution ones are the scene's own camera."""
    run_dir, scene = oracle_run(tmp_path, frames=3, scene_size=(252, 196))
    parts = pq.read_table(run_dir / "stream" / "parts").sort_by("frame_index")
    info = json.loads((scene / "scene.json").read_text())
    K = np.asarray(info["intrinsic"])
    assert parts.column("src_width_px")[0].as_py() == 252 and parts.column("width_px")[0].as_py() == 126
    for row in range(3):
        got = [parts.column(c)[row].as_py() for c in ("fx_src_px", "fy_src_px", "cx_src_px", "cy_src_px")]
        np.testing.assert_allclose(got, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], atol=1e-3)
    assert parts.column("fx_px")[0].as_py() == pytest.approx(K[0, 0] / 2, abs=1e-3)
