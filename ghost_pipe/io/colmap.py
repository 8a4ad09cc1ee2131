"""COLMAP sparse model, text format (`cameras.txt`, `images.txt`, `points3D.txt`; colmap doc/format.rst).

One PINHOLE camera per image (StreamVGGT predicts intrinsics per frame). Poses are world-to-camera with the
quaternion w first, as our `cam_from_world`. COLMAP puts the centre of the top-left pixel at (0.5, 0.5);
our intrinsics put it at (0, 0), so the principal point moves by half a pixel on the way out.
Points have no tracks (the model makes no 2D-3D correspondences); COLMAP and its readers accept that.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ghost_pipe.io.atomic import write_text_atomic


def write_colmap_text(out_dir: str | Path, names: list[str], widths: list[int], heights: list[int],
                      intrinsics: np.ndarray, quats_wxyz: np.ndarray, translations: np.ndarray,
                      points: np.ndarray | None = None, colors: np.ndarray | None = None) -> None:
    """intrinsics N x 3 x 3 (pixel centres at integers), quats N x 4 (w, x, y, z), translations N x 3."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = len(names)
    cams = ["# Camera list with one line of data per camera:",
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {n}"]
    imgs = ["# Image list with two lines of data per image:",
            "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
            "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {n}, mean observations per image: 0"]
    def num(x) -> str:
        return repr(float(x))   # shortest exact text of the float64

    for i in range(n):
        K = intrinsics[i]
        cams.append(f"{i + 1} PINHOLE {widths[i]} {heights[i]} {num(K[0, 0])} {num(K[1, 1])} "
                    f"{num(K[0, 2] + 0.5)} {num(K[1, 2] + 0.5)}")
        q, t = quats_wxyz[i], translations[i]
        imgs.append(f"{i + 1} {' '.join(num(v) for v in (*q, *t))} {i + 1} {names[i]}")
        imgs.append("")
    pts = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    if points is not None:
        pts.append(f"# Number of points: {len(points)}, mean track length: 0")
        rgb = colors if colors is not None else np.full((len(points), 3), 128, np.uint8)
        pts += [f"{j + 1} {p[0]:.7g} {p[1]:.7g} {p[2]:.7g} {c[0]} {c[1]} {c[2]} 0"
                for j, (p, c) in enumerate(zip(points, rgb))]
    write_text_atomic(out / "cameras.txt", "\n".join(cams) + "\n", durable=False)
    write_text_atomic(out / "images.txt", "\n".join(imgs) + "\n", durable=False)
    write_text_atomic(out / "points3D.txt", "\n".join(pts) + "\n", durable=False)
