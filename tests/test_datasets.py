"""Dataset readers on tiny folders written here in each published layout (EVALUATION.md section 7)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from ghost_pipe.datasets import (
    BonnSequence,
    DatasetError,
    ImageFolder,
    Long3DScene,
    NrgbdScene,
    SevenScenesSequence,
    VideoFile,
    list_sequences,
    open_sequence,
    select_frames,
)
from ghost_pipe.datasets.crop_resize import crop_resize_frame


def write_color(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[..., ::-1])  # OpenCV writes BGR


def write_u16(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), raw.astype(np.uint16))


def solid(value: int, h: int = 6, w: int = 8) -> np.ndarray:
    """An image whose red channel encodes a frame number, green is fixed: checks order and RGB order."""
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = value
    rgb[..., 1] = 200
    return rgb


def look_at_opencv(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) of a camera at `eye` looking at `target`, world z up."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


# ---------------------------------------------------------------- sampling protocols (section 4)

def test_sampling_protocols_pick_the_published_frames():
    assert select_frames(1000, "seven_scenes", 5) == [0, 2, 4, 6, 8]
    assert select_frames(500, "seven_scenes", 300) == list(range(0, 500, 2))  # stairs: only 250 exist
    # NRGBD: stride-2 list of 6, then np.linspace(0, 5, 4) floored -> positions 0, 1, 3, 5.
    assert select_frames(12, "nrgbd", 4) == [0, 2, 6, 10]
    assert select_frames(100, "bonn", 3) == [30, 31, 32]
    assert select_frames(10, "long3d") == list(range(10))
    assert select_frames(10, "long3d", 4) == [0, 3, 6, 9]
    with pytest.raises(ValueError, match="unknown sampling"):
        select_frames(10, "every-third")


# ---------------------------------------------------------------- 7-Scenes

def make_seven_scenes(root: Path, num_frames: int = 5) -> tuple[Path, list[np.ndarray]]:
    scene = root / "chess"
    seq = scene / "seq-02"
    (scene).mkdir(parents=True)
    (scene / "TestSplit.txt").write_text("sequence2\n")
    (scene / "TrainSplit.txt").write_text("sequence1\n")
    poses = []
    for i in range(num_frames):
        write_color(seq / f"frame-{i:06d}.color.png", solid(10 * i))
        raw = np.full((6, 8), 1500, np.uint16)
        raw[0, 0] = 65535  # Kinect "no depth"
        raw[0, 1] = 12000  # 12 m: beyond the 10 m cut
        raw[0, 2] = 0
        raw[5, 7] = 2 + i  # a few millimetres: above the 1 mm cut, kept
        write_u16(seq / f"frame-{i:06d}.depth.png", raw)
        write_u16(seq / f"frame-{i:06d}.depth.proj.png", np.full((6, 8), 2000))
        pose = look_at_opencv(np.array([i * 0.1, -2.0, 1.0]), np.array([0.0, 0.0, 1.0]))
        np.savetxt(seq / f"frame-{i:06d}.pose.txt", pose)
        poses.append(pose)
    return seq, poses


def test_seven_scenes_reader(tmp_path):
    seq, poses = make_seven_scenes(tmp_path)
    assert list_sequences("7scenes", tmp_path) == [seq]
    reader = SevenScenesSequence(seq, max_frames=2)  # protocol: every 2nd frame, then the first N
    assert [frame.source_index for frame in reader] == [0, 2]
    frame = reader[1]
    assert frame.index == 1 and frame.timestamp is None
    assert frame.rgb[0, 0].tolist() == [20, 200, 0]  # RGB order, frame 2
    assert frame.depth.dtype == np.float32
    assert frame.depth[0, 0] == 0 and frame.depth[0, 1] == 0 and frame.depth[0, 2] == 0
    assert frame.depth[3, 3] == pytest.approx(1.5)
    assert frame.depth[5, 7] == pytest.approx(0.004)
    # The pose file is camera-to-world; the frame carries camera-from-world: the target is straight ahead.
    target_in_camera = frame.cam_from_world @ np.array([0.0, 0.0, 1.0, 1.0])
    assert target_in_camera[:2] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert target_in_camera[2] == pytest.approx(np.hypot(0.2, 2.0))
    np.testing.assert_allclose(frame.cam_from_world @ poses[2], np.eye(4), atol=1e-9)
    np.testing.assert_array_equal(frame.intrinsic, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    # 65535 is "no depth" whatever the range cut; without the 10 m cut, 12 m is a valid depth.
    uncut = SevenScenesSequence(seq, max_depth=100.0)[0]
    assert uncut.depth[0, 0] == 0 and uncut.depth[0, 1] == pytest.approx(12.0)
    projected = SevenScenesSequence(seq, sampling="first", depth_file="depth.proj")
    assert len(projected) == 5 and projected[4].depth[0, 0] == pytest.approx(2.0)


def test_seven_scenes_errors_name_the_file(tmp_path):
    seq, _ = make_seven_scenes(tmp_path, num_frames=3)
    (seq / "frame-000002.pose.txt").unlink()
    (seq / "frame-000001.color.png").write_bytes(b"not a png")
    reader = SevenScenesSequence(seq, sampling="first")
    with pytest.raises(DatasetError, match=r"frame-000002\.pose\.txt: pose file is missing"):
        reader[2]
    with pytest.raises(DatasetError, match=r"frame-000001\.color\.png: cannot decode"):
        reader[1]
    np.savetxt(seq / "frame-000002.pose.txt", np.eye(3))
    with pytest.raises(DatasetError, match="expected a 4 x 4 pose"):
        reader[2]
    with pytest.raises(DatasetError, match="does not exist"):
        SevenScenesSequence(tmp_path / "nope")


# ---------------------------------------------------------------- NRGBD

def test_nrgbd_reader(tmp_path):
    scene = tmp_path / "green_room"
    eye, target = np.array([1.0, 2.0, 0.5]), np.array([-1.0, 0.0, 0.3])
    blocks = []
    for i in range(12):
        write_color(scene / "images" / f"img{i}.png", solid(i))
        write_u16(scene / "depth" / f"depth{i}.png", np.full((6, 8), 1000 + i))
        # OpenGL camera: x right, y up, looking down -z.
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        gl_pose = np.eye(4)
        gl_pose[:3, :3] = np.stack([right, up, -forward], axis=1)
        gl_pose[:3, 3] = eye
        blocks.append(np.full((4, 4), np.nan) if i == 6 else gl_pose)
    np.savetxt(scene / "poses.txt", np.concatenate(blocks))
    (scene / "focal.txt").write_text("554.256\n")

    reader = NrgbdScene(scene, max_frames=4)  # GHOST: stride 2, then 4 spread evenly
    assert reader.source_indices == [0, 2, 6, 10]
    frames = list(reader)
    # img10 is frame 10 (numbers, not sorted names, where img10 < img2).
    assert [f.rgb[0, 0, 0] for f in frames] == [0, 2, 6, 10]
    assert frames[3].depth[0, 0] == pytest.approx(1.010)
    # After the OpenGL -> OpenCV flip the target lies on the optical axis, in front (z > 0).
    in_camera = frames[0].cam_from_world @ np.append(target, 1.0)
    assert in_camera[:2] == pytest.approx([0, 0], abs=1e-9)
    assert in_camera[2] == pytest.approx(np.linalg.norm(target - eye))
    # Section 7: a NaN block is kept, as the identity (then flipped like every pose).
    assert reader.invalid_pose_indices == [6]
    np.testing.assert_allclose(frames[2].cam_from_world, np.diag([1.0, -1.0, -1.0, 1.0]))
    assert frames[0].intrinsic[0, 0] == pytest.approx(554.2562584220408)

    np.savetxt(scene / "poses.txt", np.concatenate(blocks)[:-2])
    with pytest.raises(DatasetError, match="poses.txt: expected 4N lines"):
        NrgbdScene(scene)
    np.savetxt(scene / "poses.txt", np.concatenate(blocks[:8]))
    with pytest.raises(DatasetError, match="has 8 poses but images/ has 12 frames"):
        NrgbdScene(scene)


# ---------------------------------------------------------------- Bonn

def test_bonn_reader_raw_and_prepared(tmp_path):
    seq = tmp_path / "rgbd_bonn_balloon2"
    stamps = [1548266469.0 + 0.033 * i for i in range(34)]
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for i, stamp in enumerate(stamps):
        write_color(seq / "rgb" / f"{stamp:.6f}.png", solid(i))
        raw = np.full((6, 8), 5000 + 50 * i)
        raw[1, 1] = 0
        write_u16(seq / "depth" / f"{stamp:.6f}.png", raw)
        # 90 degrees about z (q = (0, 0, sin 45, cos 45)), camera at (1, 2, 3).
        lines.append(f"{stamp:.6f} 1 2 3 0 0 {np.sin(np.pi / 4):.12f} {np.cos(np.pi / 4):.12f}")
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")

    reader = BonnSequence(seq, max_frames=3)  # frames [30 : 33]
    frames = list(reader)
    assert [f.source_index for f in frames] == [30, 31, 32]
    assert frames[0].rgb[0, 0, 0] == 30
    assert frames[0].timestamp == pytest.approx(stamps[30])
    assert frames[0].depth[0, 0] == pytest.approx((5000 + 1500) / 5000)  # depth x 5000
    assert frames[0].depth[1, 1] == 0
    # TUM poses are camera-to-world: the camera centre maps to the origin, world x to camera -y.
    assert frames[1].cam_from_world @ np.array([1.0, 2.0, 3.0, 1.0]) == pytest.approx([0, 0, 0, 1], abs=1e-9)
    assert frames[1].cam_from_world[:3, :3] @ np.array([1.0, 0, 0]) == pytest.approx([0, -1, 0], abs=1e-9)

    # The prepared rgb_N / depth_N folders already hold frames [30 : 30 + N].
    for i in range(3):
        write_color(seq / "rgb_3" / f"{stamps[30 + i]:.6f}.png", solid(100 + i))
        write_u16(seq / "depth_3" / f"{stamps[30 + i]:.6f}.png", np.full((6, 8), 10000))
    prepared = BonnSequence(seq, max_frames=3)
    assert [f.source_index for f in prepared] == [30, 31, 32]
    assert prepared[2].rgb[0, 0, 0] == 102 and prepared[2].depth[0, 0] == pytest.approx(2.0)

    (seq / "groundtruth.txt").write_text("1.0 2.0 three\n")
    with pytest.raises(DatasetError, match="groundtruth.txt: line 1"):
        BonnSequence(seq)


# ---------------------------------------------------------------- Long3D

def test_long3d_reader_and_gt_cloud(tmp_path):
    scene = tmp_path / "classroom"
    images = scene / "images" / "scan_images"
    for i, name in enumerate(["000002.jpg", "000001.png", "000010.jpeg"]):
        write_color(images / name, solid(50 * (i + 1), 12, 16))
    (images / "000005.jpg").write_bytes(b"")  # empty: skipped, as GHOST does
    (images / "notes.txt").write_text("not an image")
    points = np.random.default_rng(0).uniform(-5, 5, size=(500, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    assert o3d.io.write_point_cloud(str(scene / "dense_cloud_map.pcd"), cloud, write_ascii=False)

    reader = Long3DScene(scene)
    assert [f.path.name for f in reader] == ["000001.png", "000002.jpg", "000010.jpeg"]  # sorted names
    assert [p.name for p in reader.skipped_paths] == ["000005.jpg"]
    assert reader[0].depth is None and reader[0].cam_from_world is None and reader[0].intrinsic is None
    np.testing.assert_allclose(reader.gt_points(), points, atol=1e-5)  # float32 in the file
    assert o3d.io.write_point_cloud(str(scene / "dense_cloud_map.pcd"), cloud, write_ascii=True)
    np.testing.assert_allclose(reader.gt_points(), points, atol=1e-5)

    other = tmp_path / "library"
    other.mkdir()
    with pytest.raises(DatasetError, match=r"no images\.7z or image\.7z"):
        Long3DScene(other)
    (other / "images.7z").write_bytes(b"7z")
    with pytest.raises(DatasetError, match=r"images\.7z: cannot be extracted .*truncated or corrupt"):
        Long3DScene(other)


def _long3d_archive(folder: Path, name: str, frames: int) -> Path:
    """A scene as Long3D ships it: dense_cloud_map.pcd and images.7z holding images/scan_images/*.png."""
    import py7zr
    staging = folder.parent / f"{name}-staging"
    for i in range(frames):
        write_color(staging / "images" / "scan_images" / f"{i:06d}.png", solid(10 + 20 * i, 12, 16))
    scene = folder / name
    scene.mkdir(parents=True)
    with py7zr.SevenZipFile(scene / "images.7z", "w") as archive:
        archive.writeall(staging / "images", "images")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(1).uniform(-1, 1, (50, 3))))
    assert o3d.io.write_point_cloud(str(scene / "dense_cloud_map.pcd"), cloud)
    return scene


def test_long3d_archive_is_extracted_once_and_its_count_checked(tmp_path):
    scene = _long3d_archive(tmp_path, "Classroom", 3)
    reader = Long3DScene(scene)
    assert reader.image_dir == scene / "images" / "scan_images" and len(reader) == 3
    assert reader[2].rgb[0, 0, 0] == 50                         # the pixels of the archived frame
    assert reader.warnings == ["Long3D Classroom: 3 readable images, the protocol's 2128: metrics will not "
                               "be comparable with the paper's"]
    record = reader.image_dir / ".extracted.json"
    stamp = record.stat().st_mtime_ns
    again = Long3DScene(scene)                                  # complete extraction: not done twice
    assert again.image_dir == reader.image_dir and record.stat().st_mtime_ns == stamp
    assert not list(scene.glob(".extract.tmp-*"))


def test_long3d_truncated_archive_is_refused_and_leaves_nothing(tmp_path):
    scene = _long3d_archive(tmp_path, "library", 4)
    data = (scene / "images.7z").read_bytes()
    (scene / "images.7z").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        Long3DScene(scene)
    assert not (scene / "images").exists() and not list(scene.glob(".extract.tmp-*"))


def test_long3d_archive_on_a_read_only_mount_goes_to_the_cache(tmp_path, monkeypatch):
    import subprocess
    mount = tmp_path / "ro"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        scene = _long3d_archive(mount, "dormitory", 2)
        subprocess.run(["mount", "-o", "remount,ro", str(mount)], check=True)
        monkeypatch.setenv("GHOST_PIPE_CACHE", str(tmp_path / "cache"))
        reader = Long3DScene(scene)
        assert reader.image_dir.is_relative_to(tmp_path / "cache") and len(reader) == 2
        assert Long3DScene(scene).image_dir == reader.image_dir        # found again, not re-extracted
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


# ---------------------------------------------------------------- image folders and videos

def test_image_folder_natural_order(tmp_path):
    for i in (10, 2, 1):
        write_color(tmp_path / f"{i}.png", solid(i))
    (tmp_path / "readme.md").write_text("x")
    reader = open_sequence("images", tmp_path, max_frames=2)
    assert isinstance(reader, ImageFolder)
    assert [f.rgb[0, 0, 0] for f in reader] == [1, 2]
    assert len(ImageFolder(tmp_path)) == 3
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no images"):
        ImageFolder(empty)


def test_video_decodes_lazily_with_timestamps(tmp_path):
    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    for i in range(7):
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[..., 2] = 220  # BGR: red
        frame[:, : 8 * (i + 1), 1] = 255  # a growing green bar encodes the frame number
        writer.write(frame)
    writer.release()

    video = VideoFile(path, stride=2)
    assert len(video) == 4
    frames = list(video)
    assert [f.source_index for f in frames] == [0, 2, 4, 6]
    assert [f.timestamp for f in frames] == pytest.approx([0.0, 0.2, 0.4, 0.6])
    assert abs(int(frames[0].rgb[40, 60, 0]) - 220) < 12 and frames[0].rgb[40, 60, 2] < 12  # RGB order
    bar_widths = [int((f.rgb[24, :, 1] > 128).sum()) for f in frames]
    assert bar_widths == pytest.approx([8, 24, 40, 56], abs=2)
    assert len(list(VideoFile(path, max_frames=3))) == 3
    with pytest.raises(DatasetError, match="missing"):
        VideoFile(tmp_path / "none.mp4")
    (tmp_path / "bad.mp4").write_bytes(b"garbage" * 20)
    with pytest.raises(DatasetError, match="bad.mp4: cannot open video"):
        VideoFile(tmp_path / "bad.mp4")


# ---------------------------------------------------------------- model resolution (section 4)

def test_crop_resize_gives_the_published_intrinsics(tmp_path):
    seq, _ = make_seven_scenes(tmp_path, num_frames=1)
    frame = SevenScenesSequence(seq)[0]
    depth = np.tile(np.arange(640, dtype=np.float32) / 100 + 1, (480, 1))  # depth encodes the column
    frame.rgb, frame.depth = np.zeros((480, 640, 3), np.uint8), depth
    resized = crop_resize_frame(frame)
    assert resized.rgb.shape == (392, 518, 3) and resized.depth.shape == (392, 518)
    # Section 3: 7-Scenes at 518 x 392 is f = 428.750, c = (258.908, 195.908).
    np.testing.assert_allclose(resized.intrinsic[[0, 1, 0, 1], [0, 1, 2, 2]],
                               [428.750, 428.750, 258.908, 195.908], atol=5e-4)
    # Depth is resized with OpenCV's nearest neighbour, as the evaluators do: values are copied, never
    # blended; output column u' is source column floor((u' + 2) * 640 / 522) (2 = the final crop).
    source_columns = np.round((resized.depth[0] - 1) * 100).astype(int)
    np.testing.assert_array_equal(source_columns, np.floor((np.arange(518) + 2) * 640 / 522).astype(int))
