"""The one rule for an unusable camera (stages/camera_check.py), on closed-form cameras."""

from __future__ import annotations

import numpy as np

from ghost_pipe.stages.camera_check import PLAUSIBLE_FOCAL_RATIO, describe_frames, unusable_frames


def _K(fx: float, fy: float | None = None, cx: float = 189.0, cy: float = 147.0) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fx if fy is None else fy, cy], [0.0, 0.0, 1.0]])


def test_a_runaway_focal_is_unusable_against_the_videos_own_not_a_field_of_view_band():
    """The demo model's case: 8,614 px at 378 px wide is a 2.5 deg field of view, inside a 2-175 deg band, but
    28x the video's own ~310 px; a focal 3x off is still the same camera; a NaN pose or principal point is not."""
    focals = [310.0, 305.0, 8614.0, 315.0, 930.0, 300.0, 100.0, 60.0]
    K = np.stack([_K(f) for f in focals])
    K[5, 0, 2] = np.nan
    poses = np.repeat(np.eye(4)[None], len(focals), axis=0)
    poses[1, 0, 3] = np.inf
    sizes = [(378, 294)] * len(focals)
    bad = unusable_frames(list(range(10, 18)), poses, K, sizes)
    fov = np.degrees(2 * np.arctan2(189.0, 8614.0))
    assert 2.0 < fov < 175.0                               # the old band passed it
    reference = float(np.median([f for f in focals]))    # fx and fy alike here
    assert sorted(bad) == [11, 12, 15, 17]
    assert bad[11] == "non-finite pose" and bad[15] == "non-finite cx"
    assert bad[12] == f"horizontal field of view {fov:.3g} deg (f = 8614 px at 378 px; the video's own {reference:.4g} px)"
    assert 930.0 / reference < PLAUSIBLE_FOCAL_RATIO and 100.0 / reference > 1 / PLAUSIBLE_FOCAL_RATIO
    assert 60.0 / reference < 1 / PLAUSIBLE_FOCAL_RATIO and bad[17].startswith("horizontal field of view")
    # Without intrinsics only the pose counts; a vertical focal alone can be the one off.
    assert unusable_frames(list(range(10, 18)), poses) == {11: "non-finite pose"}
    tall = np.stack([_K(310.0), _K(310.0, fy=5000.0), _K(312.0)])
    assert list(unusable_frames([0, 1, 2], poses[[0, 2, 3]], tall, sizes[:3])) == [1]
    assert unusable_frames([0, 1, 2], poses[[0, 2, 3]], tall, sizes[:3])[1].startswith("vertical field of view")
    assert describe_frames([146, 148, 149, 150]) == "146, 148-150"
