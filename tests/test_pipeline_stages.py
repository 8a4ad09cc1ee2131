"""Stage functions on their own: TSDF on a known plane, Poisson, empty results fail loudly, frame selection,
voxel accumulation, canonical mesh order."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from ghost_pipe.stages.context import StageContext, StageError
from ghost_pipe.stages.inputs import DecodeParams, select_indices
from ghost_pipe.stages.fuse import FuseParams, VoxelAccumulator, run_fuse, voxel_keys
from ghost_pipe.stages.mesh import MeshParams, canonical_mesh, integrate_tsdf, run_mesh

from pipeline_support import BUILDING, job_dict, write_job


def test_tsdf_integrates_a_plane_where_it_is():
    """The regression ScalableTSDFVolume fails on Open3D 0.20: a plane at z = 2 gives a mesh at z = 2."""
    H, W = 60, 80
    K = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])
    views = []
    for shift in (-0.1, 0.0, 0.1):
        T = np.eye(4)
        T[0, 3] = shift                                   # cameras slide along x; plane z = 2 in the world
        views.append((np.full((H, W), 2.0, np.float32), np.full((H, W, 3), 0.5, np.float32), K, T))
    v, c, f, n, count = integrate_tsdf(views, voxel=0.02, depth_max=4.0, weight_threshold=1.0)
    assert count == 3 and len(f) > 100
    np.testing.assert_allclose(v[:, 2], 2.0, atol=0.02)
    np.testing.assert_allclose(c, 0.5, atol=1e-3)
    # Order-independent output: the same mesh twice gives identical canonical arrays.
    again = integrate_tsdf(views, voxel=0.02, depth_max=4.0, weight_threshold=1.0)
    for a, b in zip(canonical_mesh(v, c, f, n), canonical_mesh(*again[:4])):
        np.testing.assert_array_equal(a, b)


def test_a_frame_without_depth_in_range_adds_nothing_instead_of_aborting():
    """A view whose every depth lies beyond depth_max (a tracked frame whose depth scale ran away, seen on a
    2,000-frame walkthrough) touches no TSDF block, which Open3D aborts on; it is skipped, the others make the
    same mesh as without it."""
    H, W = 60, 80
    K = np.array([[70.0, 0, 39.5], [0, 70.0, 29.5], [0, 0, 1]])
    good = [(np.full((H, W), 2.0, np.float32), np.full((H, W, 3), 0.5, np.float32), K, np.eye(4)) for _ in range(2)]
    far = (np.full((H, W), 50.0, np.float32), np.full((H, W, 3), 0.5, np.float32), K, np.eye(4))
    *mesh, count = integrate_tsdf([good[0], far, good[1]], voxel=0.02, depth_max=4.0, weight_threshold=1.0)
    *alone, alone_count = integrate_tsdf(good, voxel=0.02, depth_max=4.0, weight_threshold=1.0)
    assert count == alone_count == 2 and len(mesh[2]) > 100
    for a, b in zip(canonical_mesh(*mesh), canonical_mesh(*alone)):
        np.testing.assert_array_equal(a, b)


def test_canonical_mesh_keeps_geometry_and_orientation():
    v = np.array([[1, 0, 0], [0, 0, 0], [0, 1, 0], [0, 0, 0]], np.float32)   # vertex 3 duplicates vertex 1
    c = np.zeros((4, 3), np.float32)
    f = np.array([[2, 0, 1], [3, 2, 0], [1, 1, 2]])     # face 2 = face 1 rotated (3 = 1); face 3 degenerate
    cv, cc, cf, _ = canonical_mesh(v, c, f)
    assert len(cv) == 3 and len(cf) == 1                               # duplicate merged -> same face twice
    def normal(t):
        return np.cross(t[1] - t[0], t[2] - t[0])
    np.testing.assert_array_equal(normal(cv[cf[0]]), normal(v[f[0]]))   # winding kept (here -z)


def test_voxel_accumulator_means_and_merge_order():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 1, size=(5000, 3))
    values = np.concatenate([pts, rng.uniform(0, 255, size=(5000, 3)), rng.uniform(1, 3, size=(5000, 1))], axis=1)
    keys, inside = voxel_keys(pts, 0.25)
    assert inside.all()
    acc = VoxelAccumulator()
    for part in np.array_split(np.arange(5000), 7):                   # incremental merging ...
        acc.add(keys[part], values[part])
    cells = np.floor(pts / 0.25).astype(int)
    uniq, inverse = np.unique(cells, axis=0, return_inverse=True)
    xyz, rgb, conf = acc.mean()
    assert len(xyz) == len(uniq) == 64
    expected = np.stack([pts[inverse.reshape(-1) == i].mean(axis=0) for i in range(len(uniq))])
    order = np.lexsort(np.floor(xyz / 0.25).astype(int).T[::-1])
    np.testing.assert_allclose(xyz[order], expected, rtol=1e-5)       # ... equals the batch mean per voxel
    assert rgb.dtype == np.uint8 and conf.min() >= 1


def test_frame_selection_flags():
    p = DecodeParams
    assert select_indices(10, p()) == list(range(10))
    assert select_indices(10, p(start=2, end=8, stride=2)) == [2, 4, 6]
    assert select_indices(100, p(target_frames=30)) == list(range(0, 100, 3))
    assert select_indices(10, p(max_frames=3)) == [0, 1, 2]
    assert select_indices(10, p(max_frames=4, reduce="linspace")) == [0, 3, 6, 9]
    with pytest.raises(ValueError, match="not both"):
        p(stride=2, target_frames=5).validate()


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    from ghost_pipe.jobs.queue import run_job
    from ghost_pipe.jobs.spec import load_job
    tmp = tmp_path_factory.mktemp("stages")
    job = write_job(tmp / "b.toml", job_dict("b", BUILDING, decode={"max_frames": 4}, mesh={"method": "none"}))
    run_dir, _ = run_job(tmp / "out", load_job(job))
    return run_dir


def test_poisson_mesh_on_the_fused_cloud(small_run, tmp_path):
    import open3d as o3d
    run_dir = tmp_path / "run"
    shutil.copytree(small_run, run_dir)
    assert not (run_dir / "mesh.ply").exists()                     # method none wrote nothing
    summary = run_mesh(StageContext(run_dir), MeshParams(method="poisson", poisson_depth=6))
    mesh = o3d.io.read_triangle_mesh(str(run_dir / "mesh.ply"))
    assert len(mesh.triangles) == summary["faces"] > 0


def test_empty_results_fail_loudly(small_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(small_run, run_dir)
    (run_dir / "fused.ply").unlink()
    with pytest.raises(StageError, match="fused cloud is empty.*absolute"):
        run_fuse(StageContext(run_dir), FuseParams(conf_filter="absolute", conf_threshold=1e30))
    assert not (run_dir / "fused.ply").exists()
    with pytest.raises(StageError, match="TSDF mesh is empty"):
        run_mesh(StageContext(run_dir), MeshParams(weight_threshold=1e9))
    assert not (run_dir / "mesh.ply").exists()


def test_fused_cloud_past_max_points_equals_fusing_at_the_coarser_voxel(small_run, tmp_path):
    """The cap: past max_points the voxel doubles, merging what was accumulated. The grids nest, so the
    cloud equals one fused at the final voxel from the start (same voxels, same means up to rounding)."""
    import open3d as o3d
    capped_dir, direct_dir = tmp_path / "capped", tmp_path / "direct"
    shutil.copytree(small_run, capped_dir)
    shutil.copytree(small_run, direct_dir)
    warnings = []
    base = FuseParams(voxel_size=0.002, merge_points=5_000)
    capped = run_fuse(StageContext(capped_dir, warn=warnings.append), dataclasses.replace(base, max_points=2_000))
    assert capped["voxel_size"] > base.voxel_size and capped["points"] <= 2_000
    assert capped["voxel_size_requested"] == base.voxel_size and "max_points" in warnings[0]
    doublings = round(np.log2(capped["voxel_size"] / base.voxel_size))
    assert capped["voxel_size"] == base.voxel_size * 2 ** doublings
    direct = run_fuse(StageContext(direct_dir), dataclasses.replace(base, voxel_size=capped["voxel_size"]))
    assert direct["points"] == capped["points"]
    a = np.asarray(o3d.io.read_point_cloud(str(capped_dir / "fused.ply")).points)
    b = np.asarray(o3d.io.read_point_cloud(str(direct_dir / "fused.ply")).points)
    order = lambda p: np.lexsort(np.floor(p / capped["voxel_size"]).astype(np.int64).T[::-1])  # noqa: E731
    np.testing.assert_allclose(a[order(a)], b[order(b)], rtol=1e-5, atol=1e-6)


def test_block_count_equals_a_plain_union_of_each_views_blocks(monkeypatch):
    """The mesh stage's memory check counts the distinct TSDF blocks of all views, merging in batches; the
    same count as a set union of Open3D's per-view blocks, with batches forced small so merges happen."""
    import open3d as o3d

    from ghost_pipe.stages import mesh
    rng = np.random.default_rng(3)
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    views = []
    for _ in range(25):
        depth = rng.uniform(0.5, 3.0, (48, 64)).astype(np.float32)
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0, 0.5, 3)
        views.append((depth, K, pose))
    probe = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf",), attr_dtypes=(o3d.core.float32,), attr_channels=((1),),
                                          voxel_size=0.05, block_resolution=8, block_count=16,
                                          device=o3d.core.Device("CPU:0"))
    union = set()
    for depth, k, pose in views:
        blocks = probe.compute_unique_block_coordinates(o3d.t.geometry.Image(o3d.core.Tensor(depth)),
                                                        o3d.core.Tensor(k), o3d.core.Tensor(pose), 1.0, 4.0, 4.0)
        union |= {tuple(b) for b in blocks.numpy().tolist()}
    monkeypatch.setattr(mesh, "MERGE_KEYS", 50)
    assert mesh.count_blocks(views, 0.05, 4.0, 4.0, 8) == len(union) > 200
