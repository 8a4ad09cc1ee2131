"""The export formats' writers, one per record of stages/export_formats.py. Each is handed the run's usable
frames (`ExportSource`, made by stages/export.py after the unusable cameras are left out) and the output
folder, and reads only the run folder.

    ply         fused cloud, mesh, camera centres (Open3D, MeshLab, CloudCompare, plyfile)
    colmap      sparse model in binary and text (sparse/0/*.bin and *.txt) + images/, at the source resolution
                (the input's frames under their own names, stages/source_frames.py) or the model's (the decoded
                frames); points3D is the fused cloud voxel-downsampled to at most `max_points` (tracks empty:
                no 2D-3D correspondences)
    nerfstudio  transforms.json (OpenGL camera axes, applied_transform, strict JSON) + images + sparse_pc.ply
    tum         trajectory.txt, one `timestamp tx ty tz qx qy qz qw` line per frame (camera-to-world), for evo
    glb         the mesh decimated to at most `max_faces` triangles as binary glTF, +Y up (browser viewers,
                Blender, Open3D)
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ghost_pipe.io.atomic import commit_dir, tmp_name
from ghost_pipe.io.colmap import write_colmap_binary, write_colmap_text
from ghost_pipe.io.gltf import write_glb as write_gltf
from ghost_pipe.io.nerfstudio import write_transforms
from ghost_pipe.io.ply import write_point_cloud
from ghost_pipe.io.run_folder import FUSED_PLY, MESH_PLY
from ghost_pipe.stages.context import StageError

if TYPE_CHECKING:
    import pyarrow as pa


@dataclass(frozen=True)
class ExportSource:
    """What a writer is given: the run folder and its usable frames in frame order, each with its camera at
    the model's resolution and at the source frames' (the same pose), and the formats' size limits."""

    run_dir: Path
    table: pa.Table                  # the stream table's rows of these frames
    frame_indices: list[int]
    images: list[str]                # each frame's image, relative to the run folder
    refined: bool                    # the cameras are the refine stage's, not the table's columns
    cam_from_world: np.ndarray       # [n, 4, 4]
    world_from_cam: np.ndarray       # [n, 4, 4]
    K: np.ndarray                    # [n, 3, 3] at the model's resolution: known or predicted (stages/intrinsics.py)
    sizes: list[tuple[int, int]]     # width, height at the model's resolution
    K_src: np.ndarray                # [n, 3, 3] at the source frames' resolution
    src_sizes: list[tuple[int, int]]
    max_points: int
    max_faces: int
    resolution: str | None = None    # the images' and cameras': "source" or "model" (export_formats.resolutions)


def _read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    if not path.is_file():
        return None
    import open3d as o3d
    cloud = o3d.t.io.read_point_cloud(str(path))
    xyz = cloud.point.positions.numpy()
    rgb = cloud.point.colors.numpy() if "colors" in cloud.point else np.full_like(xyz, 128, dtype=np.uint8)
    return xyz, rgb.astype(np.uint8)


def _copy_images(run_dir: Path, image_paths: list[str], dest: Path) -> list[str]:
    dest.mkdir(parents=True, exist_ok=True)
    names = []
    for rel in image_paths:
        src = run_dir / rel
        shutil.copyfile(src, dest / src.name)
        names.append(src.name)
    return names


def _fresh_folder(dest: Path, fill: Callable[[Path], list[str]]) -> list[str]:
    """`fill` run on an empty folder that then replaces `dest`: it holds exactly the files written this time
    (none of an earlier export's at another resolution or with other frames), and a failed fill leaves the
    earlier folder as it was."""
    tmp = tmp_name(dest)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        names = fill(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    commit_dir(tmp, dest, durable=False)
    return names


def downsample_cloud(xyz: np.ndarray, rgb: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """At most `max_points` points: the voxel means over the smallest power-of-two multiple of the cloud's
    extent / 1024 that leaves few enough voxels (deterministic, keeps the cloud's shape, not a random draw)."""
    if len(xyz) <= max_points:
        return xyz, rgb
    extent = float(np.max(xyz.max(0) - xyz.min(0))) or 1.0
    voxel = extent / 1024
    while True:
        keys = np.floor((xyz - xyz.min(0)) / voxel).astype(np.int64)
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
        if len(uniq) <= max_points:
            break
        voxel *= 2
    inverse = inverse.reshape(-1)
    count = np.bincount(inverse).astype(np.float64)[:, None]
    mean_xyz = np.stack([np.bincount(inverse, weights=xyz[:, j]) for j in range(3)], axis=1) / count
    mean_rgb = np.stack([np.bincount(inverse, weights=rgb[:, j].astype(np.float64)) for j in range(3)], axis=1) / count
    return mean_xyz, np.round(mean_rgb).astype(np.uint8)


def export_ply(source: ExportSource, out: Path) -> None:
    for name in (FUSED_PLY, MESH_PLY):
        if (source.run_dir / name).is_file():
            shutil.copyfile(source.run_dir / name, out / name)
    centres = source.world_from_cam[:, :3, 3]
    # Camera path coloured from blue (first frame) to red (last).
    ramp = np.linspace(0, 1, len(centres))[:, None]
    rgb = (np.hstack([ramp, np.zeros_like(ramp), 1 - ramp]) * 255).astype(np.uint8)
    write_point_cloud(out / "cameras.ply", centres, rgb, np.asarray(source.frame_indices, np.float32),
                      comments=["ghost-pipe camera centres; scalar_confidence holds the frame index"])


def export_colmap(source: ExportSource, out: Path) -> None:
    if source.resolution == "model":
        names = _fresh_folder(out / "images", lambda dest: _copy_images(source.run_dir, source.images, dest))
        K, sizes = source.K, source.sizes
    else:
        from ghost_pipe.stages.source_frames import write_source_frames
        names = _fresh_folder(out / "images",
                              lambda dest: write_source_frames(source.run_dir, source.frame_indices, dest))
        K, sizes = source.K_src, source.src_sizes
    if source.refined:
        import torch
        from ghost_pipe.model.pose_encoding import rotation_to_quat
        xyzw = rotation_to_quat(torch.from_numpy(source.cam_from_world[:, :3, :3].copy())).numpy()
        quats, trans = xyzw[:, [3, 0, 1, 2]], source.cam_from_world[:, :3, 3]
    else:
        # The table's own quaternions, as the stream wrote them (not re-derived from the matrices).
        table = source.table
        quats = np.stack([table.column(f"cam_from_world_{c}").to_numpy() for c in ("qw", "qx", "qy", "qz")], axis=1)
        trans = np.stack([table.column(f"cam_from_world_{c}").to_numpy() for c in ("tx", "ty", "tz")], axis=1)
    cloud = _read_cloud(source.run_dir / FUSED_PLY)
    sparse = cloud if cloud is None else downsample_cloud(*cloud, source.max_points)
    widths, heights = [w for w, _ in sizes], [h for _, h in sizes]
    for writer in (write_colmap_binary, write_colmap_text):
        writer(out / "sparse" / "0", names, widths, heights, K, quats, trans,
               *(sparse if sparse is not None else (None, None)))
    # Earlier exports wrote the source-resolution cameras apart, beside a model-resolution model; now the
    # model is at the resolution of its images, and a stale file would describe other cameras.
    (out / "source_cameras.txt").unlink(missing_ok=True)


def export_nerfstudio(source: ExportSource, out: Path) -> None:
    """transforms.json + images/ at the source resolution (the default, as COLMAP's: the input's own frames
    under their own names and the camera taken back through the crop and resize), or the model's (the
    decoded frames, with the source camera in source_* keys nerfstudio ignores)."""
    if source.resolution == "model":
        names = _copy_images(source.run_dir, source.images, out / "images")
        K, sizes, extra = source.K, source.sizes, (source.K_src, source.src_sizes)
    else:
        from ghost_pipe.stages.source_frames import write_source_frames
        names = _fresh_folder(out / "images",
                              lambda dest: write_source_frames(source.run_dir, source.frame_indices, dest))
        K, sizes, extra = source.K_src, source.src_sizes, None
    ply_name = None
    if (source.run_dir / FUSED_PLY).is_file():
        shutil.copyfile(source.run_dir / FUSED_PLY, out / "sparse_pc.ply")
        ply_name = "sparse_pc.ply"
    write_transforms(out / "transforms.json", [f"images/{n}" for n in names], [w for w, _ in sizes],
                     [h for _, h in sizes], K, source.world_from_cam, ply_name, source=extra)


def export_tum(source: ExportSource, out: Path) -> None:
    units = (source.table.schema.metadata or {}).get(b"scale_units", b"").decode()
    write_tum(out / "trajectory.txt", _timestamps(source.table), source.world_from_cam, units)


def export_glb(source: ExportSource, out: Path) -> None:
    write_glb(source.run_dir / MESH_PLY, out / "mesh.glb", source.max_faces)


def _timestamps(table) -> np.ndarray:
    """Seconds per frame: the container time where the input has one, else the frame index (images)."""
    stamps = table.column("timestamp_s").to_pylist()
    idx = table.column("frame_index").to_pylist()
    return np.asarray([s if s is not None else float(i) for s, i in zip(stamps, idx)], dtype=np.float64)


def write_tum(path: Path, timestamps: np.ndarray, world_from_cam: np.ndarray, units: str = "normalised") -> None:
    """TUM RGB-D trajectory format: `timestamp tx ty tz qx qy qz qw`, the camera's pose in the world, in
    `units` (the stream table's scale_units: the model's normalised units, or metres for the oracle)."""
    import torch

    from ghost_pipe.io.atomic import write_text_atomic
    from ghost_pipe.model.pose_encoding import rotation_to_quat
    quats = rotation_to_quat(torch.from_numpy(world_from_cam[:, :3, :3].copy())).numpy()   # x, y, z, w
    lines = ["# ghost-pipe trajectory (TUM format): timestamp tx ty tz qx qy qz qw; camera-to-world, "
             f"world = first frame's camera (OpenCV axes), {'metres' if units == 'metres' else 'normalised units'}"]
    for t, pose, q in zip(timestamps, world_from_cam, quats):
        lines.append(" ".join(repr(float(v)) for v in (t, *pose[:3, 3], *q)))
    write_text_atomic(path, "\n".join(lines) + "\n", durable=False)


def write_glb(mesh_path: Path, out_path: Path, max_faces: int) -> None:
    """The mesh decimated (quadric error) to at most `max_faces` triangles, as binary glTF in glTF's axes
    (+Y up: io/gltf.py), with its vertex colours and normals."""
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    if len(mesh.triangles) == 0:
        raise StageError(f"{mesh_path}: the mesh is empty; nothing to export as glb")
    if len(mesh.triangles) > max_faces:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=max_faces)
    mesh.remove_unreferenced_vertices()           # decimation leaves the vertices it merged away
    mesh.compute_vertex_normals()
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    write_gltf(out_path, np.asarray(mesh.vertices), np.asarray(mesh.triangles), np.asarray(mesh.vertex_normals),
               colors, opencv_axes=True)
