"""Known intrinsics ([input] intrinsics / intrinsics_file; datasets/calibration.py, stages/intrinsics.py): each
file format read, bad values refused in one line, the camera carried through decode's crop and resize onto the
same rays, used for the depth-unprojected point maps in the predicted poses, carried exactly by the exports and
compared in the report with the model's prediction."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from ghost_pipe.datasets.calibration import CalibrationError, KnownIntrinsics, from_values, read_intrinsics_file
from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.stages.context import StageContext
from ghost_pipe.stages.decode import run_decode
from ghost_pipe.stages.inputs import DecodeParams

from tests.pipeline_support import cli, job_dict, write_job

# A portrait source (180 x 200) decoded at width 126 in crop mode: resized by 0.7 to 126 x 140, then 7 rows
# cropped off the top (and bottom) to 126 x 126: a scale and an offset on both axes.
SRC_W, SRC_H, WIDTH = 180, 200, 126
SCALE, TOP = WIDTH / SRC_W, 7


def expected_model_camera(fx, fy, cx, cy):
    """The source camera on the model's grid, worked out here from the resize and crop above (pixel centres at
    integers: a resize scales pixel corners, so a centre u goes to s (u + 0.5) - 0.5)."""
    return (SCALE * fx, SCALE * fy, SCALE * (cx + 0.5) - 0.5, SCALE * (cy + 0.5) - 0.5 - TOP)


# ---- file formats -------------------------------------------------------------------------------------------

def test_each_calibration_file_format_is_read(tmp_path):
    """COLMAP cameras.txt (principal point at +0.5 there), a 3x3 matrix, a JSON object: pixels at the source
    resolution, pixel centres at integers."""
    colmap = tmp_path / "cameras.txt"
    colmap.write_text("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                      "# Number of cameras: 1\n3 PINHOLE 640 480 500.5 501.25 320.5 240.25\n")
    k = read_intrinsics_file(colmap)
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height, k.warnings) == (500.5, 501.25, 320.0, 239.75, 640, 480, ())
    simple = tmp_path / "simple.txt"
    simple.write_text("1 SIMPLE_PINHOLE 640 480 512 319.5 239.5\n")
    k = read_intrinsics_file(simple)
    assert (k.fx, k.fy, k.cx, k.cy) == (512.0, 512.0, 319.0, 239.0)
    opencv = tmp_path / "opencv.txt"
    opencv.write_text("1 OPENCV 640 480 500 500 320 240 -0.1 0.01 0 0\n")
    k = read_intrinsics_file(opencv)
    assert (k.fx, k.cx) == (500.0, 319.5)
    assert len(k.warnings) == 1 and "distortion (k1 = -0.1, k2 = 0.01) is ignored" in k.warnings[0]
    opencv.write_text("1 OPENCV 640 480 500 500 320 240 0 0 0 0\n")
    assert read_intrinsics_file(opencv).warnings == ()       # no distortion: nothing ignored
    matrix = tmp_path / "K.txt"
    matrix.write_text("500.5 0 320.25\n0 501 240.75\n0 0 1\n")
    k = read_intrinsics_file(matrix)
    assert (k.fx, k.fy, k.cx, k.cy, k.width) == (500.5, 501.0, 320.25, 240.75, None)
    as_json = tmp_path / "camera.json"
    as_json.write_text(json.dumps({"fx": 500.5, "fy": 501, "cx": 320.25, "cy": 240.75, "width": 640, "height": 480}))
    k = read_intrinsics_file(as_json)
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (500.5, 501.0, 320.25, 240.75, 640, 480)
    # The values identify the camera, not the file they came from.
    assert read_intrinsics_file(matrix).record() == from_values([500.5, 501, 320.25, 240.75]).record()


@pytest.mark.parametrize("name,text,message", [
    ("two.txt", "1 PINHOLE 640 480 500 500 320 240\n2 PINHOLE 640 480 400 400 320 240\n",
     "2 cameras (ids 1, 2); known intrinsics are one camera"),
    ("radial.txt", "1 SIMPLE_RADIAL 640 480 500 320 240 0.1\n", "camera model SIMPLE_RADIAL is not supported"),
    ("short.txt", "1 PINHOLE 640 480 500 500 320\n", "a PINHOLE camera line is `CAMERA_ID PINHOLE WIDTH HEIGHT"),
    ("skew.txt", "500 3 320\n0 500 240\n0 0 1\n", "not a pinhole camera matrix"),
    ("rows.txt", "500 0 320\n0 500 240\n", "3 rows of 3 numbers"),
    ("empty.txt", "# nothing\n", "no camera in the file"),
    ("bad.json", '{"fx": 500, "fy": 500, "cx": 320}', "missing cy"),
    ("neg.json", '{"fx": -500, "fy": 500, "cx": 320, "cy": 240}', "fx = -500.0 must be positive"),
])
def test_bad_calibration_files_say_what_is_wrong(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CalibrationError, match=None) as info:
        read_intrinsics_file(path)
    assert str(info.value).startswith(str(path)) and message in str(info.value)
    assert "\n" not in str(info.value)


def test_a_calibration_must_fit_the_source_frames():
    k = KnownIntrinsics(500, 500, 320, 240, "cams", 640, 480)
    k.check_frame(640, 480)
    with pytest.raises(CalibrationError, match=r"for 640x480 images, the input's frames are 320x240: give intrinsics "
                                              r"at the source resolution \(scale fx and cx by 0.5"):
        k.check_frame(320, 240)
    with pytest.raises(CalibrationError, match=r"cx = 700.0 is outside the input's frames \(640x480"):
        KnownIntrinsics(500, 500, 700, 240, "cams").check_frame(640, 480)


# ---- through the CLI: one-line errors, exit code 2 ----------------------------------------------------------

@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A synthetic room (exact camera in scene.json) as a portrait video, SRC_W x SRC_H, 4 frames."""
    root = tmp_path_factory.mktemp("known")
    written = write_scene(root / "scene", 4, seed=3, width=SRC_W, height=SRC_H, video=True, gt_stride=4)
    K = np.asarray(json.loads((root / "scene" / "scene.json").read_text())["intrinsic"])
    return written.video, tuple(float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


TINY = ("--set", "model.preset=tiny", "--set", "model.seed=1", "--set", "model.threads=1",
        "--set", "model.device=cpu", "--set", "decode.width=126", "--set", "stream.chunk_size=2")


def test_bad_intrinsics_are_one_line_errors_from_the_cli(scene, tmp_path):
    video, _ = scene
    two = tmp_path / "cameras.txt"
    two.write_text("1 PINHOLE 180 200 150 150 90 100\n2 PINHOLE 180 200 150 150 90 100\n")
    other = tmp_path / "other.txt"
    other.write_text("1 PINHOLE 360 400 300 300 180 200\n")
    cases = [
        (["input.intrinsics=[-150, 150, 90, 100]"], "[input] intrinsics: fx = -150.0 must be positive"),
        (["input.intrinsics=[150, 150, 90]"], "[input] intrinsics must be four numbers [fx, fy, cx, cy]"),
        (["input.intrinsics=[150, 150, 400, 100]"],
         "[input] intrinsics: cx = 400.0 is outside the input's frames (180x200"),
        ([f"input.intrinsics_file={tmp_path / 'missing.txt'}"],
         f"[input] intrinsics_file {tmp_path / 'missing.txt'}: intrinsics file not found"),
        ([f"input.intrinsics_file={two}"], f"[input] intrinsics_file {two}: 2 cameras (ids 1, 2)"),
        ([f"input.intrinsics_file={other}"], "the calibration is for 360x400 images, the input's frames are 180x200"),
        (["input.intrinsics=[150, 150, 90, 100]", f"input.intrinsics_file={other}"],
         "[input] give intrinsics or intrinsics_file, not both"),
    ]
    for overrides, message in cases:
        sets = [arg for o in overrides for arg in ("--set", o)]
        result = cli("run", str(video), "--root", str(tmp_path / "out"), *TINY, *sets)
        assert result.exit_code == 2, (overrides, result.output)
        lines = result.output.strip().splitlines()
        assert lines[-1].startswith("Error: ") and message in lines[-1], (overrides, result.output)
        assert "Traceback" not in result.output
    assert not any((tmp_path / "out").glob("*/frames"))       # refused before anything ran


# ---- the crop and resize: the same rays --------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["crop", "pad", "eval"])
def test_the_known_camera_on_the_model_grid_sees_each_pixel_on_its_source_ray(tmp_path, mode):
    """A dark Gaussian dot drawn at a sub-pixel position of a 150 x 200 image, decoded by the real preprocessing:
    the dot's centroid in the decoded frame, unprojected with the model-grid known camera, lies on the ray of
    its source position under the source camera. Independent of the pixel map's formula: it measures where the
    resampling put the dot."""
    from ghost_pipe.stages.intrinsics import known_model_intrinsics
    folder = tmp_path / "images"
    folder.mkdir()
    h, w, sigma = 200, 150, 3.0
    u_s, v_s = 71.3, 93.7
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    dot = np.exp(-((u - u_s) ** 2 + (v - v_s) ** 2) / (2 * sigma ** 2))
    gray = np.round(255 * (1 - dot)).astype(np.uint8)          # white page, dark dot: padding (white) weighs 0
    cv2.imwrite(str(folder / "dot.png"), np.repeat(gray[:, :, None], 3, axis=2))
    known = KnownIntrinsics(160.0, 170.0, 74.6, 98.2, "test")
    summary = run_decode(StageContext(tmp_path / "run"), folder, "images", DecodeParams(width=126, mode=mode), known)
    assert summary["known_intrinsics"]["fx"] == 160.0 and summary["known_intrinsics"]["width"] == w
    K = known_model_intrinsics(tmp_path / "run")[0]
    frame = cv2.imread(str(tmp_path / "run" / "frames" / "images" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    weight = 255.0 - frame.astype(np.float64)
    weight[weight < 4] = 0                                      # quantisation noise of the white page
    vm, um = np.mgrid[0:frame.shape[0], 0:frame.shape[1]].astype(np.float64)
    centroid = np.array([(weight * um).sum(), (weight * vm).sum()]) / weight.sum()
    ray = np.linalg.inv(known.matrix()) @ np.array([u_s, v_s, 1.0])
    on_model_grid = (K @ ray)[:2] / (K @ ray)[2]
    np.testing.assert_allclose(centroid, on_model_grid, atol=0.03)
    # And the model-grid camera unprojects the centroid onto the source ray (directions agree).
    back = np.linalg.inv(K) @ np.array([*centroid, 1.0])
    assert np.degrees(np.arccos(np.dot(back, ray) / np.linalg.norm(back) / np.linalg.norm(ray))) < 0.02


def test_known_intrinsics_refuse_frames_of_two_sizes(tmp_path):
    """Images of 150 x 200 and 120 x 160 decode to the same model size, but a camera in pixels fits one of them."""
    from ghost_pipe.stages.context import StageError
    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.full((200, 150, 3), 128, np.uint8))
    cv2.imwrite(str(folder / "b.png"), np.full((160, 120, 3), 128, np.uint8))
    with pytest.raises(StageError, match=r"b.png: frame 1 is 120x160, the first 150x200: known intrinsics \(test\) "
                                         r"are for one source size"):
        run_decode(StageContext(tmp_path / "run"), folder, "images", DecodeParams(width=126),
                   KnownIntrinsics(160.0, 170.0, 74.6, 98.2, "test"))
    assert not (tmp_path / "run" / "frames").exists()


def test_the_known_camera_on_the_model_grid_is_the_evaluators_gt_transform(tmp_path):
    """A 7-Scenes-layout frame with GT intrinsics: the known camera (= its GT) through decode's map equals the
    GT intrinsics as the evaluator moves them (stages.evaluate.gt_at_model_resolution, crop_resize_frame); no
    camera given, none recorded; a camera's warnings are said."""
    from ghost_pipe.datasets.crop_resize import crop_resize_frame
    from ghost_pipe.io.parquet_schemas import KNOWN_INTRINSICS_META, read_metadata
    from ghost_pipe.stages.inputs import model_size, open_source
    from ghost_pipe.stages.evaluate import gt_at_model_resolution
    from ghost_pipe.stages.intrinsics import known_model_intrinsics
    write_scene(tmp_path / "scene", 1, seed=5, width=200, height=150)
    source, _ = open_source(tmp_path / "scene" / "seq-01", "7scenes")
    frame = source[0]
    G = frame.intrinsic
    known = KnownIntrinsics(G[0, 0], G[1, 1], G[0, 2], G[1, 2], "gt")
    for mode, width in (("crop", 126), ("crop", 70), ("pad", 126), ("eval", 126)):
        p = DecodeParams(width=width, mode=mode)
        run = tmp_path / f"{mode}-{width}"
        run_decode(StageContext(run), tmp_path / "scene" / "seq-01", "7scenes", p, known)
        height, model_w = model_size(frame.width, frame.height, p)
        expected = (crop_resize_frame(frame, model_w, height).intrinsic if mode == "eval"
                    else gt_at_model_resolution(frame, p, height, model_w)[1])
        np.testing.assert_allclose(known_model_intrinsics(run)[0], expected, atol=1e-6)
    # Without known intrinsics frames.parquet carries no trace of them (its bytes are what they were).
    run_decode(StageContext(tmp_path / "none"), tmp_path / "scene" / "seq-01", "7scenes", DecodeParams(width=126))
    assert KNOWN_INTRINSICS_META not in read_metadata(tmp_path / "none" / "frames" / "frames.parquet")
    assert known_model_intrinsics(tmp_path / "none") is None
    # What a calibration file's camera ignored (an OPENCV camera's distortion) is said when decode uses it.
    warned: list[str] = []
    ignored = KnownIntrinsics(G[0, 0], G[1, 1], G[0, 2], G[1, 2], "cams.txt", warnings=("distortion is ignored",))
    run_decode(StageContext(tmp_path / "warn", warn=warned.append), tmp_path / "scene" / "seq-01", "7scenes",
               DecodeParams(width=126), ignored)
    assert warned == ["distortion is ignored"]


# ---- a job with known intrinsics ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def known_run(scene, tmp_path_factory):
    """The tiny random model (its predicted intrinsics are far off) on the synthetic video, with the scene's
    true camera given as known intrinsics at the source resolution; fuse unprojects the depth. The camera
    head's poses (`[track] source = "head"`): what these tests check is the known camera in the model's pose
    (tests/test_track.py tracks with a known camera's K)."""
    video, camera = scene
    root = tmp_path_factory.mktemp("known-run")
    job = write_job(root / "known.toml", job_dict(
        "known", video, kind="video", input={"intrinsics": list(camera)},
        fuse={"source": "depth", "conf_percentile": 0.0}, track={"source": "head"}))
    result = cli("run", str(job), "--root", str(root / "out"))
    assert result.exit_code == 0, result.output
    return root / "out" / "known", root / "out", camera


def _export(out_root, fmt, *extra):
    result = cli("export", "known", "--format", fmt, "--root", str(out_root), *extra)
    assert result.exit_code == 0, result.output
    return out_root / "known" / "export" / fmt


def test_colmap_and_nerfstudio_exports_carry_exactly_the_known_intrinsics(known_run, scene):
    """COLMAP at the source resolution (the default: the video's frames, the given numbers themselves) and
    at the model's (the known camera on its grid); nerfstudio with both."""
    run_dir, out_root, camera = known_run
    fx, fy, cx, cy = expected_model_camera(*camera)
    capture = cv2.VideoCapture(str(scene[0]))
    source_frames = [capture.read()[1] for _ in range(4)]
    capture.release()
    given = [camera[0], camera[1], camera[2] + 0.5, camera[3] + 0.5]               # COLMAP: pixel centres at +0.5
    for resolution, size, params in (("source", (SRC_W, SRC_H), given),
                                     ("model", (WIDTH, WIDTH), [fx, fy, cx + 0.5, cy + 0.5])):
        colmap = _export(out_root, "colmap", "--resolution", resolution)
        for read in ("read_binary", "read_text"):
            rec = pycolmap.Reconstruction()
            getattr(rec, read)(str(colmap / "sparse" / "0"))
            assert rec.num_cameras() == rec.num_images() == 4
            for cam in rec.cameras.values():
                assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", *size)
                np.testing.assert_allclose(cam.params, params, rtol=0, atol=1e-9 if resolution == "source" else 1e-6)
        names = sorted(image.name for image in rec.images.values())
        assert sorted(p.name for p in (colmap / "images").iterdir()) == names
        if resolution == "source":
            # A video's frames, at its size, named by their index in it, as it decodes them.
            assert names == [f"frame_{i:06d}.png" for i in range(4)]
            for name, frame in zip(names, source_frames):
                png = cv2.imread(str(colmap / "images" / name))
                assert png.shape == (SRC_H, SRC_W, 3) and np.abs(png.astype(int) - frame.astype(int)).mean() < 1.0
    data = json.loads((_export(out_root, "nerfstudio", "--resolution", "model") / "transforms.json").read_text())
    np.testing.assert_allclose([data["fl_x"], data["fl_y"], data["cx"], data["cy"]], [fx, fy, cx + 0.5, cy + 0.5],
                               atol=1e-6)
    for f in data["frames"]:
        np.testing.assert_allclose([f["fl_x"], f["fl_y"], f["cx"], f["cy"]], [fx, fy, cx + 0.5, cy + 0.5], atol=1e-6)
        np.testing.assert_allclose([f["source_fl_x"], f["source_fl_y"], f["source_cx"], f["source_cy"]],
                                   [camera[0], camera[1], camera[2] + 0.5, camera[3] + 0.5], atol=1e-9)


def _unproject(depth, K, cam_from_world):
    """World points of a z-depth map, written out here: pixel (u, v) -> d ((u - cx) / fx, (v - cy) / fy, 1)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = depth.astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], axis=-1).reshape(-1, 3)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return (R.T @ (cam - t).T).T


def test_point_maps_use_the_known_camera_in_the_predicted_pose(known_run):
    """The depth source's world points: the known camera in the model's pose (an unprojection written here),
    not the model's own camera; the fused cloud lies on those points, not on the predicted-camera ones."""
    import open3d as o3d
    from ghost_pipe.stages import refine_outputs, stream_outputs
    run_dir, _, camera = known_run
    assert refine_outputs.load(run_dir) is None                 # 4 frames: refine leaves the poses as streamed
    fx, fy, cx, cy = expected_model_camera(*camera)
    K_known = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    known_pts, predicted_pts = [], []
    raw = {f.frame_index: f for f in stream_outputs.iter_frames(run_dir, ("depth", "cam_from_world", "intrinsic"))}
    for frame in refine_outputs.iter_frames(run_dir, stream_outputs.arrays_for("depth")):
        points, _ = frame.world_points("depth")
        a = raw[frame.frame_index].arrays
        np.testing.assert_allclose(frame.arrays["intrinsic"], K_known, atol=1e-9)
        expected = _unproject(a["depth"], K_known, a["cam_from_world"])
        np.testing.assert_allclose(points, expected, rtol=1e-9, atol=1e-9)
        known_pts.append(expected)
        with np.errstate(invalid="ignore", divide="ignore"):
            predicted_pts.append(_unproject(a["depth"], a["intrinsic"], a["cam_from_world"]))
        assert not np.allclose(a["intrinsic"], K_known, rtol=0.05)     # the tiny model's camera is far off
    known_cloud = np.concatenate(known_pts)
    predicted_cloud = np.concatenate(predicted_pts)
    predicted_cloud = predicted_cloud[np.isfinite(predicted_cloud).all(axis=1)]
    fused = o3d.t.io.read_point_cloud(str(run_dir / "fused.ply")).point.positions.numpy().astype(np.float64)
    voxel = json.loads((run_dir / "manifests" / "fuse.json").read_text())["summary"]["voxel_size"]

    def nearest(cloud):
        tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud)))
        return np.array([np.sqrt(tree.search_knn_vector_3d(p, 1)[2][0]) for p in fused[::7]])
    # A voxel's mean lies in its voxel, within a diagonal of a point that fell into it.
    assert np.all(nearest(known_cloud) <= np.sqrt(3) * voxel + 1e-6)
    assert np.mean(nearest(predicted_cloud) <= np.sqrt(3) * voxel) < 0.1      # 0.001 when written
    manifests = {s: json.loads((run_dir / "manifests" / f"{s}.json").read_text())["summary"] for s in ("fuse", "mesh")}
    assert manifests["fuse"]["intrinsics"] == "known" and manifests["mesh"].get("intrinsics") == "known"


def test_report_compares_the_known_and_predicted_intrinsics(known_run):
    """The report's page (its figures aside: drawing them is the report tests' business) puts the known camera
    beside the median of the model's, with the relative error."""
    import pyarrow.dataset as ds
    from ghost_pipe.report.data import load_run
    from ghost_pipe.report.html import render
    run_dir, out_root, camera = known_run
    page = render(load_run(run_dir), [])
    assert '<h2 id="intrinsics">Camera intrinsics</h2>' in page
    table = ds.dataset(run_dir / "stream" / "parts", format="parquet").to_table()
    for name, value in zip(("fx", "fy", "cx", "cy"), camera):
        column = table.column(f"{name}_src_px").to_numpy()
        predicted = float(np.median(column[np.isfinite(column)]))
        row = (f"<tr><th>{name}</th><td class=\"num\">{value:.6g}</td><td class=\"num\">{predicted:.6g}</td>"
               f"<td class=\"num\">{abs(predicted - value) / value:.2%}</td></tr>")
        assert row in page, row


def test_intrinsics_enter_the_decode_key_only_when_given(scene, tmp_path):
    from ghost_pipe.jobs.backends.registry import make_executor
    from ghost_pipe.jobs.runner import Runner
    from ghost_pipe.jobs.spec import parse
    video, camera = scene
    matrix = tmp_path / "K.txt"
    np.savetxt(matrix, np.array([[camera[0], 0, camera[2]], [0, camera[1], camera[3]], [0, 0, 1]]))

    def keys(**inp):
        data = job_dict("k", video, kind="video")
        data["input"].update(inp)
        runner = Runner(tmp_path / "k", parse(data, "test", tmp_path), executor=make_executor())
        return runner.stage_keys(record=False), runner.stage_identity(record=False)["decode"]
    plain, plain_ident = keys()
    given, given_ident = keys(intrinsics=list(camera))
    from_file, _ = keys(intrinsics_file=str(matrix))
    assert "intrinsics" not in plain_ident and given_ident["intrinsics"] == dict(zip(("fx", "fy", "cx", "cy"), camera))
    assert all(plain[s] != given[s] for s in plain)            # decode re-runs, and everything after it
    assert from_file == given                                   # the same camera from a file: the same run
