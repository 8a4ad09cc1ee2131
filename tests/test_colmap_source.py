"""The COLMAP export at the source resolution (issue 32): the input's own frames under their own names beside
cameras at their resolution, what a 3DGS trainer reads; checked against the synthetic scene's ground truth,
computed here from its own files (intrinsics.txt, frame-*.pose.txt), not from the pipeline's maps."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest
from PIL import Image

from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.stages.context import StageContext, StageError
from ghost_pipe.stages.decode import run_decode
from ghost_pipe.stages.inputs import DecodeParams
from ghost_pipe.stages.source_frames import write_source_frames
from tests.pipeline_support import cli, oracle_run

FRAMES = 4


def _matrix(image) -> np.ndarray:
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    return np.vstack([pose.matrix(), [0, 0, 0, 1]])


def _read(sparse, how: str) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    getattr(rec, how)(str(sparse))
    return rec


# Crop: a portrait 140 x 196 frame resized to 126 x 182 and cropped to 126 x 126 (28 rows off the top).
# Pad: a landscape 196 x 140 frame resized to 126 x 84 and padded to 126 x 126 (21 rows above).
@pytest.mark.parametrize("mode,size", [("crop", (140, 196)), ("pad", (196, 140))])
def test_oracle_points_reproject_into_the_source_frames_where_the_ground_truth_sees_them(tmp_path, mode, size):
    run_dir, scene = oracle_run(tmp_path, frames=FRAMES, scene_size=size, decode={"mode": mode}, until="fuse")
    result = cli("export", str(run_dir), "--format", "colmap", "--max-points", "4000")
    assert result.exit_code == 0, result.output
    out = run_dir / "export" / "colmap"
    seq = scene / "seq-01"
    K = np.loadtxt(seq / "intrinsics.txt")
    world_from_cam = [np.loadtxt(seq / f"frame-{i:06d}.pose.txt") for i in range(FRAMES)]
    width, height = size
    for how in ("read_binary", "read_text"):
        rec = _read(out / "sparse" / "0", how)
        assert rec.num_images() == rec.num_cameras() == FRAMES and 0 < rec.num_points3D() <= 4000
        xyz = np.array([p.xyz for p in rec.points3D.values()])
        # The points in the scene's own world (the run's world is frame 0's camera).
        X = (world_from_cam[0] @ np.c_[xyz, np.ones(len(xyz))].T).T
        for image_id, image in rec.images.items():
            i = image_id - 1
            assert image.name == f"frame-{i:06d}.color.png"
            # The source file itself (linked or copied), at the source size.
            exported = out / "images" / image.name
            assert exported.read_bytes() == (seq / image.name).read_bytes()
            assert cv2.imread(str(exported)).shape[:2] == (height, width)
            cam = rec.cameras[image.camera_id]
            assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", width, height)
            # The crop (or pad) undone: the scene's own principal point (COLMAP: pixel centres at +0.5).
            np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-6)
            in_cam = (np.linalg.inv(world_from_cam[i]) @ X.T).T[:, :3]
            seen = in_cam[:, 2] > 0.05
            true_px = (K @ in_cam[seen].T).T
            true_px = true_px[:, :2] / true_px[:, 2:] + 0.5
            inside = ((true_px >= 0) & (true_px <= [width, height])).all(axis=1)
            assert inside.sum() > 200, inside.sum()
            exported_cam = (_matrix(image) @ np.c_[xyz, np.ones(len(xyz))].T).T[seen][inside, :3]
            got = cam.img_from_cam(exported_cam)
            assert np.abs(got - true_px[inside]).max() < 1.0
    # The model-resolution model is still there on request: the decoded frames, the model's grid.
    result = cli("export", str(run_dir), "--format", "colmap", "--resolution", "model")
    assert result.exit_code == 0, result.output
    rec = _read(out / "sparse" / "0", "read_binary")
    assert {(c.width, c.height) for c in rec.cameras.values()} == {(126, 126)}
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{i:06d}.png" for i in range(FRAMES)]
    assert not (out / "source_cameras.txt").exists()


def test_a_videos_source_frames_are_its_frames_at_their_indices(tmp_path):
    """Decoded with a stride from source frame 1: frames 1, 3, 5 of the MP4, written as lossless PNG at the
    video's size, named by their source index, the pixels the video decodes to."""
    written = write_scene(tmp_path / "scene", 6, seed=2, width=96, height=72, video=True, gt_stride=8)
    run_decode(StageContext(tmp_path / "run"), written.video, "video", DecodeParams(width=56, start=1, stride=2))
    dest = tmp_path / "images"
    names = write_source_frames(tmp_path / "run", [0, 1, 2], dest)
    assert names == ["frame_000001.png", "frame_000003.png", "frame_000005.png"]
    assert sorted(p.name for p in dest.iterdir()) == names
    capture = cv2.VideoCapture(str(written.video))
    frames = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        frames.append(bgr)
    capture.release()
    for name, index in zip(names, (1, 3, 5)):
        png = cv2.imread(str(dest / name), cv2.IMREAD_UNCHANGED)
        assert png.shape == (72, 96, 3)
        # The same decoder here, so the same pixels; a reader that converts colour another way differs by rounding.
        assert np.abs(png.astype(int) - frames[index].astype(int)).mean() < 1.0
    # Two frames asked out of order come back in that order.
    assert write_source_frames(tmp_path / "run", [2, 0], tmp_path / "two") == ["frame_000005.png", "frame_000001.png"]


def test_image_files_are_linked_when_their_pixels_are_the_frames_else_written_upright(tmp_path):
    """A plain PNG is the frame: hard-linked. An EXIF-rotated JPEG (what a trainer reads ignores the tag) and a
    grey PNG (one channel) are not: written as the frame's RGB PNG. An input changed since decode is refused."""
    folder = tmp_path / "in"
    folder.mkdir()
    rng = np.random.default_rng(0)
    plain = rng.integers(0, 255, (90, 120, 3), np.uint8)
    cv2.imwrite(str(folder / "a.png"), plain)
    exif = Image.Exif()
    exif[0x0112] = 3                                   # orientation: rotated 180 degrees
    Image.fromarray(rng.integers(0, 255, (90, 120, 3), np.uint8)).save(folder / "b.jpg", exif=exif, quality=95)
    cv2.imwrite(str(folder / "c.png"), rng.integers(0, 255, (90, 120), np.uint8))
    run_decode(StageContext(tmp_path / "run"), folder, "images", DecodeParams(width=56))
    dest = tmp_path / "images"
    assert write_source_frames(tmp_path / "run", [0, 1, 2], dest) == ["a.png", "b.png", "c.png"]
    assert (dest / "a.png").stat().st_ino == (folder / "a.png").stat().st_ino
    upright = cv2.imread(str(folder / "b.jpg"))                       # OpenCV applies the orientation
    np.testing.assert_array_equal(cv2.imread(str(dest / "b.png"), cv2.IMREAD_UNCHANGED), upright)
    assert not np.array_equal(upright, cv2.imread(str(folder / "b.jpg"), cv2.IMREAD_UNCHANGED))
    assert cv2.imread(str(dest / "c.png"), cv2.IMREAD_UNCHANGED).shape == (90, 120, 3)
    # Another picture of the same size in place of the first frame, then the input gone: one line each.
    cv2.imwrite(str(folder / "a.png"), 255 - plain)
    with pytest.raises(StageError, match=r"a.png: source frame 0 is not the frame the run decoded .*--resolution "
                                         r"model exports the decoded frames"):
        write_source_frames(tmp_path / "run", [0], tmp_path / "again")
    folder.rename(tmp_path / "moved")
    with pytest.raises(StageError, match=r"in: input does not exist: the run.s input cannot be opened again"):
        write_source_frames(tmp_path / "run", [0], tmp_path / "again")


def test_resolution_is_refused_for_a_format_without_images():
    result = cli("export", "any-job", "--format", "tum", "--resolution", "model")
    assert result.exit_code == 2 and "--resolution chooses" in result.output and "tum has none" in result.output
