"""Binary little-endian PLY for clouds and meshes, as MeshLab, CloudCompare, Open3D and Blender read them.

Clouds: float32 x y z, uchar red green blue, float32 `scalar_confidence` (CloudCompare shows `scalar_*`
properties as scalar fields). Meshes: the same vertex layout (confidence optional, normals optional) and
`list uchar int vertex_indices` faces, MeshLab's own choice (it chokes on `list uint` counts).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ghost_pipe.io.atomic import commit_file


def _vertex_dtype(normals: bool, confidence: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if confidence:
        fields.append(("scalar_confidence", "<f4"))
    return np.dtype(fields)


_PLY_NAMES = {"<f4": "float", "u1": "uchar", "<i4": "int"}


def _header(vertex: np.dtype, n_vertices: int, n_faces: int | None, comments: list[str]) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0"]
    lines += [f"comment {c}" for c in comments]
    lines.append(f"element vertex {n_vertices}")
    for name in vertex.names:
        lines.append(f"property {_PLY_NAMES[vertex.fields[name][0].str.replace('|', '')]} {name}")
    if n_faces is not None:
        lines.append(f"element face {n_faces}")
        lines.append("property list uchar int vertex_indices")
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _vertices(xyz: np.ndarray, rgb: np.ndarray, confidence: np.ndarray | None, normals: np.ndarray | None) -> np.ndarray:
    xyz = np.asarray(xyz)
    n = len(xyz)
    if xyz.shape != (n, 3) or np.asarray(rgb).shape != (n, 3):
        raise ValueError(f"xyz {xyz.shape} and rgb {np.asarray(rgb).shape} must both be N x 3")
    if np.asarray(rgb).dtype != np.uint8:
        raise ValueError("rgb must be uint8")
    data = np.empty(n, dtype=_vertex_dtype(normals is not None, confidence is not None))
    data["x"], data["y"], data["z"] = (xyz[:, i].astype(np.float32) for i in range(3))
    if normals is not None:
        data["nx"], data["ny"], data["nz"] = (np.asarray(normals)[:, i].astype(np.float32) for i in range(3))
    data["red"], data["green"], data["blue"] = (np.asarray(rgb)[:, i] for i in range(3))
    if confidence is not None:
        data["scalar_confidence"] = np.asarray(confidence, dtype=np.float32).reshape(n)
    return data


def _write(path: Path, header: bytes, blocks: list[np.ndarray]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as handle:
        handle.write(header)
        for block in blocks:
            handle.write(block.tobytes())
    commit_file(tmp, path)


def write_point_cloud(path: str | Path, xyz: np.ndarray, rgb: np.ndarray, confidence: np.ndarray | None = None,
                      comments: list[str] | None = None) -> None:
    """N points: xyz (any float, stored float32), rgb uint8 N x 3, confidence N (stored float32)."""
    data = _vertices(xyz, rgb, confidence, None)
    _write(Path(path), _header(data.dtype, len(data), None, comments or []), [data])


def write_mesh(path: str | Path, vertices: np.ndarray, rgb: np.ndarray, faces: np.ndarray,
               normals: np.ndarray | None = None, confidence: np.ndarray | None = None,
               comments: list[str] | None = None) -> None:
    """A triangle mesh: vertices N x 3, rgb uint8 N x 3, faces M x 3 (int indices into the vertices)."""
    data = _vertices(vertices, rgb, confidence, normals)
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be M x 3, got {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(data)):
        raise ValueError("face indices out of range")
    face_rec = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    face_rec["n"] = 3
    face_rec["i"] = faces.astype(np.int32)
    _write(Path(path), _header(data.dtype, len(data), len(faces), comments or []), [data, face_rec])


def read_ply_header(path: str | Path) -> list[str]:
    """The header lines of a PLY file (for checks and tests)."""
    lines = []
    with open(path, "rb") as handle:
        while True:
            line = handle.readline()
            if not line:
                raise ValueError(f"{path}: no end_header")
            text = line.decode("ascii").rstrip("\n")
            lines.append(text)
            if text == "end_header":
                return lines
