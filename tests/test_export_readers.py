"""Exports of an oracle run (exact cameras) read back by the readers people use: pycolmap, a strict JSON
parser, plyfile, Open3D, trimesh; each checked against the ground truth, computed here independently."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pyarrow as pa
import pyarrow.parquet as pq
import pycolmap
import pytest
import trimesh
from plyfile import PlyData

from tests.pipeline_support import cli, oracle_run, record_as_written

FRAMES = 12


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("exports")
    run_dir, scene = oracle_run(root, frames=FRAMES)
    return run_dir, scene, root / "out"


def gt_cam_from_first(scene, frames: int) -> np.ndarray:
    """Camera i from camera 0 (4 x 4) from the scene's own camera-to-world pose files."""
    c2w = [np.loadtxt(scene / "seq-01" / f"frame-{i:06d}.pose.txt") for i in range(frames)]
    return np.stack([np.linalg.inv(p) @ c2w[0] for p in c2w])


def export(run_dir, root, fmt, *extra):
    result = cli("export", run_dir.name, "--format", fmt, "--root", str(root), *extra)
    assert result.exit_code == 0, result.output
    return run_dir / "export" / fmt


def _matrix(image) -> np.ndarray:
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    return np.vstack([pose.matrix(), [0, 0, 0, 1]])


def test_pycolmap_reads_binary_and_text_with_the_true_cameras(run):
    """The model-resolution model (--resolution model): the decoded frames and the model's grid; the source
    resolution's (the default) is tests/test_colmap_source.py's."""
    run_dir, scene, root = run
    out = export(run_dir, root, "colmap", "--max-points", "5000", "--resolution", "model")
    gt = gt_cam_from_first(scene, FRAMES)
    binary, text = pycolmap.Reconstruction(), pycolmap.Reconstruction()
    binary.read_binary(str(out / "sparse" / "0"))
    text.read_text(str(out / "sparse" / "0"))
    for rec in (binary, text):
        assert rec.num_images() == FRAMES and rec.num_cameras() == FRAMES
        assert 0 < rec.num_points3D() <= 5000
        for image_id, image in rec.images.items():
            np.testing.assert_allclose(_matrix(image), gt[image_id - 1], atol=1e-6)
            assert rec.cameras[image.camera_id].verify_params()
    # Reprojection: a pixel's ground-truth 3D point projects back onto that pixel (COLMAP: +0.5 centres).
    parts = pq.read_table(run_dir / "stream" / "parts").sort_by("frame_index")
    points = np.load(run_dir / "stream" / "chunk-00000" / "points.npy")
    frame, v, u = 5, 40, 77
    X = points[frame, v, u].astype(np.float64)
    assert np.isfinite(X).all() and parts.column("frame_index")[frame].as_py() == frame
    image = binary.images[frame + 1]
    cam = _matrix(image) @ np.append(X, 1.0)
    pixel = binary.cameras[image.camera_id].img_from_cam(cam[None, :3])[0]
    np.testing.assert_allclose(pixel, [u + 0.5, v + 0.5], atol=2e-3)


def test_nerfstudio_transforms_are_strict_json_in_opengl_axes(run):
    run_dir, scene, root = run
    out = export(run_dir, root, "nerfstudio")

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")
    data = json.loads((out / "transforms.json").read_text(), parse_constant=refuse)
    assert data["applied_transform"] == np.eye(4)[:3].tolist() and len(data["frames"]) == FRAMES
    gt = gt_cam_from_first(scene, FRAMES)
    for i, frame in enumerate(data["frames"]):
        c2w = np.linalg.inv(gt[i])
        # OpenGL camera axes: the camera's y and z axes point the other way (columns 1 and 2 negated).
        expected = c2w.copy()
        expected[:3, 1:3] *= -1
        np.testing.assert_allclose(frame["transform_matrix"], expected, atol=1e-6)
        assert (out / frame["file_path"]).is_file()


def test_ply_reads_in_plyfile_and_open3d_alike(run):
    run_dir, _, root = run
    out = export(run_dir, root, "ply")
    ply = PlyData.read(str(out / "fused.ply"))
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    assert names[:6] == ["x", "y", "z", "red", "green", "blue"] and "scalar_confidence" in names
    cloud = o3d.io.read_point_cloud(str(out / "fused.ply"))
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1)
    np.testing.assert_array_equal(xyz.astype(np.float64), np.asarray(cloud.points))
    mesh = PlyData.read(str(out / "mesh.ply"))
    assert mesh["face"].count == len(o3d.io.read_triangle_mesh(str(out / "mesh.ply")).triangles) > 0


def test_tum_trajectory_gives_the_true_camera_centres(run):
    run_dir, scene, root = run
    out = export(run_dir, root, "tum")
    # The oracle streams the ground truth: metres, said in the stream table and in the trajectory's header.
    assert pq.read_schema(run_dir / "stream" / "parts" / "part-00000.parquet").metadata[b"scale_units"] == b"metres"
    assert (out / "trajectory.txt").read_text().splitlines()[0].endswith("(OpenCV axes), metres")
    rows = np.array([[float(v) for v in line.split()] for line in (out / "trajectory.txt").read_text().splitlines()
                     if not line.startswith("#")])
    assert rows.shape == (FRAMES, 8)
    c2w = np.linalg.inv(gt_cam_from_first(scene, FRAMES))
    np.testing.assert_allclose(rows[:, 1:4], c2w[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:8], axis=1), 1.0, atol=1e-9)
    # qx qy qz qw of the camera-to-world rotation: rotate the z axis and compare with the true one.
    x, y, z, w = rows[3, 4:8]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R, c2w[3, :3, :3], atol=1e-6)


def triangle_soup(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """[F, 9] corner coordinates of each triangle, independent of vertex numbering and triangle order but not
    of winding: each triangle's corners rotated to start at its smallest, then the rows sorted."""
    corners = np.round(vertices[triangles], 5)                          # [F, 3, 3]
    keys = [tuple(map(tuple, c)) for c in corners]
    rows = []
    for c in keys:
        k = min(range(3), key=lambda i: c[i])
        rows.append(sum(c[k:] + c[:k], ()))
    return np.array(sorted(rows))


def test_glb_is_a_binary_gltf_in_y_up_axes_that_open3d_and_trimesh_open(run):
    """A real GLB (header, JSON chunk, BIN chunk), decimated, read back by Open3D (which refused the base64
    buffers it writes itself) and trimesh: the same vertices as the decimated mesh turned from OpenCV axes
    (y down, z forward) to glTF's (y up, z towards the viewer): x, -y, -z."""
    import struct
    run_dir, _, root = run
    out = export(run_dir, root, "glb", "--max-faces", "2000")
    blob = (out / "mesh.glb").read_bytes()
    magic, version, length = struct.unpack_from("<4sII", blob)
    json_len, json_type = struct.unpack_from("<I4s", blob, 12)
    bin_len, bin_type = struct.unpack_from("<I4s", blob, 20 + json_len)
    assert (magic, version, length, json_type, bin_type) == (b"glTF", 2, len(blob), b"JSON", b"BIN\0")
    assert 20 + json_len + 8 + bin_len == len(blob) and json_len % 4 == 0 and bin_len % 4 == 0
    doc = json.loads(blob[20:20 + json_len])
    assert "uri" not in doc["buffers"][0] and doc["buffers"][0]["byteLength"] == bin_len

    read = o3d.io.read_triangle_mesh(str(out / "mesh.glb"))
    scene = trimesh.load(str(out / "mesh.glb"))
    tri = scene.to_geometry() if hasattr(scene, "to_geometry") else scene.dump(concatenate=True)
    assert 0 < len(read.triangles) == len(tri.faces) <= 2000
    # The source of the export, decimated the same way, in the pipeline's OpenCV axes.
    source = o3d.io.read_triangle_mesh(str(run_dir / "mesh.ply"))
    source = source.simplify_quadric_decimation(target_number_of_triangles=2000).remove_unreferenced_vertices()
    expected = np.asarray(source.vertices) * np.array([1.0, -1.0, -1.0])
    want = triangle_soup(expected, np.asarray(source.triangles))
    np.testing.assert_allclose(triangle_soup(np.asarray(read.vertices), np.asarray(read.triangles)), want, atol=1e-5)
    np.testing.assert_allclose(triangle_soup(np.asarray(tri.vertices), np.asarray(tri.faces)), want, atol=1e-5)
    # The colours: trimesh keeps a material's mesh as TextureVisuals, so they are read as docs/outputs.md says:
    # `skip_materials=True` gives visual.vertex_colors (uint8 of the linear values glTF stores); Open3D's reader
    # gives the same linear values as floats. Both against the source mesh's sRGB colours, linearised here.
    plain = trimesh.load(str(out / "mesh.glb"), force="mesh", skip_materials=True)
    assert plain.visual.kind == "vertex"
    linear = np.asarray(source.vertex_colors)
    linear = np.where(linear <= 0.04045, linear / 12.92, ((linear + 0.055) / 1.055) ** 2.4)

    def colour_of(vertices: np.ndarray) -> np.ndarray:      # each read vertex's source colour, by position
        nearest = np.argmin(((vertices[:, None, :] - expected[None, :, :]) ** 2).sum(-1), axis=1)
        assert np.abs(expected[nearest] - vertices).max() < 1e-5
        return linear[nearest]
    from_trimesh = colour_of(np.asarray(plain.vertices))
    assert np.abs(plain.visual.vertex_colors[:, :3] / 255.0 - from_trimesh).max() <= 1.0 / 255 + 1e-6
    np.testing.assert_allclose(np.asarray(read.vertex_colors), colour_of(np.asarray(read.vertices)), atol=1e-6)
    got = np.asarray(read.vertices)
    # The soups are compared with each triangle's corners in cyclic order: half a turn about x kept the winding.
    # The ground (the scene's lowest surface in OpenCV's y-down axes: the largest y) is now the lowest y.
    assert np.isclose(got[:, 1].min(), -np.asarray(source.vertices)[:, 1].max(), atol=1e-6)


def test_exports_leave_out_frames_with_unusable_cameras_and_refuse_missing_inputs(run, tmp_path):
    run_dir, _, root = run
    copy_root = tmp_path / "root"
    shutil.copytree(run_dir, copy_root / run_dir.name)
    bad = copy_root / run_dir.name
    shutil.rmtree(bad / "export", ignore_errors=True)       # exports the other tests made
    part = bad / "stream" / "parts" / "part-00000.parquet"
    table = pq.read_table(part)
    meta = table.schema.metadata
    fx = table.column("fx_px").to_pylist()
    fx[3] = float("inf")                                  # as the demo model's collapsing field of view
    fx[5] = 1e5                                           # finite, but 0.07 deg across 126 px
    pose = table.column("world_from_cam").to_pylist()
    pose[7] = [float("nan")] * 16
    for name, values in (("fx_px", fx), ("world_from_cam", pose)):
        i = table.schema.get_field_index(name)
        field = table.schema.field(i)
        table = table.set_column(i, field, pa.array(values, type=field.type))
    pq.write_table(table.replace_schema_metadata(meta), part)
    # As if the stream had written them: its manifest lists the new file (an export checks every output).
    record_as_written(bad, "stream", part)

    # Refused by default, each frame named with its reason; nothing written.
    refused = cli("export", bad.name, "--format", "colmap", "--root", str(copy_root))
    assert refused.exit_code == 1 and "3 of 12 frames have an unusable camera (3: non-finite fx; 5: horizontal " \
        "field of view 0.0" in refused.output and "7: non-finite pose)" in refused.output, refused.output
    assert "--skip-bad-frames exports the other 9" in refused.output
    assert not (bad / "export" / "colmap").exists()
    result = cli("export", bad.name, "--format", "colmap", "--skip-bad-frames", "--root", str(copy_root))
    assert result.exit_code == 0, result.output
    assert "3 of 12 frames left out" in result.output and "3, 5, 7" in result.output
    out = bad / "export" / "colmap"
    # The images (the source frames, the default; the decoded ones at the model's resolution) are those of
    # the model's images, the skipped frames in neither.
    for resolution, name in (("source", "frame-{:06d}.color.png"), ("model", "{:06d}.png")):
        if resolution == "model":
            result = cli("export", bad.name, "--format", "colmap", "--skip-bad-frames", "--resolution", "model",
                         "--root", str(copy_root))
            assert result.exit_code == 0, result.output
        rec = pycolmap.Reconstruction()
        rec.read_binary(str(out / "sparse" / "0"))
        names = sorted(image.name for image in rec.images.values())
        assert names == [name.format(i) for i in range(FRAMES) if i not in (3, 5, 7)]
        assert sorted(p.name for p in (out / "images").iterdir()) == names
    reasons = dict(line.split(" ", 1) for line in (out / "skipped_frames.txt").read_text().splitlines()[1:])
    assert reasons["3"] == "non-finite fx" and reasons["7"] == "non-finite pose"
    assert reasons["5"].startswith("horizontal field of view 0.0")
    # TUM carries poses only: the absurd focal lengths do not matter there, the lost pose does.
    assert cli("export", bad.name, "--format", "tum", "--skip-bad-frames", "--root", str(copy_root)).exit_code == 0
    lines = (bad / "export" / "tum" / "trajectory.txt").read_text().splitlines()
    assert len(lines) == 1 + FRAMES - 1
    (bad / "mesh.ply").unlink()
    result = cli("export", bad.name, "--format", "glb", "--root", str(copy_root))
    assert result.exit_code == 1 and "run the mesh stage" in result.output


def test_exports_carry_the_source_resolution_cameras(tmp_path):
    """Frames rendered at 252 x 196, decoded to 126 x 98: nerfstudio's and COLMAP's cameras (by default, at the
    source resolution, with the source frames) are the scene's own (pixel centres at +0.5); nerfstudio at
    --resolution model keeps the source camera in its source_* keys."""
    run_dir, scene = oracle_run(tmp_path, frames=3, scene_size=(252, 196), until="fuse")
    K = np.asarray(json.loads((scene / "scene.json").read_text())["intrinsic"])
    ns = export(run_dir, tmp_path / "out", "nerfstudio")
    data = json.loads((ns / "transforms.json").read_text())
    frame = data["frames"][1]
    assert (frame["w"], frame["h"], data["w"], data["h"]) == (252, 196, 252, 196) and "source_w" not in frame
    np.testing.assert_allclose([frame["fl_x"], frame["cx"], frame["cy"]], [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5],
                               atol=1e-3)
    names = sorted(p.name for p in (ns / "images").iterdir())
    assert names == sorted(Path(f["file_path"]).name for f in data["frames"])
    assert all(cv2.imread(str(ns / "images" / n)).shape == (196, 252, 3) for n in names)
    model = export(run_dir, tmp_path / "out", "nerfstudio", "--resolution", "model")
    frame = json.loads((model / "transforms.json").read_text())["frames"][1]
    assert (frame["source_w"], frame["source_h"], frame["w"]) == (252, 196, 126)
    np.testing.assert_allclose([frame["source_fl_x"], frame["source_cx"], frame["source_cy"]],
                               [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-3)
    colmap = export(run_dir, tmp_path / "out", "colmap")
    rec = pycolmap.Reconstruction()
    rec.read_text(str(colmap / "sparse" / "0"))
    assert rec.num_cameras() == 3 and not (colmap / "source_cameras.txt").exists()
    for cam in rec.cameras.values():
        assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", 252, 196)
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-3)
