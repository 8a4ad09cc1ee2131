"""End to end on a short synthetic scene with exact GT: every output exists, opens in Open3D / pyarrow, has
the documented schema, and agrees with expectations computed here independently of the pipeline."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
import torch
from scipy.spatial.transform import Rotation

from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.io.parquet_schemas import FRAMES_SCHEMA, STREAM_SCHEMA, WORLD_FRAME
from ghost_pipe.io.ply import read_ply_header
from ghost_pipe.jobs.queue import run_job
from ghost_pipe.jobs.spec import load_job
from ghost_pipe.model.preprocess import preprocess_image

from pipeline_support import job_dict, write_job

FRAMES = 10


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene") / "room"
    return write_scene(root, FRAMES, seed=3, width=168, height=126, video=True, gt_stride=4)


@pytest.fixture(scope="module")
def run(scene, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("synthetic_run")
    job = write_job(tmp / "room.toml", job_dict("room", scene.sequence_dir, "7scenes", stream={"chunk_size": 4},
                                               evaluate={"max_frames": 4}))
    run_dir, summaries = run_job(tmp / "outputs", load_job(job))
    return run_dir, summaries


def test_every_output_exists(run):
    run_dir, summaries = run
    for rel in ("job.toml", "events.jsonl", "state.json", "frames/frames.parquet", "stream/parts/part-00000.parquet",
                "stream/chunk-00002/points.npy", "snapshots/snap-00002/MANIFEST.json", "fused.ply", "mesh.ply",
                "metrics.json", "manifests/evaluate.json"):
        assert (run_dir / rel).is_file(), rel
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["snap-00001", "snap-00002"]  # the last two
    assert json.loads((run_dir / "state.json").read_text())["state"] == "done"
    events = [json.loads(line)["event"] for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert events.count("snapshot") == 3 and events.count("stage_done") == 7 and events[-1] == "job_done"


def test_frames_are_the_official_preprocessing_losslessly(run, scene):
    run_dir, _ = run
    table = pq.read_table(run_dir / "frames/frames.parquet")
    assert table.schema.equals(FRAMES_SCHEMA, check_metadata=False)
    assert table.column("source_frame_index").to_pylist() == list(range(FRAMES))
    for row in table.to_pylist()[:3]:
        rgb = cv2.cvtColor(cv2.imread(str(scene.sequence_dir / f"frame-{row['source_frame_index']:06d}.color.png")),
                           cv2.COLOR_BGR2RGB)
        expected = preprocess_image(rgb, mode="crop", target=126)
        png = cv2.cvtColor(cv2.imread(str(run_dir / row["image_path"])), cv2.COLOR_BGR2RGB)
        stored = torch.from_numpy(png).permute(2, 0, 1).float() / 255.0
        assert torch.equal(stored, expected)
        assert (row["width_px"], row["height_px"], row["orig_width_px"]) == (126, 98, 168)


def test_stream_outputs_equal_a_plain_model_loop(run):
    """Chunking, memory maps and Parquet change nothing: the arrays are what model.step returns."""
    from ghost_pipe.model import load_streamvggt
    run_dir, _ = run
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model = load_streamvggt(None, preset="tiny", seed=1)
        state = model.new_state()
        frames = pq.read_table(run_dir / "frames/frames.parquet").column("image_path").to_pylist()
        outs = []
        for rel in frames:
            png = cv2.cvtColor(cv2.imread(str(run_dir / rel)), cv2.COLOR_BGR2RGB)
            outs.append(model.step(torch.from_numpy(png).permute(2, 0, 1).float() / 255.0, state))
    finally:
        torch.set_num_threads(threads)
    depth = np.concatenate([np.load(run_dir / f"stream/chunk-{c:05d}/depth.npy") for c in range(3)])
    points = np.concatenate([np.load(run_dir / f"stream/chunk-{c:05d}/points.npy") for c in range(3)])
    assert depth.shape == (FRAMES, 98, 126) and points.shape == (FRAMES, 98, 126, 3)
    np.testing.assert_array_equal(depth, np.stack([o.depth.numpy() for o in outs]))
    np.testing.assert_array_equal(points, np.stack([o.points.numpy() for o in outs]))
    table = ds.dataset(run_dir / "stream/parts").to_table().sort_by("frame_index")
    assert table.column("kv_bytes").to_pylist()[-1] == state.kv_bytes()
    ext = np.stack([o.extrinsic.double().numpy() for o in outs])
    np.testing.assert_array_equal(np.asarray(table.column("cam_from_world").to_pylist()).reshape(-1, 4, 4)[:, :3], ext)


def test_stream_parquet_schema_and_pose_conventions(run):
    run_dir, _ = run
    table = ds.dataset(run_dir / "stream/parts", format="parquet").to_table().sort_by("frame_index")
    assert table.num_rows == FRAMES
    assert table.schema.remove_metadata().equals(STREAM_SCHEMA)
    meta = {k.decode(): v.decode() for k, v in pq.read_schema(run_dir / "stream/parts/part-00001.parquet").metadata.items()}
    assert meta["world_frame"] == WORLD_FRAME and meta["scale_units"] == "normalized"
    assert meta["chunk_index"] == "1" and meta["model_preset"] == "tiny" and "pixels" in meta["intrinsics_units"]
    rows = table.to_pylist()
    for row in rows:
        T = np.asarray(row["cam_from_world"]).reshape(4, 4)
        q = [row[f"cam_from_world_q{c}"] for c in "xyzw"]
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-6)
        np.testing.assert_allclose([row[f"cam_from_world_t{c}"] for c in "xyz"], T[:3, 3])
        np.testing.assert_allclose(np.asarray(row["world_from_cam"]).reshape(4, 4) @ T, np.eye(4), atol=1e-9)
        assert row["cam_from_world_qw"] >= 0 and row["kv_bytes"] > 0 and row["step_ms"] > 0
        arrays = run_dir / row["arrays_dir"]
        np.testing.assert_array_equal(np.load(arrays / "cam_from_world.npy")[row["row_in_chunk"]], T)
        K = np.load(arrays / "intrinsic.npy")[row["row_in_chunk"]]
        assert (K[0, 0], K[1, 1], K[0, 2], K[1, 2]) == (row["fx_px"], row["fy_px"], row["cx_px"], row["cy_px"])
        depth = np.load(arrays / "depth.npy")[row["row_in_chunk"]]
        assert row["depth_median"] == np.float32(np.median(depth))
    kv = [r["kv_bytes"] for r in rows]
    assert kv == sorted(kv) and kv[-1] > kv[0]       # full cache: grows with every frame


def test_fused_cloud_matches_an_independent_voxelisation(run):
    run_dir, summaries = run
    voxel = summaries["fuse"]["voxel_size"]
    # Each frame's points as the later stages see them (the tracked cameras' depth unprojection when the run is
    # tracked: fuse's "auto" source), voxelised here by floor division, not by the fuse stage's code.
    from ghost_pipe.stages.refine_outputs import iter_frames
    source = summaries["fuse"]["source"]
    assert source == "depth"                    # the track stage ran, so "auto" fused the tracked depth
    expected_keys = []
    for frame in iter_frames(run_dir):
        p, w = (a.astype(np.float64) for a in frame.world_points(source))
        keep = w.reshape(-1) >= np.percentile(w, 20.0)
        expected_keys.append(np.floor(p.reshape(-1, 3)[keep] / voxel).astype(np.int64))
    cells = np.unique(np.concatenate(expected_keys), axis=0)
    cloud = o3d.t.io.read_point_cloud(str(run_dir / "fused.ply"))
    assert len(cloud.point.positions) == len(cells) == summaries["fuse"]["points"]
    # Every output point is a voxel mean, so it lies inside one of the occupied cells.
    xyz = cloud.point.positions.numpy().astype(np.float64)
    got = np.unique(np.floor(xyz / voxel).astype(np.int64), axis=0)
    assert len(np.setdiff1d(got.view([("", np.int64)] * 3), cells.view([("", np.int64)] * 3))) <= len(cells) // 1000
    assert cloud.point.colors.numpy().dtype == np.uint8
    assert cloud.point.scalar_confidence.numpy().min() >= 1.0           # confidences are 1 + exp(x)
    assert "property float scalar_confidence" in read_ply_header(run_dir / "fused.ply")


def test_mesh_opens_with_its_declared_counts(run):
    run_dir, summaries = run
    mesh = o3d.io.read_triangle_mesh(str(run_dir / "mesh.ply"))
    header = read_ply_header(run_dir / "mesh.ply")
    assert f"element vertex {len(mesh.vertices)}" in header and f"element face {len(mesh.triangles)}" in header
    assert len(mesh.triangles) == summaries["mesh"]["faces"] > 0
    tri = np.asarray(mesh.triangles)
    assert tri.max() < len(mesh.vertices) and len(np.unique(tri)) > 3


def test_metrics_json(run):
    run_dir, _ = run
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["kind"] == "7scenes" and metrics["frames_evaluated"] == 4
    for key in ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med"):
        assert np.isfinite(metrics["reconstruction"][key]) and metrics["reconstruction"][key] >= 0
    assert 0 <= metrics["reconstruction"]["nc"] <= 1
    assert metrics["depth"]["valid_pixels"] > 0 and metrics["alignment"]["scale"] > 0
    assert "random" in metrics["weights"]


def test_video_input_with_stride_and_timestamps(scene, tmp_path):
    from ghost_pipe.stages.context import StageContext
    from ghost_pipe.stages.decode import run_decode
    from ghost_pipe.stages.inputs import DecodeParams
    summary = run_decode(StageContext(tmp_path), scene.video, "auto", DecodeParams(width=126, stride=3, start=1))
    table = pq.read_table(tmp_path / "frames/frames.parquet")
    assert summary["kind"] == "video"
    assert table.column("source_frame_index").to_pylist() == [1, 4, 7]
    times = table.column("timestamp_s").to_pylist()
    np.testing.assert_allclose(times, [1 / 30, 4 / 30, 7 / 30], atol=1e-3)   # write_scene's 30 fps
    linspace = run_decode(StageContext(tmp_path / "b"), scene.video, "video",
                          DecodeParams(width=126, max_frames=4, reduce="linspace"))
    assert linspace["frames"] == 4
    assert pq.read_table(tmp_path / "b/frames/frames.parquet").column("source_frame_index").to_pylist() == [0, 3, 6, 9]


def test_iter_frames_reads_every_frame_from_its_chunk_in_order(run):
    """The shared reader against the files read directly: frame i is row i % 4 of chunk i // 4 (chunk_size 4)."""
    from ghost_pipe.stages.stream_outputs import ARRAYS, iter_frames
    run_dir, _ = run
    frames = list(iter_frames(run_dir, columns=["image_path"]))
    assert [f.frame_index for f in frames] == list(range(FRAMES))
    image_paths = pq.read_table(run_dir / "frames" / "frames.parquet").column("image_path").to_pylist()
    for f in frames:
        chunk, row = divmod(f.frame_index, 4)
        assert (f.row["chunk_index"], f.row["row_in_chunk"]) == (chunk, row)
        assert f.row["image_path"] == image_paths[f.frame_index]
        for name in ARRAYS:
            direct = np.load(run_dir / "stream" / f"chunk-{chunk:05d}" / f"{name}.npy")[row]
            assert np.array_equal(f.arrays[name], direct), (f.frame_index, name)
    subset = list(iter_frames(run_dir, ("depth",), frames=[9, 2, 5]))
    assert [f.frame_index for f in subset] == [2, 5, 9] and set(subset[0].arrays) == {"depth"}
    # world points by source, against the point head's map and an independent unprojection of the depth
    f = frames[5]
    pts, conf = f.world_points("points")
    assert np.array_equal(pts, f.arrays["points"].reshape(-1, 3).astype(np.float64))
    depth_pts, _ = f.world_points("depth")
    K, T = f.arrays["intrinsic"], f.arrays["cam_from_world"]
    v, u = 7, 11
    ray = np.linalg.inv(K) @ np.array([u, v, 1.0]) * f.arrays["depth"][v, u]
    expected = T[:3, :3].T @ (ray - T[:3, 3])
    assert np.allclose(depth_pts[v * f.arrays["depth"].shape[1] + u], expected, atol=1e-9)


def test_manifests_record_each_stage_registry_sections_and_outputs(run):
    """Each manifest holds the job.toml values of exactly the sections the stage registry names, and lists
    files that exist under the stage's declared outputs."""
    import tomllib
    from ghost_pipe.stages.registry import REGISTRY
    run_dir, _ = run
    job = tomllib.loads((run_dir / "job.toml").read_text())
    for stage in REGISTRY:
        manifest = json.loads((run_dir / "manifests" / f"{stage.name}.json").read_text())
        assert manifest["version"] == stage.version
        assert manifest["params"] == {section: job[section] for section in stage.sections}, stage.name
        # refine writes nothing on a run too short to loop (its summary says why).
        assert manifest["outputs"] or manifest["summary"].get("skipped"), stage.name
        for rel in manifest["outputs"]:
            assert (run_dir / rel).is_file()
            assert any(rel == out or rel.startswith(out + "/") for out in stage.checked_outputs), rel


def test_stages_after_the_model_report_their_throughput(run):
    """fuse, mesh and evaluate put their rates in their summaries (manifest and stage_done); each rate times
    its seconds gives back the count the stage reports elsewhere, and the seconds fit in the stage's own."""
    run_dir, _ = run
    manifests = {s: json.loads((run_dir / "manifests" / f"{s}.json").read_text()) for s in ("fuse", "mesh", "evaluate")}
    counts = {"fuse": ("points", manifests["fuse"]["summary"]["points_in"]),
              "mesh": ("frames", manifests["mesh"]["summary"]["frames_integrated"]),
              "evaluate": ("frames", manifests["evaluate"]["summary"]["frames_evaluated"])}
    for stage, (unit, count) in counts.items():
        rate = manifests[stage]["summary"]["throughput"]
        assert count > 0 and 0 < rate["seconds"] <= manifests[stage]["seconds"], stage
        # Rates are rounded to 0.1 and seconds to 1 ms: the tolerance is what those roundings can move.
        slack = rate[f"{unit}_per_s"] * 0.0006 + 0.1 * rate["seconds"]
        assert rate[f"{unit}_per_s"] * rate["seconds"] == pytest.approx(count, rel=0.01, abs=slack), stage
    fuse = manifests["fuse"]["summary"]["throughput"]
    assert fuse["frames_per_s"] * fuse["seconds"] == pytest.approx(FRAMES, rel=0.01, abs=fuse["frames_per_s"] * 0.0006 + 0.1)
    assert "throughput" not in json.loads((run_dir / "metrics.json").read_text())
