"""The oracle predictor (issue 15): ground truth through the stream stage, so fuse, mesh and evaluate are
checked on geometry whose answer is known: the scene generator's own surface samples."""

from __future__ import annotations

import html
import json
import re

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.jobs.spec import JobSpecError
from tests.pipeline_support import cli, job_dict, write_job
from tests.pipeline_support import oracle_run as make_oracle_run

VOXEL = 0.03        # metres: the oracle's units are the GT's


@pytest.fixture(scope="module")
def oracle(tmp_path_factory):
    return make_oracle_run(tmp_path_factory.mktemp("oracle"), voxel=VOXEL)


def world_from_first(run_dir) -> np.ndarray:
    """The oracle's world is frame 0's camera: back to the scene's world with frame 0's GT pose."""
    pose = np.loadtxt(next((run_dir.parent.parent / "scene" / "seq-01").glob("frame-000000.pose.txt")))
    return pose            # 7-Scenes pose files are camera-to-world


def test_oracle_metrics_are_those_of_the_ground_truth(oracle):
    run, _ = oracle
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["depth"]["abs_rel"] < 1e-3
    assert metrics["pose"]["rre_deg"] < 0.05
    rec = metrics["reconstruction"]
    assert rec["acc"] < 1e-3 and rec["comp"] < 1e-3 and rec["nc"] > 0.95


def test_fused_cloud_and_tsdf_mesh_lie_on_the_true_surfaces(oracle):
    run, scene = oracle
    gt = o3d.io.read_point_cloud(str(scene / "seq-01" / "gt_cloud.ply"))
    gt_pts, gt_normals = np.asarray(gt.points), np.asarray(gt.normals)
    to_world = world_from_first(run)
    tree = cKDTree(gt_pts)

    fused = np.asarray(o3d.io.read_point_cloud(str(run / "fused.ply")).points)
    fused_world = fused @ to_world[:3, :3].T + to_world[:3, 3]
    acc = tree.query(fused_world)[0]
    comp = cKDTree(fused_world).query(gt_pts)[0]
    assert acc.mean() <= 1.5 * VOXEL and comp.mean() <= 1.5 * VOXEL, (acc.mean(), comp.mean())

    mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
    mesh.compute_vertex_normals()
    verts = np.asarray(mesh.vertices) @ to_world[:3, :3].T + to_world[:3, 3]
    normals = np.asarray(mesh.vertex_normals) @ to_world[:3, :3].T
    dist, nearest = tree.query(verts)
    assert len(verts) > 1000 and np.median(dist) <= 1.5 * VOXEL
    nc = np.abs(np.sum(normals * gt_normals[nearest], axis=1))
    assert np.median(nc) >= 0.95


def test_oracle_runs_without_a_cache_only(tmp_path):
    write_scene(tmp_path / "scene", 2, seed=3, width=126, height=98)
    from ghost_pipe.jobs.spec import load_job
    job = write_job(tmp_path / "bad.toml", job_dict("bad", tmp_path / "scene" / "seq-01", kind="7scenes",
                                                    model={"predictor": "oracle"},
                                                    stream={"policy": "ghost", "budget": 10_000}))
    with pytest.raises(JobSpecError, match="oracle"):
        load_job(job)


def test_depth_source_evaluates_the_unprojected_depth(oracle):
    """With the oracle, the depth map unprojected by the camera is the point map: both sources agree."""
    from ghost_pipe.stages.evaluate import EvaluateParams, _evaluated_rows
    from ghost_pipe.stages.refine_outputs import iter_frames
    from ghost_pipe.stages.stream_outputs import arrays_for
    run, _ = oracle
    rows = _evaluated_rows(run, EvaluateParams(max_frames=3))

    def world_points(source):        # each evaluated frame's points as evaluate reads them (iter_frames)
        frames = iter_frames(run, arrays_for(source), frames=[r["frame_index"] for r in rows])
        return np.stack([frame.world_points(source)[0].reshape(-1, 3) for frame in frames])

    points, unprojected = world_points("points"), world_points("depth")
    valid = np.isfinite(points).all(-1)
    assert valid.mean() > 0.9
    np.testing.assert_allclose(unprojected[valid], points[valid], atol=1e-4)


def test_report_of_an_oracle_run_skips_the_cache_figures_with_a_note(oracle, tmp_path):
    """An oracle has no KV cache: the retained-positions and retention-map figures are skipped with one note
    each (no warning, no traceback of an empty table), and the page calls the run an oracle run, not one of
    fixed random weights."""
    run, _ = oracle
    out = tmp_path / "report"
    result = cli("report", str(run), "--out", str(out), "--no-progress")
    assert result.exit_code == 0, result.output
    no_cache = "an oracle run (the input's ground truth in place of a model) has no KV cache"
    assert result.output.splitlines() == [
        f"note: not drawn: retained_tokens: {no_cache}, so no positions per layer",
        f"note: not drawn: retention_map: {no_cache}, so nothing retained to map",
        f"report: {out / 'index.html'} (9 figures)"]
    page = html.unescape((out / "index.html").read_text())
    assert f"Not shown: {no_cache}, so no positions per layer" in page
    assert f"Not shown: {no_cache}, so nothing retained to map" in page
    assert "could not be drawn" not in page and "random weights" not in page.lower()
    assert "An oracle run: the input's ground truth" in page
    assert "<tr><th>KV cache</th><td>none (no model ran)</td></tr>" in page
    # One ATE: the caption quotes the evaluate stage's (metrics.json), the one the metrics table lists.
    assert "path length" in page and "metres. GT (black, dashed)" in page
    assert re.search(r"ATE 0\.0000 m over \d+ frames \(metrics\.json\)", page)
    assert "<tr><th>ate_rmse</th>" in page


def test_plan_of_an_oracle_job_predicts_no_kv_cache(oracle, tmp_path):
    """The plan of the oracle's job (its run folder, then a new one) says there is no KV cache and predicts 0
    bytes of it, in memory and in the snapshots the stream's disk estimate counts."""
    from ghost_pipe.jobs.disk_space import predicted_bytes
    from ghost_pipe.jobs.plan import make_plan
    from ghost_pipe.jobs.spec import load_job
    run, _ = oracle
    job = run.parent.parent / "oracle.toml"
    for root in (run.parent, tmp_path / "new"):
        result = cli("plan", str(job), "--root", str(root), "--no-spec")
        assert result.exit_code == 0, result.output
        kv = [line for line in result.output.splitlines() if line.startswith("KV ")]
        assert kv == ["KV cache: none: the oracle predictor streams the input's ground truth, no model runs",
                      "KV memory: 0 MiB (no KV cache) on cpu"]
    spec = load_job(job)
    plan = make_plan(tmp_path / "new" / "oracle", spec)
    assert plan["kv_peak_bytes"] == plan["kv_full_bytes"] == 0
    frames, height, width = plan["frames"], plan["height"], plan["width"]
    arrays = frames * height * width * 6 * 4             # depth, points (3), two confidences: float32
    assert arrays <= plan["disk_bytes"]["stream"] == predicted_bytes("stream", spec, height, width, frames)
    assert plan["disk_bytes"]["stream"] < arrays * 1.2    # the rows' share, no snapshot of a cache


def test_every_output_of_an_oracle_run_states_metres(oracle):
    """The oracle's world is in metres; every table and PLY in that world says so (the frames table holds no
    world quantity and says that), not the model's "normalized" of the schema's default."""
    import pyarrow.parquet as pq
    run, _ = oracle
    units = {}
    for path in sorted(run.rglob("*.parquet")):
        units[path.relative_to(run).parts[0] + "/" + path.name] = (pq.read_schema(path).metadata or {}).get(
            b"scale_units", b"").decode()
    assert units.pop("frames/frames.parquet") == "none (no world quantities in this table)"
    assert units and set(units.values()) == {"metres"}, units
    for ply in ("fused.ply", "mesh.ply"):
        header = (run / ply).read_bytes()[:400].decode("latin-1")
        assert "comment scale_units metres\n" in header, (ply, header)
