"""Mesh stage: a triangle mesh, `mesh.ply`.

- `tsdf` (default): TSDF fusion of the predicted depth with the predicted poses and intrinsics (the job's
  known intrinsics where it has them: stages/intrinsics.py) in Open3D's `VoxelBlockGrid` (the legacy `ScalableTSDFVolume` integrates nothing on Open3D 0.20). Low-confidence depth
  pixels are dropped first. Voxel size and depth cut-off are relative to the scene scale (model units).
- `poisson`: screened Poisson on `fused.ply`, normals estimated and oriented toward the mean camera centre,
  the least-supported vertices trimmed by density.

Open3D's multi-threaded extraction returns vertices in a varying order; the mesh is put in a canonical order
(vertices sorted, faces sorted) so that identical inputs give identical files. An empty mesh is an error.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ghost_pipe.io.ply import write_mesh
from ghost_pipe.stages.context import StageContext, StageError, throughput
from ghost_pipe.stages.confidence import confidence_mask
from ghost_pipe.stages.decoded_frames import load_rgb
from ghost_pipe.io.run_folder import FUSED_PLY, MESH_PLY
from ghost_pipe.stages.intrinsics import known_camera
from ghost_pipe.stages.params import check_choices, param
from ghost_pipe.stages.refine_outputs import cameras, iter_frames
from ghost_pipe.stages.stream_outputs import read_stream_table, scale_units, scene_scale
from ghost_pipe.stages.substitution import Substitution, substitute


@dataclass(frozen=True)
class MeshParams:
    method: Literal["tsdf", "poisson", "none"] = param(
        "tsdf", "tsdf: integrate the depth maps; poisson: mesh fused.ply; none: no mesh")
    voxel_size: float = param(0.0, "TSDF voxel, model units; 0 = voxel_fraction x the median frame depth")
    voxel_fraction: float = param(1 / 256, "the TSDF voxel as a fraction of the median frame depth "
                                           "(with voxel_size = 0)")
    trunc_voxels: float = param(4.0, "TSDF truncation distance, in voxels")
    depth_max: float = param(0.0, "ignore depth beyond this, model units; 0 = depth_max_factor x the median "
                                  "frame depth")
    depth_max_factor: float = param(3.0, "depth_max as a multiple of the median frame depth (with depth_max = 0)")
    conf_percentile: float = param(20.0, "drop each frame's lowest depth-confidence pixels (%) before integrating")
    weight_threshold: float = param(3.0, "voxels seen by fewer frames than this are not surfaced")
    block_resolution: int = param(8, "TSDF voxel block edge, in voxels (Open3D's VoxelBlockGrid)")
    # TSDF memory limit (grid + extracted mesh): the voxel blocks the frames touch are counted before
    # integrating; over it, the voxel is doubled until they fit (a substitution: warned, in the summary,
    # `ghost-pipe results` and the report; `strict` refuses), or the stage refuses naming the voxel that would fit.
    max_memory_gb: float = param(2.0, "TSDF memory limit (grid + mesh), GiB: over it the voxel doubles until it fits")
    poisson_depth: int = param(8, "Poisson reconstruction's octree depth")
    poisson_density_quantile: float = param(0.02, "Poisson: vertices of the lowest density quantile are removed")
    strict: bool = param(False, "refuse instead of coarsening the voxel (stages/substitution.py)")

    KEY_WHEN_SET = ("strict",)  # in the key only when set (jobs/runner.key_params): older keys hold

    def validate(self) -> None:
        check_choices(self, "mesh")
        if self.max_memory_gb <= 0:
            raise ValueError(f"[mesh] max_memory_gb must be positive, got {self.max_memory_gb}")
        if not 0 <= self.conf_percentile < 100:
            raise ValueError(f"[mesh] conf_percentile must be in [0, 100), got {self.conf_percentile}")
        if self.voxel_size < 0 or self.voxel_fraction <= 0 or self.trunc_voxels <= 0:
            raise ValueError("[mesh] voxel_size >= 0, voxel_fraction > 0 and trunc_voxels > 0 are required")
        if not 0 <= self.poisson_density_quantile < 1:
            raise ValueError("[mesh] poisson_density_quantile must be in [0, 1)")


def canonical_mesh(vertices: np.ndarray, colors: np.ndarray, faces: np.ndarray,
                   normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The same mesh in an order that does not depend on thread scheduling.

    Identical vertex records are merged, vertices sorted lexicographically, each face rotated so that its
    smallest index comes first (orientation kept), faces sorted, degenerate faces dropped.
    """
    columns = [vertices.astype(np.float32), colors.astype(np.float32)]
    if normals is not None:
        columns.append(normals.astype(np.float32))
    records = np.ascontiguousarray(np.concatenate(columns, axis=1))
    uniq, inverse = np.unique(records, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    f = inverse[faces.reshape(-1)].reshape(-1, 3)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    shift = np.argmin(f, axis=1)
    rows = np.arange(len(f))[:, None]
    f = f[rows, (shift[:, None] + np.arange(3)[None, :]) % 3]
    f = np.unique(f, axis=0)
    v, c = uniq[:, :3], uniq[:, 3:6]
    n = uniq[:, 6:9] if normals is not None else None
    return v, c, f, n


def _to_u8(colors: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(colors * 255.0), 0, 255).astype(np.uint8)


# Bytes of one voxel block: tsdf, weight (float32) and colour (3 x float32) per voxel, plus the hash map's
# key, value index and bucket overhead (about 100 bytes a block on Open3D 0.18-0.19).
VOXEL_BYTES = 4 + 4 + 12
BLOCK_OVERHEAD = 100
# Extraction: a block crossed by a surface yields up to about 2 res^2 triangles; each costs ~200 bytes while
# the mesh is extracted, de-duplicated and written (positions, colours, normals, indices, their sorted copies).
FACE_BYTES = 200


MERGE_KEYS = 1 << 20       # count_blocks merges its pending block keys past this many (or the distinct ones)


def grid_bytes(blocks: int, block_resolution: int) -> int:
    """Peak bytes of meshing `blocks` voxel blocks: the grid, and the mesh extracted from it."""
    per_block = block_resolution ** 3 * VOXEL_BYTES + BLOCK_OVERHEAD + 2 * block_resolution ** 2 * FACE_BYTES
    return blocks * per_block


def count_blocks(views: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], voxel: float, depth_max: float,
                 trunc_voxels: float, block_resolution: int) -> int:
    """The number of distinct voxel blocks integration would allocate for (depth, K, cam_from_world) views:
    Open3D's own block selection per frame, merged as packed keys (no voxel memory is touched)."""
    import open3d as o3d
    probe = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf",), attr_dtypes=(o3d.core.float32,), attr_channels=((1),), voxel_size=voxel,
        block_resolution=block_resolution, block_count=16, device=o3d.core.Device("CPU:0"))
    seen = np.empty(0, dtype=np.int64)
    pending: list[np.ndarray] = []
    pending_n = 0
    for depth, K, cam_from_world in views:
        depth_img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth, dtype=np.float32)))
        touched = _touched_blocks(probe, depth_img, o3d.core.Tensor(np.asarray(K, dtype=np.float64)),
                                  o3d.core.Tensor(np.asarray(cam_from_world, dtype=np.float64)), depth_max, trunc_voxels)
        blocks = touched.numpy() if touched is not None else np.empty((0, 3), np.int32)
        if len(blocks):
            keys = ((blocks[:, 0].astype(np.int64) & 0x1FFFFF) << 42 | (blocks[:, 1].astype(np.int64) & 0x1FFFFF) << 21
                    | (blocks[:, 2].astype(np.int64) & 0x1FFFFF))
            pending.append(keys)
            pending_n += len(keys)
            # Merge once the pending keys outnumber the distinct ones so far: a merge per frame (union1d) re-sorts
            # millions of keys every frame (minutes at 3,000 frames); this is O(n log n) over the run, and the
            # pending keys never take more memory than the distinct ones (or 1 M keys).
            if pending_n > max(len(seen), MERGE_KEYS):
                seen = np.unique(np.concatenate([seen, *pending]))
                pending, pending_n = [], 0
    if pending:
        seen = np.unique(np.concatenate([seen, *pending]))
    return int(len(seen))


def _touched_blocks(grid, depth_img, intrinsic, extrinsic, depth_max: float, trunc_voxels: float):
    """The blocks a view's depth touches, or None when it touches none: no depth within depth_max (a frame whose
    depth scale ran away), which Open3D refuses with a RuntimeError rather than an empty answer."""
    try:
        blocks = grid.compute_unique_block_coordinates(depth_img, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels)
    except RuntimeError as exc:
        if "No block is touched" in str(exc):
            return None
        raise
    return blocks if len(blocks) else None


def integrate_tsdf(views: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], voxel: float,
                   depth_max: float, trunc_voxels: float = 4.0, block_resolution: int = 8,
                   weight_threshold: float = 3.0, block_count: int = 10000
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, int]:
    """TSDF fusion in Open3D's VoxelBlockGrid of (depth H x W float, colour H x W x 3 in [0, 1],
    K 3 x 3, cam_from_world 4 x 4) views; depth <= 0 is ignored. Returns vertices, colours, faces, normals
    and the number of views integrated. `block_count`: the hash map's capacity, sized by `count_blocks` so
    that it never rehashes (a growing map briefly holds two copies: the peak that made it run out of memory)."""
    import open3d as o3d
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
        attr_channels=((1), (1), (3)), voxel_size=voxel, block_resolution=block_resolution,
        block_count=max(16, block_count), device=o3d.core.Device("CPU:0"))
    count = 0
    for depth, color, K, cam_from_world in views:
        intrinsic = o3d.core.Tensor(np.asarray(K, dtype=np.float64))
        extrinsic = o3d.core.Tensor(np.asarray(cam_from_world, dtype=np.float64))   # world -> camera
        depth_img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth, dtype=np.float32)))
        color_img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(color, dtype=np.float32)))
        blocks = _touched_blocks(grid, depth_img, intrinsic, extrinsic, depth_max, trunc_voxels)
        if blocks is None:
            continue
        grid.integrate(blocks, depth_img, color_img, intrinsic, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels)
        count += 1
    mesh = grid.extract_triangle_mesh(weight_threshold=weight_threshold)
    vertices = mesh.vertex.positions.numpy() if "positions" in mesh.vertex else np.empty((0, 3), np.float32)
    faces = mesh.triangle.indices.numpy() if "indices" in mesh.triangle else np.empty((0, 3), np.int32)
    colors = mesh.vertex.colors.numpy() if "colors" in mesh.vertex else np.full_like(vertices, 0.5)
    normals = mesh.vertex.normals.numpy() if "normals" in mesh.vertex else None
    return vertices, colors, faces, normals, count


def _tsdf(ctx: StageContext, p: MeshParams, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    voxel = p.voxel_size or p.voxel_fraction * scale
    depth_max = p.depth_max or p.depth_max_factor * scale
    table = read_stream_table(ctx.run_dir)
    n = len(table)
    bar = ctx.progress(total=n, desc="mesh")

    def depths():
        for frame in iter_frames(ctx.run_dir, ("depth", "depth_conf", "intrinsic", "cam_from_world"),
                                 columns=["image_path"], table=table):
            ctx.check_stop()
            a = frame.arrays
            depth = np.array(a["depth"], dtype=np.float32)
            mask, _ = confidence_mask(np.asarray(a["depth_conf"], dtype=np.float64), "percentile",
                                      p.conf_percentile, 0.0)
            depth[~mask | ~np.isfinite(depth)] = 0.0
            yield frame.row, depth, a["intrinsic"], a["cam_from_world"]

    def views():
        done = 0
        for row, depth, K, pose in depths():
            color = load_rgb(ctx.path(row["image_path"])).astype(np.float32) / 255.0
            yield depth, color, K, pose
            done += 1
            bar.update(1)
            ctx.on_progress("mesh", done, n)

    # Memory first: count the blocks at this voxel size; double the voxel until they fit the limit.
    limit = p.max_memory_gb * 2**30
    requested = voxel
    for _ in range(6):
        blocks = count_blocks(((d, K, T) for _, d, K, T in depths()), voxel, depth_max, p.trunc_voxels,
                              p.block_resolution)
        if grid_bytes(blocks, p.block_resolution) <= limit:
            break
        voxel *= 2
    else:
        raise StageError(f"[mesh] the TSDF grid needs {grid_bytes(blocks, p.block_resolution) / 2**30:.1f} GiB even at "
                         f"voxel {voxel / 2:.4g} ({blocks:,} blocks), over max_memory_gb = {p.max_memory_gb}: "
                         f"set [mesh] voxel_size >= {voxel:.4g} or raise max_memory_gb")
    substitutions = []
    if voxel != requested:
        substitutions.append(substitute(ctx, Substitution(
            "mesh", "mesh.voxel_size", requested, voxel,
            f"the TSDF grid at {requested:.4g} would need more than max_memory_gb = {p.max_memory_gb} GB"),
            strict=p.strict))
    try:
        vertices, colors, faces, normals, done = integrate_tsdf(
            views(), voxel, depth_max, p.trunc_voxels, p.block_resolution, p.weight_threshold,
            block_count=int(blocks * 1.1) + 16)
    finally:
        bar.close()
    info = {"voxel_size": voxel, "voxel_size_requested": requested, "blocks": blocks,
            "grid_bytes": grid_bytes(blocks, p.block_resolution), "depth_max": depth_max, "frames_integrated": done,
            "frames_without_depth": n - done,
            **({"substitutions": substitutions} if substitutions else {}),
            **({"intrinsics": "known"} if known_camera(ctx.run_dir) is not None else {})}
    if n - done:
        ctx.warn(f"mesh: {n - done} of {n} frames have no depth within depth_max = {depth_max:.4g} and add nothing "
                 "to the TSDF mesh")
    if len(faces) == 0:
        raise StageError(f"TSDF mesh is empty after integrating {done} frames (voxel {voxel:.4g}, depth_max "
                         f"{depth_max:.4g}, weight_threshold {p.weight_threshold}, conf_percentile "
                         f"{p.conf_percentile}); try a larger voxel_size or a lower weight_threshold")
    return vertices, colors, faces, normals, info


def _poisson(ctx: StageContext, p: MeshParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    import open3d as o3d
    if not ctx.path(FUSED_PLY).is_file():
        raise StageError(f"{ctx.path(FUSED_PLY)}: missing; Poisson meshing needs the fuse stage")
    cloud = o3d.io.read_point_cloud(str(ctx.path(FUSED_PLY)))
    if len(cloud.points) < 4:
        raise StageError(f"{ctx.path(FUSED_PLY)}: {len(cloud.points)} points, too few for Poisson meshing")
    table = read_stream_table(ctx.run_dir, ["cam_from_world", "world_from_cam"])
    centres = cameras(ctx.run_dir, table)[1][:, :3, 3]
    extent = np.linalg.norm(np.asarray(cloud.get_max_bound()) - np.asarray(cloud.get_min_bound()))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05 * extent, max_nn=30))
    cloud.orient_normals_towards_camera_location(centres.mean(axis=0))
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=p.poisson_depth)
    densities = np.asarray(densities)
    if len(densities) and p.poisson_density_quantile > 0:
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, p.poisson_density_quantile))
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full_like(vertices, 0.5)
    mesh.compute_vertex_normals()
    info = {"poisson_depth": p.poisson_depth, "input_points": len(cloud.points)}
    if len(faces) == 0:
        raise StageError(f"Poisson mesh is empty (depth {p.poisson_depth}, {len(cloud.points)} input points)")
    return vertices, colors, faces, np.asarray(mesh.vertex_normals), info


def run_mesh(ctx: StageContext, p: MeshParams) -> dict:
    p.validate()
    if p.method == "none":
        ctx.path(MESH_PLY).unlink(missing_ok=True)
        return {"method": "none"}
    started = time.perf_counter()
    scale = scene_scale(read_stream_table(ctx.run_dir, ["depth_median"]))
    if p.method == "tsdf":
        vertices, colors, faces, normals, info = _tsdf(ctx, p, scale)
    else:
        vertices, colors, faces, normals, info = _poisson(ctx, p)
    v, c, f, n = canonical_mesh(vertices, colors, faces, normals)
    if len(f) == 0:
        raise StageError("mesh is empty after removing degenerate faces")
    write_mesh(ctx.path(MESH_PLY), v, _to_u8(c), f, normals=n,
               comments=["ghost-pipe mesh", f"method {p.method}", f"scale_units {scale_units(ctx.run_dir)}",
                         "world_frame camera of frame 0 (OpenCV axes)"])
    counts = {"frames": info["frames_integrated"]} if p.method == "tsdf" else {"points": info["input_points"]}
    return {"method": p.method, "vertices": int(len(v)), "faces": int(len(f)), "scene_scale": scale, **info,
            "throughput": throughput(started, **counts)}
