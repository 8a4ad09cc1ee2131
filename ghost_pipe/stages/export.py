"""Export a finished run for other tools. Reads only the run folder.

    ply         fused cloud, mesh, camera centres (Open3D, MeshLab, CloudCompare, plyfile)
    colmap      sparse model in binary and text (sparse/0/*.bin and *.txt) + images; points3D is the fused
                cloud voxel-downsampled to at most `max_points` (tracks empty: no 2D-3D correspondences)
    nerfstudio  transforms.json (OpenGL camera axes, applied_transform, strict JSON) + images + sparse_pc.ply
    tum         trajectory.txt, one `timestamp tx ty tz qx qy qz qw` line per frame (camera-to-world), for evo
    glb         the mesh decimated to at most `max_faces` triangles as binary glTF, +Y up (browser viewers,
                Blender, Open3D)

Non-finite cameras are refused with the first bad frame named, never written; a format whose input a stage
has not produced yet (no fused cloud, no mesh) is refused with the stage to run."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ghost_pipe.io.gltf import write_glb as write_gltf
from ghost_pipe.io.colmap import write_colmap_binary, write_colmap_cameras_text, write_colmap_text
from ghost_pipe.io.nerfstudio import write_transforms
from ghost_pipe.io.ply import write_point_cloud
from ghost_pipe.stages.context import StageError
from ghost_pipe.io.run_folder import EXPORT_DIR, FUSED_PLY, MESH_PLY, PARTS_DIR, manifest_file
from ghost_pipe.stages import refine_outputs
from ghost_pipe.stages.stream_outputs import image_paths, read_stream_table

FORMATS = ("ply", "colmap", "nerfstudio", "tum", "glb")
MAX_POINTS = 200_000      # COLMAP points3D: a cloud size that COLMAP's GUI and text readers handle quickly
MAX_FACES = 300_000       # GLB: a mesh a browser viewer opens in a second or two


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


def _first_bad_frame(frames: list[int], *arrays: np.ndarray) -> int | None:
    bad = ~np.all([np.isfinite(a.reshape(len(frames), -1)).all(axis=1) for a in arrays], axis=0)
    return frames[int(np.argmax(bad))] if bad.any() else None


def run_export(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None,
               max_points: int = MAX_POINTS, max_faces: int = MAX_FACES) -> Path:
    run_dir = Path(run_dir)
    if fmt not in FORMATS:
        raise StageError(f"unknown export format {fmt!r}; known: {', '.join(FORMATS)}")
    if not (run_dir / PARTS_DIR).is_dir() or not (run_dir / manifest_file("stream")).is_file():
        raise StageError(f"{run_dir}: the stream stage has not finished; nothing to export yet")
    needs = {"ply": (FUSED_PLY, "fuse"), "glb": (MESH_PLY, "mesh")}.get(fmt)
    if needs and not (run_dir / needs[0]).is_file():
        raise StageError(f"{run_dir}: no {needs[0]} to export as {fmt}: run the {needs[1]} stage first "
                         f"(ghost-pipe run JOB_FILE, or resume the job)")
    out = Path(out_dir) if out_dir else run_dir / EXPORT_DIR / fmt
    out.mkdir(parents=True, exist_ok=True)
    table = read_stream_table(run_dir)
    frames = image_paths(run_dir)
    idx = table.column("frame_index").to_pylist()
    # The refine stage's cameras when it corrected the run (refine_outputs.py), else the stream's.
    refined = refine_outputs.load(run_dir) is not None
    cam_from_world, world_from_cam = refine_outputs.cameras(run_dir, table)
    K = np.zeros((len(idx), 3, 3))
    K[:, 0, 0] = table.column("fx_px").to_numpy()
    K[:, 1, 1] = table.column("fy_px").to_numpy()
    K[:, 0, 2] = table.column("cx_px").to_numpy()
    K[:, 1, 2] = table.column("cy_px").to_numpy()
    K[:, 2, 2] = 1.0
    widths = table.column("width_px").to_pylist()
    heights = table.column("height_px").to_pylist()
    K_src = np.zeros_like(K)
    for col, (r, c) in (("fx_src_px", (0, 0)), ("fy_src_px", (1, 1)), ("cx_src_px", (0, 2)), ("cy_src_px", (1, 2))):
        K_src[:, r, c] = table.column(col).to_numpy()
    K_src[:, 2, 2] = 1.0
    src_sizes = list(zip(table.column("src_width_px").to_pylist(), table.column("src_height_px").to_pylist()))
    written = {"ply": (world_from_cam,), "tum": (world_from_cam,), "glb": ()}.get(fmt, (world_from_cam, K))
    bad = _first_bad_frame(idx, *written) if written else None
    if bad is not None:
        raise StageError(f"{run_dir}: frame {bad} has a non-finite camera (pose or intrinsics); refusing to "
                         f"export {fmt} (the model's prediction for that frame is unusable)")
    cloud = _read_cloud(run_dir / FUSED_PLY) if fmt in ("ply", "colmap", "nerfstudio") else None
    if fmt == "ply":
        for name in (FUSED_PLY, MESH_PLY):
            if (run_dir / name).is_file():
                shutil.copyfile(run_dir / name, out / name)
        centres = world_from_cam[:, :3, 3]
        # Camera path coloured from blue (first frame) to red (last).
        ramp = np.linspace(0, 1, len(centres))[:, None]
        rgb = (np.hstack([ramp, np.zeros_like(ramp), 1 - ramp]) * 255).astype(np.uint8)
        write_point_cloud(out / "cameras.ply", centres, rgb, np.asarray(idx, np.float32),
                          comments=["ghost-pipe camera centres; scalar_confidence holds the frame index"])
    elif fmt == "colmap":
        names = _copy_images(run_dir, [frames[i] for i in idx], out / "images")
        if refined:
            import torch
            from ghost_pipe.model.pose_encoding import rotation_to_quat
            xyzw = rotation_to_quat(torch.from_numpy(cam_from_world[:, :3, :3].copy())).numpy()
            quats, trans = xyzw[:, [3, 0, 1, 2]], cam_from_world[:, :3, 3]
        else:
            quats = np.stack([table.column(f"cam_from_world_{c}").to_numpy() for c in ("qw", "qx", "qy", "qz")], axis=1)
            trans = np.stack([table.column(f"cam_from_world_{c}").to_numpy() for c in ("tx", "ty", "tz")], axis=1)
        sparse = cloud if cloud is None else downsample_cloud(*cloud, max_points)
        for writer in (write_colmap_binary, write_colmap_text):
            writer(out / "sparse" / "0", names, widths, heights, K, quats, trans,
                   *(sparse if sparse is not None else (None, None)))
        # The same cameras at the source frames' resolution, for the original video frames (same poses).
        write_colmap_cameras_text(out / "source_cameras.txt", [w for w, _ in src_sizes], [h for _, h in src_sizes],
                                  K_src, comment="cameras.txt of the model at the SOURCE resolution: use with the "
                                                 "original frames and sparse/0/images.txt")
    elif fmt == "tum":
        write_tum(out / "trajectory.txt", _timestamps(run_dir, table), world_from_cam)
    elif fmt == "glb":
        write_glb(run_dir / MESH_PLY, out / "mesh.glb", max_faces)
    else:
        names = _copy_images(run_dir, [frames[i] for i in idx], out / "images")
        ply_name = None
        if (run_dir / FUSED_PLY).is_file():
            shutil.copyfile(run_dir / FUSED_PLY, out / "sparse_pc.ply")
            ply_name = "sparse_pc.ply"
        write_transforms(out / "transforms.json", [f"images/{n}" for n in names], widths, heights, K,
                         world_from_cam, ply_name, source=(K_src, src_sizes))
    return out


def _timestamps(run_dir: Path, table) -> np.ndarray:
    """Seconds per frame: the container time where the input has one, else the frame index (images)."""
    stamps = table.column("timestamp_s").to_pylist()
    idx = table.column("frame_index").to_pylist()
    return np.asarray([s if s is not None else float(i) for s, i in zip(stamps, idx)], dtype=np.float64)


def write_tum(path: Path, timestamps: np.ndarray, world_from_cam: np.ndarray) -> None:
    """TUM RGB-D trajectory format: `timestamp tx ty tz qx qy qz qw`, the camera's pose in the world."""
    import torch

    from ghost_pipe.io.atomic import write_text_atomic
    from ghost_pipe.model.pose_encoding import rotation_to_quat
    quats = rotation_to_quat(torch.from_numpy(world_from_cam[:, :3, :3].copy())).numpy()   # x, y, z, w
    lines = ["# ghost-pipe trajectory (TUM format): timestamp tx ty tz qx qy qz qw; camera-to-world, "
             "world = first frame's camera (OpenCV axes), normalised units"]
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
