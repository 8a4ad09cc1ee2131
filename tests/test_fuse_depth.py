"""Fusing from depth + camera: the unprojection gives back the renderer's own world points."""

from __future__ import annotations

import numpy as np

from ghost_pipe.datasets.synthetic import SyntheticScene
from ghost_pipe.stages.fuse import FuseParams
from ghost_pipe.stages.stream_outputs import unproject_depth


def test_unprojected_depth_is_the_rendered_surface():
    scene = SyntheticScene(7, width=40, height=30, focal=33.0)
    view = scene.render_clip(120, 2, stride=9)
    for t in range(2):
        depth = view.depth[t].numpy()
        points = unproject_depth(depth, view.cam_from_world[t].numpy(), view.intrinsic.numpy())
        expected = view.points[t].numpy().reshape(-1, 3)
        finite = np.isfinite(depth.reshape(-1))
        assert finite.mean() > 0.9
        np.testing.assert_allclose(points[finite], expected[finite], atol=2e-4 * np.abs(expected[finite]).max())


def test_fuse_source_is_checked():
    FuseParams(source="depth").validate()
    try:
        FuseParams(source="normals").validate()
    except ValueError as exc:
        assert "source" in str(exc)
    else:
        raise AssertionError("an unknown source was accepted")
