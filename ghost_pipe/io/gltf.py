"""Binary glTF 2.0 (.glb) of a triangle mesh, written here rather than by Open3D: Open3D 0.20 embeds the
buffer as base64 in the JSON (no binary chunk), which its own reader then refuses ("Buffer view ... is out
of range"), and it keeps the input's axes.

glTF's axes are +Y up, +Z towards the viewer, right-handed, metres by convention (spec section 3.4). The
pipeline's world is the first camera's OpenCV frame (+X right, +Y down, +Z forward), so the vertices are
turned half a turn about X, (x, y, z) -> (x, -y, -z): a rotation (determinant +1), so the triangles keep
their winding and their outward normals. The file: a 12-byte header, a JSON chunk, a BIN chunk with
positions, normals and colours (float32) and the indices (uint32), each 4-byte aligned (spec section 4.4).

The mesh names a material: without one the spec's default applies (metallicFactor 1, section 3.9.6), a
bare metal that shows black in a viewer without an environment map (three.js's GLTFLoader with lights only).
Its colours are the images' own, light already in them, so the material is unlit (KHR_materials_unlit:
three.js, model-viewer, Blender, Babylon), with a rough non-metal as the fallback a viewer without the
extension draws; single-sided, so a room seen from outside shows its inside, as the cameras saw it.
Vertex colours are stored linear, as COLOR_0 is defined (spec 3.7.2.1, a linear multiplier); the pipeline's
are the images' sRGB values, which a viewer would otherwise show washed out (sRGB 0.5 displayed as 0.74).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from ghost_pipe.io.atomic import write_bytes_atomic

OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UNSIGNED_INT = 5126, 5125
_TRIANGLES = 4


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear light (IEC 61966-2-1's decoding, which viewers invert on
    display)."""
    c = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _pad(blob: bytes, fill: bytes) -> bytes:
    return blob + fill * (-len(blob) % 4)


def glb_bytes(vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None = None,
              colors: np.ndarray | None = None, *, opencv_axes: bool = True, generator: str = "ghost-pipe") -> bytes:
    """The .glb file of one mesh. vertices [V, 3], triangles [F, 3] (vertex indices), normals [V, 3] and
    colors [V, 3] in [0, 1] optional, sRGB-encoded as images are (stored linear); opencv_axes: convert from
    the pipeline's OpenCV axes to glTF's."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise ValueError("a glTF mesh needs at least one vertex and one triangle")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"triangle indices outside 0..{len(v) - 1}")
    turn = OPENCV_TO_GLTF if opencv_axes else np.eye(3)
    attributes = {"POSITION": (v @ turn.T).astype(np.float32)}
    if normals is not None and len(normals) == len(v):
        attributes["NORMAL"] = (np.asarray(normals, dtype=np.float64) @ turn.T).astype(np.float32)
    if colors is not None and len(colors) == len(v):
        attributes["COLOR_0"] = srgb_to_linear(colors).astype(np.float32)
    indices = f.astype(np.uint32).reshape(-1)

    blob, views, accessors, names = b"", [], [], {}
    for name, data in attributes.items():
        raw = np.ascontiguousarray(data).tobytes()
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(raw), "target": _ARRAY_BUFFER})
        accessor = {"bufferView": len(views) - 1, "componentType": _FLOAT, "count": len(data), "type": "VEC3"}
        if name == "POSITION":               # required for POSITION (spec 5.1.1)
            accessor["min"] = [float(x) for x in data.min(axis=0)]
            accessor["max"] = [float(x) for x in data.max(axis=0)]
        accessors.append(accessor)
        names[name] = len(accessors) - 1
        blob = _pad(blob + raw, b"\0")
    raw = indices.tobytes()
    views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(raw), "target": _ELEMENT_ARRAY_BUFFER})
    accessors.append({"bufferView": len(views) - 1, "componentType": _UNSIGNED_INT, "count": len(indices),
                      "type": "SCALAR", "min": [int(indices.min())], "max": [int(indices.max())]})
    blob = _pad(blob + raw, b"\0")
    doc = {
        "asset": {"version": "2.0", "generator": generator},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": names, "indices": len(accessors) - 1, "mode": _TRIANGLES,
                                    "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0},
                       "extensions": {"KHR_materials_unlit": {}}}],
        "extensionsUsed": ["KHR_materials_unlit"],
        "buffers": [{"byteLength": len(blob)}], "bufferViews": views, "accessors": accessors,
    }
    text = _pad(json.dumps(doc, separators=(",", ":")).encode("utf-8"), b" ")
    total = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total),
                     struct.pack("<I4s", len(text), b"JSON"), text,
                     struct.pack("<I4s", len(blob), b"BIN\0"), blob])


def write_glb(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None = None,
              colors: np.ndarray | None = None, *, opencv_axes: bool = True) -> None:
    """glb_bytes written atomically (a crash never leaves half a file under the name)."""
    write_bytes_atomic(Path(path), glb_bytes(vertices, triangles, normals, colors, opencv_axes=opencv_axes))
