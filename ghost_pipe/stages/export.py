"""Export a finished run for other tools. Reads only the run folder.

    ply         fused cloud, mesh, camera centres (Open3D, MeshLab, CloudCompare, plyfile)
    colmap      sparse model in binary and text (sparse/0/*.bin and *.txt) + images; points3D is the fused
                cloud voxel-downsampled to at most `max_points` (tracks empty: no 2D-3D correspondences)
    nerfstudio  transforms.json (OpenGL camera axes, applied_transform, strict JSON) + images + sparse_pc.ply
    tum         trajectory.txt, one `timestamp tx ty tz qx qy qz qw` line per frame (camera-to-world), for evo
    glb         the mesh decimated to at most `max_faces` triangles as binary glTF, +Y up (browser viewers,
                Blender, Open3D)

A frame whose camera no tool can use (a non-finite pose; for the formats that carry intrinsics, a non-finite
focal length or principal point, or a field of view outside MIN_FOV_DEG..MAX_FOV_DEG: the model's
prediction collapsing) is left out of every file of the export, named with its reason in
`skipped_frames.txt` and in the returned summary; `strict` refuses the export instead, and an export with no
usable frame at all is refused. A format whose input a stage has not produced yet (no fused cloud, no mesh)
is refused with the stage to run."""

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


# A camera's plausible horizontal and vertical field of view. 2 deg is narrower than a 600 mm lens on full
# frame (3.4 deg); the demo model's collapsing predictions reach fx = 1e4-2e5 px at 126 px wide (0.07-0.7 deg).
MIN_FOV_DEG, MAX_FOV_DEG = 2.0, 175.0
SKIPPED_FILE = "skipped_frames.txt"
# The formats whose files carry intrinsics as well as poses; glb carries neither.
CAMERA_FORMATS = {"ply": False, "tum": False, "colmap": True, "nerfstudio": True}


def unusable_frames(frames: list[int], world_from_cam: np.ndarray, K: np.ndarray | None = None,
                    sizes: list[tuple[int, int]] | None = None) -> dict[int, str]:
    """{frame index: why its camera is unusable} over `frames`: a pose with a NaN or an infinity; with `K`
    (and the model-resolution `sizes`, width x height), non-finite intrinsics or a field of view outside
    MIN_FOV_DEG..MAX_FOV_DEG."""
    out: dict[int, str] = {}
    for i, frame in enumerate(frames):
        if not np.isfinite(world_from_cam[i]).all():
            out[frame] = "non-finite pose"
            continue
        if K is None:
            continue
        fx, fy, cx, cy = K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]
        bad = [name for name, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)) if not np.isfinite(v)]
        if bad:
            out[frame] = f"non-finite {', '.join(bad)}"
            continue
        width, height = sizes[i]
        for axis, focal, extent in (("horizontal", fx, width), ("vertical", fy, height)):
            fov = float(np.degrees(2 * np.arctan2(extent / 2, focal))) if focal > 0 else 180.0
            if not MIN_FOV_DEG <= fov <= MAX_FOV_DEG:
                out[frame] = f"{axis} field of view {fov:.3g} deg (f = {focal:.4g} px at {extent} px)"
                break
    return out


def describe_frames(frames: list[int]) -> str:
    """[146, 148, 149, 150] -> "146, 148-150"."""
    runs: list[list[int]] = []
    for f in sorted(frames):
        if runs and f == runs[-1][-1] + 1:
            runs[-1].append(f)
        else:
            runs.append([f])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)


def _write_skipped(out: Path, fmt: str, skipped: dict[int, str]) -> None:
    from ghost_pipe.io.atomic import write_text_atomic
    path = out / SKIPPED_FILE
    if not skipped:
        path.unlink(missing_ok=True)
        return
    lines = [f"# frames left out of this {fmt} export: frame_index reason (their cameras are unusable)"]
    lines += [f"{frame} {reason}" for frame, reason in sorted(skipped.items())]
    write_text_atomic(path, "\n".join(lines) + "\n", durable=False)


def run_export(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None,
               max_points: int = MAX_POINTS, max_faces: int = MAX_FACES,
               strict: bool = False) -> tuple[Path, dict[int, str], int]:
    """Write `fmt` for the run; returns (its folder, the frames left out with why, the frames written)."""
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
    skipped: dict[int, str] = {}
    if fmt in CAMERA_FORMATS:
        intrinsics = CAMERA_FORMATS[fmt]
        skipped = unusable_frames(idx, world_from_cam, K if intrinsics else None,
                                  list(zip(widths, heights)) if intrinsics else None)
    if skipped:
        first = min(skipped)
        what = (f"{len(skipped)} of {len(idx)} frames have an unusable camera ({describe_frames(list(skipped))}; "
                f"frame {first}: {skipped[first]})")
        if strict or len(skipped) == len(idx):
            raise StageError(f"{run_dir}: {what}; refusing to export {fmt}"
                             + ("" if len(skipped) == len(idx) else " (strict: without it, they are left out)"))
        keep = np.array([i not in skipped for i in idx])
        table = table.filter(keep)
        idx = [i for i in idx if i not in skipped]
        cam_from_world, world_from_cam, K, K_src = cam_from_world[keep], world_from_cam[keep], K[keep], K_src[keep]
        widths = [w for w, k in zip(widths, keep) if k]
        heights = [h for h, k in zip(heights, keep) if k]
        src_sizes = [z for z, k in zip(src_sizes, keep) if k]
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
    _write_skipped(out, fmt, skipped)
    return out, skipped, len(idx)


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
