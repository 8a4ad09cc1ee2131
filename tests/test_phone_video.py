"""Video as phones write it (issue 31), on real files written here with PyAV's encoders: a portrait video
stored landscape with a display matrix comes out upright; a variable-frame-rate video keeps its presentation
timestamps in frames.parquet and the TUM export; [decode] start_s / end_s / fps select by those times; the
codecs the README names decode (HEVC among them); a codec nothing can decode is one clear line."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from ghost_pipe.datasets.frame import DatasetError
from ghost_pipe.datasets.sampling import nearest_to_grid
from ghost_pipe.datasets.video import VideoFile
from ghost_pipe.stages.inputs import DecodeParams, select_indices

from pipeline_support import BUILDING, cli

# The tiny random model at 126 px, one thread, two-frame chunks: the machinery, quickly (as test_run_inputs).
TINY = ("--set", "model.preset=tiny", "--set", "model.seed=1", "--set", "model.threads=1",
        "--set", "model.device=cpu", "--set", "decode.width=126", "--set", "stream.chunk_size=2")
# Irregular presentation times (ms), as a phone's variable frame rate writes them: bursts and gaps.
VFR_MS = [0, 40, 100, 130, 300, 310, 500, 620, 900, 1000, 1050, 1400]


def write_video(path: Path, images: list[np.ndarray], *, codec: str = "libx264", times_ms: list[int] | None = None,
                rotation: float = 0, hflip: bool = False, vflip: bool = False, pix_fmt: str = "yuv420p",
                rate: int = 30, options: dict | None = None) -> Path:
    """`images` (RGB uint8, as stored: the coded orientation) encoded into `path`; `times_ms`: each frame's
    presentation time, else 1/rate apart; `rotation` (counter-clockwise degrees) and the flips go into the
    container's display matrix, as a phone's camera writes it."""
    height, width = images[0].shape[:2]
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=rate, options=options or {})
        stream.width, stream.height, stream.pix_fmt = width, height, pix_fmt
        if times_ms is not None:
            stream.time_base = stream.codec_context.time_base = Fraction(1, 1000)
        if rotation or hflip or vflip:
            stream.set_display_rotation(rotation, hflip=hflip, vflip=vflip)
        for i, image in enumerate(images):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = (times_ms[i], Fraction(1, 1000)) if times_ms else (i, Fraction(1, rate))
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def scene(count: int, height: int = 120, width: int = 160, seed: int = 0) -> list[np.ndarray]:
    """Smooth random images panning sideways: something a model and an encoder both take as a scene."""
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (width, height),
                      interpolation=cv2.INTER_CUBIC)
    return [np.roll(base, 3 * i, axis=1) for i in range(count)]


def portrait_upright(height: int = 96, width: int = 64) -> np.ndarray:
    """The picture as the person filming saw it: red across the top, green down the left side below it."""
    image = np.full((height, width, 3), 128, np.uint8)
    image[: height // 6] = (255, 0, 0)
    image[height // 6:, : width // 6] = (0, 255, 0)
    return image


def stored(upright: np.ndarray, rotation: int, hflip: bool, vflip: bool) -> np.ndarray:
    """What the camera stores for a display matrix of `rotation` (counter-clockwise) then the flips: the
    inverse of showing it."""
    image = upright[::-1] if vflip else upright
    image = image[:, ::-1] if hflip else image
    return np.ascontiguousarray(np.rot90(image, -rotation // 90))


def looks_upright(rgb: np.ndarray, height: int = 96, width: int = 64) -> bool:
    top, left = rgb[: height // 6 - 3], rgb[height // 6 + 3:, : width // 6 - 3]
    rest = rgb[height // 6 + 3:, width // 6 + 3:]
    red, green = np.array([255, 0, 0]), np.array([0, 255, 0])
    return (rgb.shape == (height, width, 3) and np.abs(top - red).mean() < 25
            and np.abs(left - green).mean() < 25 and np.abs(rest.astype(int) - 128).mean() < 25)


# ---------------------------------------------------------------- rotation


@pytest.mark.parametrize("rotation, hflip, vflip", [
    (-90, False, False),   # a phone held upright: stored landscape, shown turned a quarter clockwise
    (90, False, False),    # held the other way
    (180, False, False),   # upside down
    (0, True, False),      # a mirrored front camera
    (0, False, True),
    (90, True, False),
])
def test_a_video_with_a_display_matrix_comes_out_upright(tmp_path, rotation, hflip, vflip):
    upright = portrait_upright()
    coded = stored(upright, rotation, hflip, vflip)
    assert coded.shape[:2] != upright.shape[:2] or rotation % 180 == 0
    path = write_video(tmp_path / "portrait.mp4", [coded] * 3, rotation=rotation, hflip=hflip, vflip=vflip,
                       options={"qp": "0"}, pix_fmt="yuv444p")
    video = VideoFile(path)
    assert (video.width, video.height) == (64, 96)
    if not (hflip or vflip):
        assert video.rotation_deg == (-rotation) % 360           # clockwise, as ffprobe's "rotation of -90"
    assert video.mirrored == (hflip != vflip)
    frames = list(video)
    assert len(frames) == 3 and all(looks_upright(f.rgb) for f in frames)
    assert not looks_upright(coded) or (rotation, hflip, vflip) == (0, False, False)


def test_a_portrait_phone_video_is_decoded_upright_by_the_pipeline(tmp_path):
    """The decode stage's PNGs and frames.parquet carry the upright frame: 112 x 168 (portrait); in pad mode
    (the whole frame kept) the model's input has the padding at its sides and the red band at its top."""
    upright = portrait_upright(height=168, width=112)
    coded = stored(upright, -90, False, False)                    # landscape 168 wide, 112 high, as stored
    video = write_video(tmp_path / "IMG_0042.mp4", [coded] * 4, rotation=-90, options={"qp": "0"},
                        pix_fmt="yuv444p")
    root = tmp_path / "out"
    done = cli("run", str(video), "--root", str(root), "--until", "decode", *TINY, "--set", "decode.width=112",
               "--set", 'decode.mode="pad"')
    assert done.exit_code == 0, done.output
    assert "(4 frames decoded)" in done.output.splitlines()[-1]    # no stream ran: decode's count, not "?"
    frames = pq.read_table(root / "IMG_0042" / "frames" / "frames.parquet")
    assert set(frames.column("orig_width_px").to_pylist()) == {112}
    assert set(frames.column("orig_height_px").to_pylist()) == {168}
    png = cv2.cvtColor(cv2.imread(str(root / "IMG_0042" / frames.column("image_path")[0].as_py())),
                       cv2.COLOR_BGR2RGB).astype(int)
    assert png.shape == (112, 112, 3)
    assert np.abs(png[:, :10] - 255).mean() < 5 and np.abs(png[:, -10:] - 255).mean() < 5   # padded sides
    assert np.abs(png[:12, 40:72] - (255, 0, 0)).mean() < 30      # the marker drawn at the top is at the top
    assert np.abs(png[-12:, 40:72] - 128).mean() < 30


@pytest.mark.parametrize("rotation, hflip", [(-90, False), (90, False), (90, True)])
def test_a_calibration_of_the_stored_frames_is_refused_with_the_upright_camera(tmp_path, rotation, hflip):
    """A phone calibrated in its sensor's landscape, filming portrait: the cameras.txt is for 96x64, the
    frames decode 64x96. The error gives the upright frames' camera, which is checked here by where the pixel
    at the calibration's principal point lands in the upright frame; with a flip in the matrix it says what
    to do without numbers."""
    u0, v0, fx, fy = 70, 20, 100.0, 110.0
    coded = np.full((64, 96, 3), 40, np.uint8)
    coded[v0, u0] = 255                                           # the stored frame's principal point
    video = write_video(tmp_path / "IMG_0007.mp4", [coded] * 3, rotation=rotation, hflip=hflip,
                        options={"qp": "0"}, pix_fmt="yuv444p")
    cameras = tmp_path / "cameras.txt"
    cameras.write_text(f"1 PINHOLE 96 64 {fx} {fy} {u0 + 0.5} {v0 + 0.5}\n")       # COLMAP: centres at +0.5
    root = str(tmp_path / "out")
    done = cli("plan", str(video), "--root", root, *TINY, "--set", f'input.intrinsics_file="{cameras}"')
    assert done.exit_code == 2 and "Traceback" not in done.output
    last = done.output.strip().splitlines()[-1]
    assert "for 96x64 images, the input's frames are 64x96: the same size turned a quarter" in last
    if hflip:
        assert "fx and fy swap" in last and "intrinsics = [" not in last
        return
    values = [float(v) for v in last.split("intrinsics = [")[1].split("]")[0].split(",")]
    upright = next(iter(VideoFile(video))).rgb[..., 0].astype(int)
    v1, u1 = np.unravel_index(np.argmax(upright), upright.shape)
    assert values == [fy, fx, u1, v1]                             # focal lengths swap, the point turns with it
    given = "input.intrinsics=[" + ", ".join(map(str, values)) + "]"
    assert cli("run", str(video), "--root", root, "--until", "decode", *TINY, "--set", given).exit_code == 0


# ---------------------------------------------------------------- variable frame rate


def test_variable_frame_rate_timestamps_reach_frames_parquet_and_the_tum_export(tmp_path):
    video = write_video(tmp_path / "vfr.mp4", scene(len(VFR_MS)), times_ms=VFR_MS)
    expected = [ms / 1000 for ms in VFR_MS]
    assert [f.timestamp for f in VideoFile(video)] == expected           # exact: PTS x time_base
    assert VideoFile(video).timestamps() == expected                     # from the packets, no decoding
    root = tmp_path / "out"
    done = cli("run", str(video), "--root", str(root), "--until", "stream", *TINY)
    assert done.exit_code == 0, done.output
    frames = pq.read_table(root / "vfr" / "frames" / "frames.parquet")
    assert frames.column("timestamp_s").to_pylist() == expected         # never index / fps
    parts = pq.read_table(root / "vfr" / "stream" / "parts").sort_by("frame_index")
    assert parts.column("timestamp_s").to_pylist() == expected          # the stream's rows too
    exported = cli("export", "vfr", "--format", "tum", "--root", str(root))
    assert exported.exit_code == 0, exported.output
    lines = [line for line in (root / "vfr" / "export" / "tum" / "trajectory.txt").read_text().splitlines()
             if not line.startswith("#")]
    assert [float(line.split()[0]) for line in lines] == expected


def brute_force_grid(times: list[float], fps: float) -> list[int]:
    """The nearest frame to each point t0 + k / fps up to the last frame (a tie: the earlier), each once."""
    chosen, k = set(), 0
    while times[0] + k / fps <= times[-1] + 1e-9:
        point = times[0] + k / fps
        chosen.add(min(range(len(times)), key=lambda i: (abs(times[i] - point), i)))
        k += 1
    return sorted(chosen)


def test_time_grid_selection_follows_the_real_times():
    assert nearest_to_grid([i / 30 for i in range(30)], 10) == list(range(0, 30, 3))     # 30 fps -> 10 fps
    assert nearest_to_grid([0.0, 0.1, 2.0], 10) == [0, 1, 2]        # a gap: its grid points share a frame
    times = [ms / 1000 for ms in VFR_MS]
    for fps in (1, 2.5, 4, 10, 100):
        assert nearest_to_grid(times, fps) == brute_force_grid(times, fps)
    assert nearest_to_grid(times, 1000) == list(range(len(times)))    # faster than the video: every frame

    def chosen(**options):
        return select_indices(len(times), DecodeParams(**options), times)
    assert chosen(start_s=0.3) == [i for i, t in enumerate(times) if t >= 0.3]
    assert chosen(end_s=0.5) == [i for i, t in enumerate(times) if t < 0.5]
    window = [i for i, t in enumerate(times) if 0.1 <= t < 1.05]
    grid = brute_force_grid([times[i] for i in window], 4)
    assert chosen(start_s=0.1, end_s=1.05, fps=4) == [window[j] for j in grid]
    assert chosen(start_s=0.1, fps=4, max_frames=2) == chosen(start_s=0.1, fps=4)[:2]
    assert chosen(start_s=0.3, target_frames=3) == [4, 6, 8, 10]   # 8 frames in the window, every 2nd
    with pytest.raises(ValueError, match="presentation timestamps"):
        select_indices(12, DecodeParams(fps=2))                      # an image folder has no times


def test_start_s_end_s_fps_pick_the_frames_at_those_times(tmp_path):
    video = write_video(tmp_path / "vfr.mp4", scene(len(VFR_MS)), times_ms=VFR_MS)
    times = [ms / 1000 for ms in VFR_MS]
    root = tmp_path / "out"
    done = cli("run", str(video), "--root", str(root), "--until", "decode", *TINY,
               "--start-s", "0.1", "--end-s", "1.2", "--fps", "4")
    assert done.exit_code == 0, done.output
    frames = pq.read_table(root / "vfr" / "frames" / "frames.parquet")
    window = [i for i, t in enumerate(times) if 0.1 <= t < 1.2]
    want = [window[j] for j in brute_force_grid([times[i] for i in window], 4)]
    assert frames.column("source_frame_index").to_pylist() == want
    assert frames.column("timestamp_s").to_pylist() == [times[i] for i in want]
    assert frames.column("frame_index").to_pylist() == list(range(len(want)))
    # No false "declares N frames (M selected) but only K decoded": the time selection's count is the count.
    assert "declares" not in done.output and f"({len(want)} frames decoded)" in done.output


@pytest.mark.parametrize("settings, message", [
    (("decode.start_s=0.5", "decode.start=3"), "give start (a frame index) or start_s (seconds), not both"),
    (("decode.end_s=0.5", "decode.end=3"), "give end (a frame index) or end_s (seconds), not both"),
    (("decode.start_s=0.5", "decode.end_s=0.5"), "end_s (0.5) must be greater than start_s (0.5)"),
    (("decode.fps=2", "decode.stride=3"), "give fps (frames a second, by time) or stride / target_frames"),
    (("decode.fps=-1",), "fps must be >= 0"),
])
def test_time_selection_errors_are_one_line(tmp_path, settings, message):
    video = write_video(tmp_path / "clip.mp4", scene(3))
    sets = [arg for s in settings for arg in ("--set", s)]
    done = cli("run", str(video), "--root", str(tmp_path / "out"), "--until", "decode", *TINY, *sets)
    assert done.exit_code == 2, done.output
    assert message in done.output and "Traceback" not in done.output


def test_time_selection_on_images_says_they_have_no_times(tmp_path):
    done = cli("run", str(BUILDING), "--root", str(tmp_path / "out"), "--until", "decode", *TINY, "--fps", "2")
    assert done.exit_code == 2, done.output
    assert "presentation timestamps" in done.output and "use start / end / stride" in done.output
    assert "Traceback" not in done.output


# ---------------------------------------------------------------- codecs


def _have(codec: str, mode: str) -> bool:
    try:
        av.Codec(codec, mode)
        return True
    except (av.error.FFmpegError, ValueError):      # UnknownCodecError is a ValueError
        return False


# (encoder, container, the decoder FFmpeg picks): what the README says reads. PyAV's wheel decodes AV1 with
# libdav1d.
CODECS = [("libx264", "mp4", "h264"), ("libx265", "mp4", "hevc"), ("libvpx-vp9", "webm", "vp9"),
          ("libsvtav1", "mp4", "libdav1d"), ("mjpeg", "avi", "mjpeg"), ("mpeg4", "mp4", "mpeg4")]


@pytest.mark.parametrize("encoder, suffix, decoder", CODECS, ids=[c[2] for c in CODECS])
def test_the_codecs_the_readme_names_decode(tmp_path, encoder, suffix, decoder):
    if not _have(encoder, "w"):
        pytest.skip(f"this FFmpeg build (PyAV {av.__version__}) has no {encoder} encoder to write the test file")
    if not _have(decoder, "r"):
        pytest.skip(f"this FFmpeg build (PyAV {av.__version__}) has no {decoder} decoder")
    images = scene(6, height=64, width=96, seed=1)
    pix_fmt = "yuvj420p" if encoder == "mjpeg" else "yuv420p"
    path = write_video(tmp_path / f"clip.{suffix}", images, codec=encoder, pix_fmt=pix_fmt, rate=10)
    video = VideoFile(path)
    assert video.codec == decoder
    frames = list(video)
    assert len(frames) == 6 and [f.timestamp for f in frames] == pytest.approx([i / 10 for i in range(6)])
    for i, frame in enumerate(frames):           # lossy at the encoders' default rates, but the same picture:
        assert frame.rgb.shape == images[i].shape   # nearer its own image than any other (the next is ~40 away)
        error = [np.abs(frame.rgb.astype(int) - image).mean() for image in images]
        assert error[i] < 24 and int(np.argmin(error)) == i


def unknown_codec_avi(path: Path) -> Path:
    """An MJPEG AVI whose codec tag is rewritten to one no decoder knows ('QZXV'): what a camera's
    proprietary codec looks like to FFmpeg."""
    write_video(path, scene(3, height=48, width=64), codec="mjpeg", pix_fmt="yuvj420p")
    data = path.read_bytes()
    assert data.count(b"MJPG") == 2                               # strh handler and strf compression
    path.write_bytes(data.replace(b"MJPG", b"QZXV"))
    return path


def test_a_codec_the_decoder_cannot_read_is_one_clear_line(tmp_path):
    video = unknown_codec_avi(tmp_path / "cam.avi")
    with pytest.raises(DatasetError, match=r"cam\.avi: cannot decode its video codec \(none \(QZXV"):
        VideoFile(video)
    done = cli("run", str(video), "--root", str(tmp_path / "out"), *TINY)
    assert done.exit_code == 2, done.output
    last = done.output.strip().splitlines()[-1]
    assert str(video) in last and "QZXV" in last and "no decoder" in last and "re-encode it to H.264" in last
    assert "Traceback" not in done.output
    assert not (tmp_path / "out" / "cam" / "frames").exists()
