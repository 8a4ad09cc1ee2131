"""Per-frame known intrinsics (issue 31: a zooming video): `[input] intrinsics_file` as a table of one camera
per source frame (a CSV `frame,fx,fy,cx,cy` or a JSON list), each decoded frame's own camera carried onto the
model's grid, into the point maps and exactly into the exports; a missing row refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from ghost_pipe.datasets.calibration import CalibrationError, PerFrameIntrinsics, read_intrinsics_file
from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.stages.context import StageContext, StageError
from ghost_pipe.stages.decode import run_decode
from ghost_pipe.stages.inputs import DecodeParams

from tests.pipeline_support import cli, job_dict, write_job


def write_csv(path: Path, rows) -> Path:
    path.write_text("frame,fx,fy,cx,cy\n" + "".join(f"{i},{fx!r},{fy!r},{cx!r},{cy!r}\n" for i, fx, fy, cx, cy in rows))
    return path


def write_json(path: Path, rows) -> Path:
    path.write_text(json.dumps([dict(zip(("frame", "fx", "fy", "cx", "cy"), r)) for r in rows]))
    return path


def test_a_per_frame_csv_and_json_are_read_the_same(tmp_path):
    rows = [(0, 150.0, 151.5, 89.5, 99.25), (1, 165.0, 166.5, 89.5, 99.25), (7, 180.5, 182.0, 90.0, 100.0)]
    csv = read_intrinsics_file(write_csv(tmp_path / "zoom.csv", rows))
    as_json = read_intrinsics_file(write_json(tmp_path / "zoom.json", rows))
    assert isinstance(csv, PerFrameIntrinsics) and isinstance(as_json, PerFrameIntrinsics)
    assert sorted(csv.cameras) == [0, 1, 7]
    for i, fx, fy, cx, cy in rows:
        for table in (csv, as_json):
            c = table.camera_for(i)
            assert (c.fx, c.fy, c.cx, c.cy) == (fx, fy, cx, cy)
    assert csv.record() == as_json.record() and csv.record()["per_frame"]["rows"] == 3
    # A header-led CSV without the suffix is one too; a different camera is a different record.
    (tmp_path / "zoom.txt").write_text((tmp_path / "zoom.csv").read_text())
    assert read_intrinsics_file(tmp_path / "zoom.txt").record() == csv.record()
    assert read_intrinsics_file(write_csv(tmp_path / "b.csv", rows[:2])).record() != csv.record()
    with pytest.raises(CalibrationError, match=r"zoom.csv: no row for frame 3 \(and 1 more decoded frames\); a "
                                               r"per-frame table needs a row"):
        csv.check_covers([0, 1, 3, 4, 7])


@pytest.mark.parametrize("name,text,message", [
    ("header.csv", "frame,fx,fy,cx\n0,1,1,1\n", "a per-frame CSV's header is `frame,fx,fy,cx,cy`"),
    ("value.csv", "frame,fx,fy,cx,cy\n0,150,150,x,100\n", "row 2: cx = 'x' is not a number"),
    ("index.csv", "frame,fx,fy,cx,cy\n0.5,150,150,90,100\n", "row 2: frame = '0.5' is not a whole source frame"),
    ("twice.csv", "frame,fx,fy,cx,cy\n0,150,150,90,100\n0,151,150,90,100\n", "frame 0 has two rows"),
    ("neg.csv", "frame,fx,fy,cx,cy\n0,-150,150,90,100\n", "(frame 0): fx = -150.0 must be positive"),
    ("empty.csv", "frame,fx,fy,cx,cy\n", "a per-frame table with no rows"),
    ("keys.json", '[{"frame": 0, "fx": 150, "fy": 150, "cx": 90}]', "JSON list item 1 must have frame, fx, fy"),
])
def test_bad_per_frame_tables_say_what_is_wrong(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(CalibrationError) as info:
        read_intrinsics_file(path)
    assert str(info.value).startswith(str(path)) and message in str(info.value), str(info.value)
    assert "\n" not in str(info.value)


# ---- decode: each frame's own camera on the model's grid ---------------------------------------------------

# A portrait 150 x 200 source at width 126, crop: a resize and a crop on both axes, as in test_known_intrinsics.
SRC_W, SRC_H = 150, 200
ZOOM = (160.0, 184.0, 212.0, 245.0, 280.0)              # the focal of source frames 0..4: a zoom in
CX, CY = 74.6, 98.2
RAY = np.array([-0.12, 0.09, 1.0])                       # one fixed direction the dot lies on in every frame


def zoom_folder(folder: Path) -> None:
    """Five frames of a camera zooming in on a dark dot that lies on RAY: each frame's dot where its own focal
    puts it (so the frames differ, and only the right per-frame camera finds the dot on RAY)."""
    folder.mkdir()
    v, u = np.mgrid[0:SRC_H, 0:SRC_W].astype(np.float64)
    for i, f in enumerate(ZOOM):
        u_s, v_s = f * RAY[0] + CX, f * RAY[1] + CY
        dot = np.exp(-((u - u_s) ** 2 + (v - v_s) ** 2) / (2 * 3.0 ** 2))
        gray = np.round(255 * (1 - dot)).astype(np.uint8)
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.repeat(gray[:, :, None], 3, axis=2))


def test_a_zoom_decodes_with_each_frames_own_camera_on_the_model_grid(tmp_path):
    """Source frames 0, 2, 4 (stride 2) of a zoom, with a table that covers all five: each decoded frame's
    model-grid camera is its own row through the map, and it sees the dot on its ray."""
    from ghost_pipe.io.parquet_schemas import KNOWN_INTRINSICS_META, read_metadata
    from ghost_pipe.stages.intrinsics import known_model_intrinsics
    zoom_folder(tmp_path / "images")
    table = read_intrinsics_file(write_csv(tmp_path / "zoom.csv", [(i, f, f, CX, CY) for i, f in enumerate(ZOOM)]))
    summary = run_decode(StageContext(tmp_path / "run"), tmp_path / "images", "images",
                         DecodeParams(width=126, stride=2), table)
    assert summary["known_intrinsics"]["per_frame"] == 3 and summary["known_intrinsics"]["fx_range"] == [160.0, 280.0]
    meta = json.loads(read_metadata(tmp_path / "run" / "frames" / "frames.parquet")[KNOWN_INTRINSICS_META])
    assert meta["per_frame"]["fx"] == [ZOOM[0], ZOOM[2], ZOOM[4]] and (meta["width"], meta["height"]) == (150, 200)
    K = known_model_intrinsics(tmp_path / "run")
    scale, top = 126 / SRC_W, (round(SRC_H * 126 / SRC_W) - 126) // 2
    for index, source_index in enumerate((0, 2, 4)):
        f = ZOOM[source_index]
        expected = [[scale * f, 0, scale * (CX + 0.5) - 0.5], [0, scale * f, scale * (CY + 0.5) - 0.5 - top], [0, 0, 1]]
        np.testing.assert_allclose(K[index], expected, atol=1e-9)
        frame = cv2.imread(str(tmp_path / "run" / "frames" / "images" / f"{index:06d}.png"), cv2.IMREAD_GRAYSCALE)
        weight = 255.0 - frame.astype(np.float64)
        weight[weight < 4] = 0
        vm, um = np.mgrid[0:frame.shape[0], 0:frame.shape[1]].astype(np.float64)
        centroid = np.array([(weight * um).sum(), (weight * vm).sum()]) / weight.sum()
        np.testing.assert_allclose(centroid, (K[index] @ RAY)[:2] / (K[index] @ RAY)[2], atol=0.05)


def test_a_missing_row_at_decode_is_a_stage_error_naming_the_frame_and_the_file(tmp_path):
    zoom_folder(tmp_path / "images")
    table = read_intrinsics_file(write_csv(tmp_path / "zoom.csv", [(i, f, f, CX, CY) for i, f in enumerate(ZOOM[:3])]))
    with pytest.raises(StageError, match=rf"{tmp_path / 'zoom.csv'}: no row for frame 3; a per-frame table"):
        run_decode(StageContext(tmp_path / "run"), tmp_path / "images", "images", DecodeParams(width=126), table)
    assert not (tmp_path / "run" / "frames").exists()


# ---- a job: the CLI's refusal, the exports, the point maps, the report ------------------------------------

FRAMES, SIZE = 4, (140, 196)                           # a portrait 7-Scenes layout: crop on both axes
SCENE_ZOOM = [(i, 120.0 + 15.5 * i, 121.0 + 15.5 * i, 69.25 + 0.5 * i, 97.75 - 0.25 * i) for i in range(FRAMES + 2)]


@pytest.fixture(scope="module")
def zoom_run(tmp_path_factory):
    """An oracle run (exact depth, no model) of a synthetic scene with a per-frame table whose focal changes per
    frame; fuse unprojects the depth with the known cameras."""
    root = tmp_path_factory.mktemp("zoom-run")
    write_scene(root / "scene", FRAMES, seed=3, width=SIZE[0], height=SIZE[1], gt_stride=4)
    table = write_csv(root / "zoom.csv", SCENE_ZOOM)
    job = write_job(root / "zoom.toml", job_dict(
        "zoom", root / "scene" / "seq-01", kind="7scenes", input={"intrinsics_file": str(table)},
        model={"predictor": "oracle"}, stream={"chunk_size": 2}, fuse={"source": "depth", "conf_percentile": 0.0,
                                                                     "voxel_size": 0.05},
        mesh={"method": "tsdf", "voxel_size": 0.03}, evaluate={"max_frames": 2}))
    result = cli("run", str(job), "--root", str(root / "out"))
    assert result.exit_code == 0, result.output
    return root / "out" / "zoom", root


def test_a_missing_row_is_a_one_line_cli_error_before_anything_runs(tmp_path):
    write_scene(tmp_path / "scene", FRAMES, seed=3, width=SIZE[0], height=SIZE[1], gt_stride=4)
    table = write_json(tmp_path / "zoom.json", [r for r in SCENE_ZOOM if r[0] != 2])
    job = write_job(tmp_path / "zoom.toml", job_dict("zoom", tmp_path / "scene" / "seq-01", kind="7scenes",
                                                     input={"intrinsics_file": str(table)},
                                                     model={"predictor": "oracle"}))
    result = cli("run", str(job), "--root", str(tmp_path / "out"))
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert lines[-1].startswith("Error: ") and f"[input] intrinsics_file {table}: no row for frame 2;" in lines[-1]
    assert "Traceback" not in result.output
    assert not any((tmp_path / "out").glob("*/frames"))
    # A selection that leaves frame 2 out needs no row for it.
    result = cli("run", str(job), "--root", str(tmp_path / "out"), "--set", "decode.end=2", "--until", "decode")
    assert result.exit_code == 0, result.output


def _model_camera(fx, fy, cx, cy):
    """The source camera on the model's grid: 140 x 196 resized to 126 x 182 (the height to a multiple of 14), 28
    rows cropped off the top (as tests/test_colmap_source.py works it out)."""
    sx, sy, top = 126 / 140, 182 / 196, 28
    return [sx * fx, sy * fy, sx * (cx + 0.5) - 0.5, sy * (cy + 0.5) - 0.5 - top]


def test_colmap_and_nerfstudio_exports_carry_each_frames_own_camera(zoom_run):
    run_dir, _ = zoom_run
    for resolution in ("source", "model"):
        result = cli("export", str(run_dir), "--format", "colmap", "--resolution", resolution)
        assert result.exit_code == 0, result.output
        for read in ("read_binary", "read_text"):
            rec = pycolmap.Reconstruction()
            getattr(rec, read)(str(run_dir / "export" / "colmap" / "sparse" / "0"))
            assert rec.num_cameras() == rec.num_images() == FRAMES
            for image_id, image in rec.images.items():
                i, fx, fy, cx, cy = SCENE_ZOOM[image_id - 1]
                cam = rec.cameras[image.camera_id]
                if resolution == "source":     # the table's own numbers (COLMAP: pixel centres at +0.5)
                    assert (cam.model.name, cam.width, cam.height) == ("PINHOLE", *SIZE)
                    np.testing.assert_allclose(cam.params, [fx, fy, cx + 0.5, cy + 0.5], rtol=0, atol=1e-9)
                else:
                    m = _model_camera(fx, fy, cx, cy)
                    assert (cam.width, cam.height) == (126, 126)
                    np.testing.assert_allclose(cam.params, [m[0], m[1], m[2] + 0.5, m[3] + 0.5], rtol=0, atol=1e-6)
    result = cli("export", str(run_dir), "--format", "nerfstudio", "--resolution", "model")
    assert result.exit_code == 0, result.output
    data = json.loads((run_dir / "export" / "nerfstudio" / "transforms.json").read_text())
    assert len({f["fl_x"] for f in data["frames"]}) == FRAMES
    for i, f in enumerate(data["frames"]):
        m = _model_camera(*SCENE_ZOOM[i][1:])
        np.testing.assert_allclose([f["fl_x"], f["fl_y"], f["cx"], f["cy"]], [m[0], m[1], m[2] + 0.5, m[3] + 0.5],
                                   atol=1e-6)
        np.testing.assert_allclose([f["source_fl_x"], f["source_fl_y"], f["source_cx"], f["source_cy"]],
                                   [SCENE_ZOOM[i][1], SCENE_ZOOM[i][2], SCENE_ZOOM[i][3] + 0.5, SCENE_ZOOM[i][4] + 0.5],
                                   atol=1e-9)


def test_point_maps_and_the_report_use_each_frames_own_camera(zoom_run):
    from ghost_pipe.report.data import load_run
    from ghost_pipe.report.html import render
    from ghost_pipe.stages import refine_outputs, stream_outputs
    run_dir, _ = zoom_run
    seen = []
    for frame in refine_outputs.iter_frames(run_dir, stream_outputs.arrays_for("depth")):
        fx, fy, cx, cy = _model_camera(*SCENE_ZOOM[frame.frame_index][1:])
        np.testing.assert_allclose(frame.arrays["intrinsic"], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], atol=1e-9)
        seen.append(frame.frame_index)
    assert seen == list(range(FRAMES))
    summaries = {s: json.loads((run_dir / "manifests" / f"{s}.json").read_text())["summary"] for s in ("fuse", "mesh")}
    assert summaries["fuse"]["intrinsics"] == "known" and summaries["mesh"].get("intrinsics") == "known"
    page = render(load_run(run_dir), [])
    assert "Known intrinsics per frame from" in page and "relative error (median)" in page
    # The oracle predicts the scene's own camera: the known median beside it, and the per-frame error median.
    K = np.loadtxt(zoom_run[1] / "scene" / "seq-01" / "intrinsics.txt")
    fx = np.array([r[1] for r in SCENE_ZOOM[:FRAMES]])
    error = float(np.median(np.abs(K[0, 0] - fx) / fx))
    assert (f"<tr><th>fx</th><td class=\"num\">{np.median(fx):.6g}</td><td class=\"num\">{K[0, 0]:.6g}</td>"
            f"<td class=\"num\">{error:.2%}</td></tr>") in page


def test_a_per_frame_table_enters_the_decode_key(tmp_path):
    from ghost_pipe.jobs.backends.registry import make_executor
    from ghost_pipe.jobs.runner import Runner
    from ghost_pipe.jobs.spec import parse
    write_scene(tmp_path / "scene", 2, seed=3, width=SIZE[0], height=SIZE[1], gt_stride=4)

    def ident(path=None):
        data = job_dict("k", tmp_path / "scene" / "seq-01", kind="7scenes")
        if path:
            data["input"]["intrinsics_file"] = str(path)
        return Runner(tmp_path / "k", parse(data, "test", tmp_path), executor=make_executor()).stage_identity(
            record=False)["decode"]
    csv = ident(write_csv(tmp_path / "a.csv", SCENE_ZOOM))
    assert "intrinsics" not in ident() and csv["intrinsics"]["per_frame"]["rows"] == len(SCENE_ZOOM)
    assert ident(write_json(tmp_path / "a.json", SCENE_ZOOM)) == csv          # the same cameras: the same run
    assert ident(write_csv(tmp_path / "b.csv", SCENE_ZOOM[:-1])) != csv
