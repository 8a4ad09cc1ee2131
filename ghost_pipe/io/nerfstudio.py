"""nerfstudio `transforms.json` (docs.nerf.studio, data conventions).

`transform_matrix` is camera-to-world in OpenGL camera axes (x right, y up, z back): our world_from_cam
(OpenCV axes) times diag(1, -1, -1, 1). Intrinsics per frame (and their median at the top level, which
nerfstudio uses where a frame has none); nerfstudio, like COLMAP, puts pixel centres at +0.5.
`applied_transform` (3 x 4) is the identity: the poses are in our world frame as they are, with no world
re-orientation of the kind nerfstudio's COLMAP converter records there. Strict JSON: a NaN or an infinity
is an error, never written as `NaN` / `Infinity` (which strict parsers refuse).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ghost_pipe.io.atomic import write_text_atomic

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def write_transforms(path: str | Path, names: list[str], widths: list[int], heights: list[int],
                     intrinsics: np.ndarray, world_from_cam: np.ndarray, ply_file: str | None = None,
                     source: tuple[np.ndarray, list[tuple[int, int]]] | None = None) -> None:
    """source: (intrinsics N x 3 x 3, [(width, height)]) at the source frames' resolution, written per frame as
    source_fl_x / source_fl_y / source_cx / source_cy / source_w / source_h (extra keys nerfstudio ignores)."""
    median = np.median(intrinsics, axis=0)
    data: dict = {
        "camera_model": "OPENCV",
        "fl_x": float(median[0, 0]), "fl_y": float(median[1, 1]),
        "cx": float(median[0, 2] + 0.5), "cy": float(median[1, 2] + 0.5),
        "w": int(widths[0]), "h": int(heights[0]), "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "applied_transform": np.eye(4)[:3].tolist(),
        "frames": [],
    }
    for i, name in enumerate(names):
        K = intrinsics[i]
        data["frames"].append({
            "file_path": name,
            "transform_matrix": (world_from_cam[i] @ OPENCV_TO_OPENGL).tolist(),
            "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2] + 0.5), "cy": float(K[1, 2] + 0.5),
            "w": int(widths[i]), "h": int(heights[i]), "colmap_im_id": i + 1,
        })
        if source is not None:
            Ks, (sw, sh) = source[0][i], source[1][i]
            data["frames"][-1].update(source_fl_x=float(Ks[0, 0]), source_fl_y=float(Ks[1, 1]),
                                      source_cx=float(Ks[0, 2] + 0.5), source_cy=float(Ks[1, 2] + 0.5),
                                      source_w=int(sw), source_h=int(sh))
    if ply_file:
        data["ply_file_path"] = ply_file
    write_text_atomic(path, json.dumps(data, indent=2, allow_nan=False) + "\n", durable=False)
