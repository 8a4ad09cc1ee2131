"""Camera geometry shared by the readers, the generator's writer and the evaluation.

Conventions (DESIGN.md): poses are camera-from-world 4 x 4 in OpenCV axes; pixel (u, v) = (column, row)
has its centre at integer coordinates, so X_c = ((u - cx) z / fx, (v - cy) z / fy, z) (EVALUATION.md section 3).
"""

from __future__ import annotations

import numpy as np

# Right-multiplying a camera-to-world pose by this flips its camera y and z axes: OpenGL -> OpenCV.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4 x 4 transform (exact, via the transpose of the rotation)."""
    rotation, translation = pose[:3, :3], pose[:3, 3]
    inverse = np.eye(4)
    inverse[:3, :3] = rotation.T
    inverse[:3, 3] = -rotation.T @ translation
    return inverse


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to points of shape (..., 3)."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def depth_to_camera_points(depth: np.ndarray, intrinsic: np.ndarray) -> np.ndarray:
    """Back-project an H x W depth map to an H x W x 3 point map in the camera frame."""
    height, width = depth.shape
    u = np.arange(width, dtype=np.float64)[None, :]
    v = np.arange(height, dtype=np.float64)[:, None]
    z = depth.astype(np.float64)
    x = (u - intrinsic[0, 2]) * z / intrinsic[0, 0]
    y = (v - intrinsic[1, 2]) * z / intrinsic[1, 1]
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def quaternion_to_rotation(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Rotation matrix of a Hamilton unit quaternion (TUM order x, y, z, w); normalises first."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not norm > 0:
        raise ValueError("zero quaternion")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
