"""Bring a frame and its ground truth to the model resolution exactly as the evaluators do.

EVALUATION.md section 4 (the `_crop_resize_if_necessary` routine of the mv_recon loaders):
  1. crop symmetrically around the (rounded) principal point to the largest window it allows;
  2. resize by s = max(W_out / W, H_out / H) + 1e-8 to floor(W s) x floor(H s): Lanczos for colour when
     shrinking (bicubic when enlarging), nearest neighbour for depth;
  3. crop the centre W_out x H_out.
The intrinsics follow each step in the pixel-centre-at-integer convention; scaling is done on
pixel-corner coordinates (c + 0.5) and the half-pixel margin left by the floor is split evenly, which
is what yields the section-3 numbers (7-Scenes at 518 x 392: f = 428.750, c = (258.908, 195.908)).
OpenCV's Lanczos kernel is not PIL's, so colour differs by a few grey levels; depth and intrinsics,
which define the GT geometry, are exact.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from ghost_pipe.datasets.frame import Frame


def source_to_model(img_w: int, img_h: int, intrinsic: np.ndarray | None, width: int, height: int
                    ) -> tuple[float, float, float]:
    """The pixel map of `crop_resize_frame` (pixel centres at integers): u_model = s u_src + ox, v_model =
    s v_src + oy, as (s, ox, oy). `intrinsic` None: the dummy intrinsics of frames without any."""
    cx, cy = (np.round(intrinsic[:2, 2]).astype(int) if intrinsic is not None
              else np.round([(img_w - 1) / 2, (img_h - 1) / 2]).astype(int))
    half_w, half_h = min(cx, img_w - cx), min(cy, img_h - cy)
    left1, top1 = cx - half_w, cy - half_h
    crop_w, crop_h = 2 * half_w, 2 * half_h
    scale = max(width / crop_w, height / crop_h) + 1e-8
    out_w, out_h = int(np.floor(crop_w * scale)), int(np.floor(crop_h * scale))
    margin_x, margin_y = crop_w * scale - out_w, crop_h * scale - out_h
    left2, top2 = np.round(0.5 * np.array([out_w - width, out_h - height])).astype(int)
    ox = (0.5 - left1) * scale - 0.5 - 0.5 * margin_x - left2
    oy = (0.5 - top1) * scale - 0.5 - 0.5 * margin_y - top2
    return float(scale), float(ox), float(oy)


def crop_resize_frame(frame: Frame, width: int = 518, height: int = 392) -> Frame:
    """A copy of `frame` at width x height with depth and intrinsics transformed to match."""
    if frame.intrinsic is None:
        # GHOST's Long3D path: dummy intrinsics with f = max(h, w) and the principal point at the centre.
        h, w = frame.rgb.shape[:2]
        intrinsic = np.array([[max(h, w), 0.0, (w - 1) / 2], [0.0, max(h, w), (h - 1) / 2], [0.0, 0.0, 1.0]])
        has_intrinsic = False
    else:
        intrinsic = frame.intrinsic.astype(np.float64).copy()
        has_intrinsic = True
    rgb, depth = frame.rgb, frame.depth

    # 1. Symmetric crop around the principal point.
    img_h, img_w = rgb.shape[:2]
    cx, cy = np.round(intrinsic[:2, 2]).astype(int)
    half_w, half_h = min(cx, img_w - cx), min(cy, img_h - cy)
    left, top = cx - half_w, cy - half_h
    rgb, depth, intrinsic = _crop(rgb, depth, intrinsic, left, top, 2 * half_w, 2 * half_h)

    # 2. Resize so that the image covers the target.
    img_h, img_w = rgb.shape[:2]
    scale = max(width / img_w, height / img_h) + 1e-8
    out_w, out_h = int(np.floor(img_w * scale)), int(np.floor(img_h * scale))
    color_filter = cv2.INTER_LANCZOS4 if scale < 1 else cv2.INTER_CUBIC
    rgb = cv2.resize(rgb, (out_w, out_h), interpolation=color_filter)
    if depth is not None:
        depth = cv2.resize(depth, (out_w, out_h), interpolation=cv2.INTER_NEAREST)
    margin = np.array([img_w * scale - out_w, img_h * scale - out_h])
    intrinsic = intrinsic.copy()
    intrinsic[:2, :2] *= scale
    intrinsic[:2, 2] = (intrinsic[:2, 2] + 0.5) * scale - 0.5 - 0.5 * margin

    # 3. Central crop to the target; the crop box is the rounded shift of the principal point.
    left, top = np.round(0.5 * np.array([out_w - width, out_h - height])).astype(int)
    rgb, depth, intrinsic = _crop(rgb, depth, intrinsic, left, top, width, height)
    return dataclasses.replace(
        frame, rgb=np.ascontiguousarray(rgb), depth=None if depth is None else np.ascontiguousarray(depth),
        intrinsic=intrinsic if has_intrinsic else None,
    )


def _crop(
    rgb: np.ndarray, depth: np.ndarray | None, intrinsic: np.ndarray, left: int, top: int, width: int, height: int
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    intrinsic = intrinsic.copy()
    intrinsic[0, 2] -= left
    intrinsic[1, 2] -= top
    rgb = rgb[top : top + height, left : left + width]
    if depth is not None:
        depth = depth[top : top + height, left : left + width]
    return rgb, depth, intrinsic
