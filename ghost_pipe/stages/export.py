"""Export a finished run for other tools: `ply` (cloud, mesh, camera centres), `colmap` (text sparse model +
images), `nerfstudio` (transforms.json + images + sparse_pc.ply). Reads only the run folder."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ghost_pipe.io.colmap import write_colmap_text
from ghost_pipe.io.nerfstudio import write_transforms
from ghost_pipe.io.ply import write_point_cloud
from ghost_pipe.stages.context import StageError
from ghost_pipe.stages.fuse import FUSED_PLY
from ghost_pipe.stages.mesh import MESH_PLY
from ghost_pipe.stages.stream import PARTS_DIR, read_stream_table

FORMATS = ("ply", "colmap", "nerfstudio")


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


def run_export(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None) -> Path:
    run_dir = Path(run_dir)
    if fmt not in FORMATS:
        raise StageError(f"unknown export format {fmt!r}; known: {', '.join(FORMATS)}")
    if not (run_dir / PARTS_DIR).is_dir() or not (run_dir / "manifests" / "stream.json").is_file():
        raise StageError(f"{run_dir}: the stream stage has not finished; nothing to export yet")
    out = Path(out_dir) if out_dir else run_dir / "export" / fmt
    out.mkdir(parents=True, exist_ok=True)
    table = read_stream_table(run_dir)
    import pyarrow.parquet as pq
    frames = {r["frame_index"]: r["image_path"] for r in
              pq.read_table(run_dir / "frames" / "frames.parquet", columns=["frame_index", "image_path"]).to_pylist()}
    idx = table.column("frame_index").to_pylist()
    world_from_cam = np.asarray(table.column("world_from_cam").to_pylist()).reshape(-1, 4, 4)
    K = np.zeros((len(idx), 3, 3))
    K[:, 0, 0] = table.column("fx_px").to_numpy()
    K[:, 1, 1] = table.column("fy_px").to_numpy()
    K[:, 0, 2] = table.column("cx_px").to_numpy()
    K[:, 1, 2] = table.column("cy_px").to_numpy()
    K[:, 2, 2] = 1.0
    widths = table.column("width_px").to_pylist()
    heights = table.column("height_px").to_pylist()
    cloud = _read_cloud(run_dir / FUSED_PLY)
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
        quats = np.stack([table.column(f"cam_from_world_{c}").to_numpy() for c in ("qw", "qx", "qy", "qz")], axis=1)
        trans = np.stack([table.column(f"cam_from_world_{c}").to_numpy() for c in ("tx", "ty", "tz")], axis=1)
        write_colmap_text(out / "sparse" / "0", names, widths, heights, K, quats, trans,
                          *(cloud if cloud is not None else (None, None)))
    else:
        names = _copy_images(run_dir, [frames[i] for i in idx], out / "images")
        ply_name = None
        if (run_dir / FUSED_PLY).is_file():
            shutil.copyfile(run_dir / FUSED_PLY, out / "sparse_pc.ply")
            ply_name = "sparse_pc.ply"
        write_transforms(out / "transforms.json", [f"images/{n}" for n in names], widths, heights, K,
                         world_from_cam, ply_name)
    return out
