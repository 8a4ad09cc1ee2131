"""The synthetic scene generator: exact, self-consistent ground truth, determinism, the written layout."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch
from click.testing import CliRunner
from scipy.spatial import cKDTree

from ghost_pipe.cli import main
from ghost_pipe.datasets import SevenScenesSequence, list_sequences
from ghost_pipe.datasets.synthetic import SyntheticScene, SyntheticSequence, write_scene

W, H = 64, 48  # small frames keep every test fast; the geometry does not depend on the size


def backproject_to_world(depth: np.ndarray, intrinsic: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """Pinhole back-projection written out here, independent of the package's geometry helpers."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    camera = np.stack([(u - intrinsic[0, 2]) / intrinsic[0, 0] * z, (v - intrinsic[1, 2]) / intrinsic[1, 1] * z, z])
    return (world_from_cam[:3, :3] @ camera).T + world_from_cam[:3, 3]


def test_same_seed_same_scene_and_frames():
    a, b = SyntheticScene(seed=3, width=W, height=H), SyntheticScene(seed=3, width=W, height=H)
    for index in (0, 57):
        va, vb = a.render(index), b.render(index)
        assert torch.equal(va.rgb, vb.rgb) and torch.equal(va.depth, vb.depth)
        assert torch.equal(va.cam_from_world, vb.cam_from_world)
    other = SyntheticScene(seed=4, width=W, height=H).render(0)
    assert not torch.allclose(other.depth, a.render(0).depth)


def test_depth_lies_on_the_analytic_surfaces():
    scene = SyntheticScene(seed=5, width=W, height=H)
    for index in (0, 120, 333):
        view = scene.render(index)
        world = backproject_to_world(view.depth.numpy(), scene.intrinsic, scene.world_from_camera(index)[0])
        # The distance functions of the primitives are independent of the ray caster's intersections.
        assert scene.surface_distance(world).max().item() < 1e-4
        np.testing.assert_allclose(world, view.points.numpy().reshape(-1, 3), atol=1e-4)
        assert view.depth.min() > 0.3  # the path keeps clear of every object
        normals = view.normals.reshape(-1, 3)
        assert torch.allclose(normals.norm(dim=-1), torch.ones(W * H), atol=1e-5)
        # Every normal faces the camera: it points against the viewing ray.
        rays = view.points.reshape(-1, 3) - torch.tensor(scene.world_from_camera(index)[0, :3, 3], dtype=torch.float32)
        assert ((normals * rays).sum(-1) < 0).all()
    surfaces = torch.unique(torch.cat([scene.render(i).surface.flatten() for i in range(0, 400, 20)]))
    assert (surfaces >= 6).any() and (surfaces < 6).any()  # the path sees objects and the room


def test_trajectory_is_smooth_stays_in_the_room_and_has_any_length():
    scene = SyntheticScene(seed=7, width=W, height=H)
    poses = scene.world_from_camera(np.arange(3000))
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.05 and steps.min() > 1e-4  # metres per frame: moving, no jumps
    relative = np.einsum("tji,tjk->tik", poses[:-1, :3, :3], poses[1:, :3, :3])
    angles = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angles.max() < 3.0
    np.testing.assert_allclose(np.einsum("tji,tjk->tik", poses[:, :3, :3], poses[:, :3, :3]),
                               np.broadcast_to(np.eye(3), (3000, 3, 3)), atol=1e-9)
    assert np.allclose(np.linalg.det(poses[:, :3, :3]), 1.0)  # right-handed: OpenCV axes
    assert scene.surface_distance(poses[:, :3, 3]).min().item() > 0.3
    far = scene.render(10**6)  # any index along the path renders
    assert torch.isfinite(far.depth).all() and far.depth.min() > 0


def test_textures_give_every_patch_detail():
    view = SyntheticScene(seed=0, width=518, height=392).render(10)
    gray = (view.rgb.mean(-1) * 255).numpy()
    patches = gray[: 392 // 14 * 14, :518 // 14 * 14].reshape(28, 14, 37, 14).transpose(0, 2, 1, 3).reshape(-1, 196)
    # Plain Lambertian shading of flat surfaces would leave most 14 x 14 patches nearly uniform.
    assert np.mean(patches.std(axis=1) > 3.0) > 0.9


def test_render_clip_matches_single_frames():
    scene = SyntheticScene(seed=2, width=W, height=H)
    clip = scene.render_clip(5, 3, stride=2, frames_per_batch=3)
    assert clip.rgb.shape == (3, H, W, 3) and clip.cam_from_world.shape == (3, 4, 4)
    for k, index in enumerate((5, 7, 9)):
        single = scene.render(index)
        assert torch.allclose(clip.depth[k], single.depth, atol=1e-4)
        assert torch.allclose(clip.rgb[k], single.rgb, atol=1e-3)
        assert torch.allclose(clip.cam_from_world[k], single.cam_from_world)


def test_written_scene_reads_back_through_the_seven_scenes_reader(tmp_path):
    out = tmp_path / "room"
    written = write_scene(out, 6, seed=11, width=W, height=H, video=True, gt_stride=1)
    assert written.gt_points == 6 * W * H
    assert list_sequences("7scenes", tmp_path) == [out / "seq-01"]
    assert not list(tmp_path.glob(".*partial*"))  # the temporary folder was renamed away
    scene = SyntheticScene(seed=11, width=W, height=H)

    reader = SevenScenesSequence(out / "seq-01", sampling="first")
    assert len(reader) == 6
    frames = list(reader)
    for frame in frames:
        view = scene.render(frame.source_index)
        np.testing.assert_array_equal(frame.rgb, (view.rgb * 255 + 0.5).clamp(0, 255).to(torch.uint8).numpy())
        assert np.abs(frame.depth - view.depth.numpy()).max() <= 0.0005 + 1e-6  # stored in millimetres
        np.testing.assert_allclose(frame.cam_from_world, scene.cam_from_world(frame.source_index)[0], atol=1e-8)
        np.testing.assert_allclose(frame.intrinsic, scene.intrinsic)
    assert [f.source_index for f in SevenScenesSequence(out / "seq-01")] == [0, 2, 4]  # the 7-Scenes protocol

    # Self-consistency: the depth files, back-projected with the pose files, land on the GT cloud.
    gt_cloud = o3d.io.read_point_cloud(str(out / "seq-01" / "gt_cloud.ply"))  # an independent PLY reader
    gt = np.asarray(gt_cloud.points)
    assert len(gt) == written.gt_points and gt_cloud.has_normals() and gt_cloud.has_colors()
    np.testing.assert_allclose(reader.gt_points(), gt, atol=1e-6)
    tree = cKDTree(gt)
    world = np.concatenate([backproject_to_world(f.depth, f.intrinsic, np.linalg.inv(f.cam_from_world))
                            for f in frames])
    distances, _ = tree.query(world)
    assert distances.mean() < 1e-3 and distances.max() < 5e-3
    # The check has teeth: reading the poses with the wrong convention misses the cloud by far.
    wrong = np.concatenate([backproject_to_world(f.depth, f.intrinsic, f.cam_from_world) for f in frames])
    assert tree.query(wrong)[0].mean() > 0.05

    metadata = json.loads((out / "scene.json").read_text())
    assert metadata["seed"] == 11 and metadata["layout"] == "7-Scenes"
    assert metadata["num_frames"] == 6 and metadata["gt_stride"] == 1
    capture = cv2.VideoCapture(str(out / "video.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    ok, first = capture.read()
    capture.release()
    assert ok and first.shape == (H, W, 3)
    assert np.abs(first[..., ::-1].astype(int) - frames[0].rgb).mean() < 12  # mp4v is lossy

    with pytest.raises(FileExistsError, match="already exists"):
        write_scene(out, 2, width=W, height=H)


def test_synthetic_sequence_is_a_frame_source():
    sequence = SyntheticSequence(SyntheticScene(seed=1, width=W, height=H), num_frames=3)
    frames = list(sequence)
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[2].rgb.dtype == np.uint8 and frames[2].depth.shape == (H, W)
    assert frames[2].cam_from_world.shape == (4, 4) and frames[2].intrinsic.shape == (3, 3)


def test_make_scene_command(tmp_path):
    out = tmp_path / "scene"
    runner = CliRunner()
    result = runner.invoke(main, ["make-scene", "--frames", "3", "--seed", "2", "--width", "32", "--height", "24",
                                  "--video", str(out)])
    assert result.exit_code == 0, result.output
    assert "3 frames" in result.output
    assert (out / "seq-01" / "frame-000002.depth.png").is_file() and (out / "video.mp4").is_file()
    again = runner.invoke(main, ["make-scene", "--frames", "3", str(out)])
    assert again.exit_code == 1
    assert "already exists" in again.output and "Traceback" not in again.output
    bad = runner.invoke(main, ["make-scene", "--frames", "0", str(tmp_path / "other")])
    assert bad.exit_code == 2


@pytest.mark.parametrize("seed", [0, 2])
def test_the_figure8_path_revisits_every_place_from_other_directions_clear_of_the_objects(seed):
    """--path figure8 over 3,000 frames: the camera stays in the room and out of every object (the nearest
    surface at least 0.3 m away: the analytic distance), moves smoothly, and every place it passes in the
    first lap is passed again later, within 0.25 m, once looking at least 45 deg another way."""
    scene = SyntheticScene(seed, width=32, height=24, path="figure8")
    poses = scene.world_from_camera(np.arange(3000))
    centres, gaze = poses[:, :3, 3], poses[:, :3, 2]
    half = scene.room_size / 2
    assert (np.abs(centres[:, [0, 2]]) < half[[0, 2]] - 0.3).all()
    clearance = scene.surface_distance(torch.as_tensor(centres, dtype=torch.float32)).numpy()
    assert clearance.min() > 0.3, clearance.min()
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert steps.max() < 0.08 and steps.min() > 0.005
    lap = int(round(2 * np.pi / scene.path["omega"]))
    tree = cKDTree(centres[lap:])
    for t in range(0, lap, 10):
        near = tree.query_ball_point(centres[t], 0.25)
        assert near, f"frame {t} is never passed again"
        angles = np.degrees(np.arccos(np.clip(gaze[lap:][near] @ gaze[t], -1.0, 1.0)))
        assert angles.max() >= 45.0, (t, angles.max())
    with pytest.raises(ValueError, match="unknown camera path 'spiral'"):
        SyntheticScene(seed, path="spiral")
