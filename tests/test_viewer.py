"""`ghost-pipe view` (issues 16, 32): what the viser server holds once the viewer says it is ready, its frame
slider (frame numbers, not camera counts), the depth image's colour bar, and, in a real headless browser
(Debian's Chromium driven by Playwright, marked slow), the served scene and a snapping slider.

What a browser receives is read from the websocket itself (viser's wire format: two little-endian uint64, the
decompressed and the compressed length, then zstd-compressed msgpack with a "messages" list), by a plain
websocket client here and by Chromium in the slow test, so the counts are the ones a page gets, not the
server's own lists."""

from __future__ import annotations

import errno
import io
import os
import queue
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

viser = pytest.importorskip("viser", reason="the [view] extra (viser) is not installed")

from ghost_pipe.datasets.synthetic import write_scene  # noqa: E402
from ghost_pipe.report import viewer  # noqa: E402
from ghost_pipe.report.viewer import build_scene  # noqa: E402
from tests.pipeline_support import cli, cli_subprocess, job_dict, oracle_run, record_as_written, write_job  # noqa: E402

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FRAMES = 16
ORACLE_FRAMES = 11          # with --max-frustums 3 the shown frames are 0, 5 and 10: a stride of 5
# As the probe of this machine kind: headless, software WebGL (SwiftShader), no network chatter.
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--no-first-run", "--disable-quic"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """The built-in demo model through every stage but evaluate on a short synthetic path, GHOST evicting (6 frames a layer)."""
    root = tmp_path_factory.mktemp("view")
    write_scene(root / "scene", FRAMES, seed=4, width=378, height=294)
    data = job_dict("view", root / "scene" / "seq-01", "7scenes",
                    model={"preset": "demo", "seed": 0},
                    stream={"chunk_size": 8, "policy": "ghost", "budget": 6 * 257 * 6},
                    evaluate={"run": "off"})
    done = cli_subprocess("run", str(write_job(root / "view.toml", data)), "--root", str(root / "out"),
                          timeout=600)
    assert done.returncode == 0, done.stderr
    return root / "out" / "view"


@pytest.fixture(scope="module")
def oracle_dir(tmp_path_factory):
    """A small oracle run (ground truth in metres, fused and meshed): quick to make, exact depth to check."""
    return oracle_run(tmp_path_factory.mktemp("view-oracle"), frames=ORACLE_FRAMES)[0]


@pytest.fixture(scope="module")
def served(oracle_dir):
    scene = build_scene(oracle_dir, port=free_port(), max_frustums=3)
    yield scene
    scene.server.stop()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viser_messages(payload: bytes) -> list[dict]:
    import msgspec
    import zstandard
    raw, compressed = struct.unpack("<QQ", payload[:16])
    data = zstandard.ZstdDecompressor().decompress(payload[16:16 + compressed], max_output_size=raw)
    return msgspec.msgpack.decode(data)["messages"]


def replay(port: int, timeout: float = 30.0) -> list[dict]:
    """What a browser connecting now is sent before viser's end-of-replay marker."""
    from websockets.sync.client import connect
    got: list[dict] = []
    deadline = time.monotonic() + timeout
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                 open_timeout=timeout) as ws:
        while not any(m["type"] == "ReplayDoneMessage" for m in got):
            data = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(data, bytes):
                got.extend(viser_messages(data))
    return got[:next(i for i, m in enumerate(got) if m["type"] == "ReplayDoneMessage")]


def start_view(run: os.PathLike, port: int, *args: str) -> tuple[subprocess.Popen, queue.Queue]:
    """`ghost-pipe view RUN --port PORT ARGS` in its own process; its output lines arrive in the queue."""
    proc = subprocess.Popen([sys.executable, "-c", "from ghost_pipe.cli import main; main()", "view", str(run),
                             "--port", str(port), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    return proc, lines


def lines_until_url(lines: queue.Queue, timeout: float = 120.0) -> list[str]:
    """The viewer's output up to and including its first line with a URL in it."""
    out: list[str] = []
    deadline = time.monotonic() + timeout
    while not out or not ("http://" in out[-1] or "ws://" in out[-1]):
        out.append(lines.get(timeout=max(0.1, deadline - time.monotonic())).rstrip("\n"))
    return out


def stop_view(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)          # Ctrl-C: the CLI stops the server and exits
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_view_prints_its_url_only_once_the_scene_is_served(oracle_dir):
    """The first URL the viewer prints is its ready line (viser's own box, printed as its server started,
    before the scene was in it, is kept off the terminal), and a client that connects as soon as that line
    appears is sent the whole scene: the cloud, the mesh, every shown camera and the panel."""
    import open3d as o3d
    port = free_port()
    proc, lines = start_view(oracle_dir, port, "--max-frustums", "3")
    try:
        printed = lines_until_url(lines)
        messages = replay(port)
    finally:
        stop_view(proc)
    points = len(o3d.io.read_point_cloud(str(oracle_dir / "fused.ply")).points)       # under --max-points
    faces = len(o3d.io.read_triangle_mesh(str(oracle_dir / "mesh.ply")).triangles)    # under the decimation
    assert printed == [f"loading {oracle_dir} ...",
                       f"viewer ready: http://localhost:{port}  ({points:,} points, 3 cameras, mesh {faces:,} faces); "
                       "a browser draws it within seconds after it connects; Ctrl-C stops it"]
    kinds = [m["type"] for m in messages]
    assert kinds.count("PointCloudMessage") == 1 and kinds.count("MeshMessage") == 1, sorted(set(kinds))
    assert sorted(m["name"] for m in messages if m["type"] == "CameraFrustumMessage") == [
        "/cameras/frame-000000", "/cameras/frame-000005", "/cameras/frame-000010"]
    slider = next(m for m in messages if m["type"] == "GuiSliderMessage" and m["props"]["label"] == "frame")
    assert (slider["props"]["min"], slider["props"]["max"], slider["props"]["step"], slider["value"]) == (0, 10, 5, 0)
    assert sum(m["type"] == "GuiImageMessage" for m in messages) >= 2       # the frame's image and depth


def test_the_server_starts_only_after_the_run_is_read(oracle_dir, monkeypatch):
    """The slow reads (the cloud, the mesh and its decimation) happen before the port opens: a browser that
    finds the port open finds the scene in it."""
    port = free_port()
    seen = []
    read_mesh = viewer._mesh

    def mesh_while_port_is_checked(run, max_faces):
        with socket.socket() as probe:
            seen.append(probe.connect_ex(("127.0.0.1", port)))
        return read_mesh(run, max_faces)

    monkeypatch.setattr(viewer, "_mesh", mesh_while_port_is_checked)
    said = []
    scene = build_scene(oracle_dir, port=port, max_frustums=3, log=said.append)
    scene.server.stop()
    assert seen == [errno.ECONNREFUSED] and said == [f"loading {oracle_dir} ..."]


def test_frame_slider_is_the_frame_number(served, oracle_dir):
    """Three cameras shown of 11 frames (0, 5, 10): the slider runs from 0 to 10 in steps of 5, its value is
    the frame number (frame_index of frames.parquet), a number between two shown frames snaps to the nearer
    one, and the caption under it names the frame."""
    import pyarrow.parquet as pq
    frame_index = pq.read_table(oracle_dir / "frames" / "frames.parquet").column("frame_index").to_pylist()
    assert frame_index == list(range(ORACLE_FRAMES)) and served.frames == [0, 5, 10]
    slider = served.frame_slider
    assert (slider.min, slider.max, slider.step, slider.value, slider.label) == (0, 10, 5, 0, "frame")
    for asked, shown in ((5, 5), (7, 5), (8, 10), (2, 0), (10, 10), (3, 5)):     # each a change of value
        slider.value = asked
        assert slider.value == shown, asked
        k = served.frames.index(shown)
        scales = [h.scale for h in served.frustums]
        assert scales[k] == pytest.approx(2.5 * scales[(k + 1) % 3]) and len(set(scales)) == 2, (asked, scales)
        note = (f"; frame {asked} has no camera shown (its camera is not among those shown): this is the nearest that has"
                if asked != shown else "")
        assert served.frame_caption.content == (f"frame **{shown}** (source frame {shown}): camera {k + 1} of 3 "
                                                f"shown, every 5 frames{note}")
    depth = np.load(oracle_dir / "stream" / "chunk-00000" / "depth.npy")[0]
    slider.value = 0
    lo, hi = np.percentile(depth[np.isfinite(depth)], [2, 98])
    assert served.depth_panel.value_range == pytest.approx((lo, hi), abs=0)


@pytest.mark.parametrize("frames, expected", [([0, 5, 10], (0, 10, 5)), ([0, 3, 7, 10], (0, 10, 1)),
                                               ([4, 10, 16], (4, 16, 6)), ([7], (7, 7, 1))])
def test_slider_range_reaches_every_shown_frame(frames, expected):
    assert viewer.slider_range(frames) == expected
    low, high, step = expected
    assert all((f - low) % step == 0 for f in frames)
    assert [frames[viewer.nearest_frame(frames, f)] for f in frames] == frames


def test_depth_image_has_a_colour_bar_labelled_with_its_2_98_range(served, oracle_dir):
    """The depth image the viewer sends (PNG, lossless) carries a turbo colour bar from the high end of the
    depth's 2-98 % range (top) to its low end (bottom), labelled with both ends in metres (an oracle run):
    the range computed here from the stream's depth array, the labels found drawn in the image."""
    import cv2
    from matplotlib import colormaps
    served.frame_slider.value = 0
    image = np.asarray(served.depth_image.image)
    assert image.dtype == np.uint8 and image.shape[1] == viewer.PANEL_WIDTH and served.depth_image.format == "png"
    assert served.depth_image.label == "depth (m), 2-98 % range"
    depth = np.load(oracle_dir / "stream" / "chunk-00000" / "depth.npy")[0]
    lo, hi = np.percentile(depth[np.isfinite(depth)], [2, 98])
    assert 0 < lo < hi
    h = image.shape[0]
    ramp = np.clip((np.linspace(hi, lo, h) - lo) / (hi - lo), 0.0, 1.0)
    bar = (colormaps["turbo"](ramp)[:, :3] * 255).astype(np.uint8)
    columns = [x for x in range(image.shape[1]) if np.array_equal(image[:, x], bar)]
    assert len(columns) >= 8 and columns == list(range(columns[0], columns[-1] + 1)), columns
    labels = image[:, columns[-1] + 1:]

    def found(text: str) -> tuple[int, int] | None:
        """Where `text`, drawn as the viewer draws labels (black on white), appears exactly in the labels."""
        canvas = np.full((40, 200, 3), 255, np.uint8)
        cv2.putText(canvas, text, (10, 25), viewer.LABEL_FONT, viewer.LABEL_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
        ys, xs = np.nonzero((canvas < 255).any(-1))
        glyphs = canvas[ys.min():ys.max() + 1, xs.min():xs.max() + 1]
        scores = cv2.matchTemplate(labels, glyphs, cv2.TM_SQDIFF)
        best = np.unravel_index(np.argmin(scores), scores.shape)
        return (int(best[0]), int(best[1])) if scores[best] == 0 else None

    top, bottom = found(f"{hi:.2f} m"), found(f"{lo:.2f} m")
    assert top is not None and bottom is not None and top[0] < h // 4 and bottom[0] > h // 2, (top, bottom)
    assert served.depth_panel.labels == (f"{hi:.2f} m", f"{lo:.2f} m")
    assert found(f"{hi + 0.05:.2f} m") is None and found(f"{lo + 0.05:.2f} m") is None


def test_an_oracle_run_has_no_retention_panel(served):
    """An oracle run's retention table is empty (no KV cache): the panel says so instead of a chunk slider
    over nothing (that raised a ValueError before any page was served)."""
    assert served.chunks == []
    assert served.retention_note == "no retention record: an oracle run (the input's ground truth) has no KV cache"


@pytest.mark.slow     # a headless Chromium on the served scene (about 20 s); CI runs it with the slow ones
def test_the_browser_shows_the_cloud_once_the_viewer_is_ready(run_dir, tmp_path):
    """`ghost-pipe view` in its own process; as soon as it prints its ready line Chromium loads the page: the
    cloud and the frustums cover a good part of the 3D view, and typing a frame number between two shown
    frames into the slider's box snaps it to the nearer one, whose image, depth and larger frustum arrive."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    if not shutil.which(CHROMIUM):
        pytest.skip("Debian's chromium is not installed (apt-get install chromium); .ci/run installs it")
    from PIL import Image

    port = free_port()
    received: list[dict] = []
    proc, lines = start_view(run_dir, port, "--max-points", "50000", "--max-frustums", "4")
    try:
        printed = lines_until_url(lines)
        assert printed[-1].startswith(f"viewer ready: http://localhost:{port}  (") and "4 cameras" in printed[-1]
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.on("websocket", lambda ws: ws.on(
                "framereceived", lambda payload: received.extend(viser_messages(payload))
                if isinstance(payload, bytes) else None))
            page.goto(f"http://127.0.0.1:{port}", wait_until="load")
            page.wait_for_selector("canvas", timeout=60_000)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not any(m["type"] == "ReplayDoneMessage" for m in received):
                page.wait_for_timeout(200)
            # The page has the whole scene now; drawing it takes the client a few more seconds under
            # software WebGL on a busy machine (3 s after the replay, 2 screenshots of 5 showed the cloud
            # and frustums still faint, 0.1 % of the view drawn; drawn after 7-9 s on two busy cores): a
            # screenshot a second until it is drawn.
            replayed = time.monotonic()
            while True:
                page.wait_for_timeout(1000)
                shot = np.asarray(Image.open(io.BytesIO(page.screenshot(path=str(tmp_path / "view.png"))))
                                  .convert("RGB"))
                if drawn_share(shot) > 0.02 or time.monotonic() - replayed > 45:
                    break
            drawn_after = time.monotonic() - replayed
            # Frames 0, 5, 10 and 15 shown: 6 typed into the slider's number box (the panel's first text
            # input) snaps to 5; the server sends that frame's image and depth and draws its frustum larger.
            before = len(received)
            box = page.locator("input[type=text]").first
            box.fill("6")
            box.press("Enter")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not any(
                    m["type"] == "SceneNodeUpdateMessage" and m["name"] == "/cameras/frame-000005"
                    for m in received[before:]):
                page.wait_for_timeout(200)
            page.wait_for_timeout(500)
            browser.close()
    finally:
        stop_view(proc)
    kinds = [m["type"] for m in received[:before]]
    assert kinds.count("CameraFrustumMessage") == 4, sorted(set(kinds))
    assert kinds.count("PointCloudMessage") == 1 and kinds.count("MeshMessage") == 1
    after = received[before:]
    assert any(m["type"] == "SceneNodeUpdateMessage" and m["name"] == "/cameras/frame-000005" for m in after)
    assert any(m["type"] == "GuiUpdateMessage" and m["updates"].get("value") == 5 for m in after)
    assert sum(m["type"] == "GuiUpdateMessage" and "_data" in m["updates"] for m in after) >= 2   # image, depth
    assert drawn_share(shot) > 0.02, (f"only {drawn_share(shot):.2%} of the 3D view differs from the "
                                      f"background {drawn_after:.0f} s after the replay")


def drawn_share(shot: np.ndarray) -> float:
    """The share of the 3D view (left of the panel, below the software-rendering notice) that is not its
    background colour: the cloud and frustums cover a good part of it; an empty scene is one flat colour."""
    view = shot[170:, :640].astype(int)
    background = np.median(view.reshape(-1, 3), axis=0)
    return float((np.abs(view - background).sum(-1) > 60).mean())


def test_view_of_an_unknown_job_is_a_usage_error(tmp_path):
    """A job the root does not hold: exit code 2 and one line naming the job and where it was looked for."""
    result = cli("view", "nosuchjob", "--root", str(tmp_path))
    assert result.exit_code == 2, result.output
    assert result.output.splitlines() == [
        f"Error: no job 'nosuchjob' under {tmp_path} (no {tmp_path / 'nosuchjob' / 'job.toml'})"]


def test_view_on_a_busy_port_is_one_line_naming_it(oracle_dir):
    """A port another process holds: exit code 1 and the one line naming the port and --port, before any
    loading (viser would quietly have moved to the next free port)."""
    port = free_port()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        result = cli("view", str(oracle_dir), "--port", str(port))
    assert result.exit_code == 1, result.output
    assert result.output.splitlines() == [
        f"Error: port {port} on 127.0.0.1 is in use ({os.strerror(errno.EADDRINUSE)}): pick another with --port"]


def test_the_viewer_leaves_out_the_frames_the_exports_leave_out_and_says_so(oracle_dir, tmp_path):
    """Frames whose camera no tool can use (frame 3's fx infinite, as the demo model's collapsing field of
    view; frame 5's finite but 1e5 px, 0.07 deg across the image) are neither shown nor silently dropped:
    the viewer names them in its log and panel, and they are exactly the frames `export --skip-bad-frames`
    leaves out of the COLMAP and nerfstudio exports."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    run = tmp_path / "root" / oracle_dir.name
    shutil.copytree(oracle_dir, run)
    shutil.rmtree(run / "export", ignore_errors=True)
    # The stream writes each frame's intrinsics twice: the chunk's intrinsic array (the viewer's, the
    # stages') and the table's fx_px column (the exports'); both poisoned alike.
    arrays = run / "stream" / "chunk-00000" / "intrinsic.npy"
    K = np.load(arrays)
    K[3, 0, 0], K[5, 0, 0] = np.inf, 1e5
    np.save(arrays, K)
    part = run / "stream" / "parts" / "part-00000.parquet"
    table = pq.read_table(part)
    fx = table.column("fx_px").to_pylist()
    fx[3], fx[5] = float("inf"), 1e5
    i = table.schema.get_field_index("fx_px")
    table = table.set_column(i, table.schema.field(i), pa.array(fx, type=table.schema.field(i).type))
    pq.write_table(table.replace_schema_metadata(pq.read_schema(part).metadata), part)
    record_as_written(run, "stream", arrays, part)        # as if the stream had written them

    lines: list[str] = []
    scene = build_scene(run, port=free_port(), max_frustums=ORACLE_FRAMES, log=lines.append)
    try:
        assert sorted(scene.left_out) == [3, 5] and scene.left_out[3] == "non-finite fx"
        assert scene.left_out[5].startswith("horizontal field of view 0.07")
        assert scene.frames == [f for f in range(ORACLE_FRAMES) if f not in (3, 5)]
        assert lines[-1] == (f"warning: 2 of {ORACLE_FRAMES} frames not shown, their cameras unusable (3, 5; "
                             "frame 3: non-finite fx), as the exports leave them out")
    finally:
        scene.server.stop()
    for fmt in ("colmap", "nerfstudio"):
        result = cli("export", run.name, "--format", fmt, "--skip-bad-frames", "--root", str(run.parent))
        assert result.exit_code == 0, result.output
        listed = (run / "export" / fmt / "skipped_frames.txt").read_text().splitlines()[1:]
        assert [int(line.split()[0]) for line in listed] == sorted(scene.left_out)
    # The report and `results` count the same frames, by the same rule (stages/camera_check.py).
    from ghost_pipe.report.data import load_run
    from ghost_pipe.report.html import _summary
    assert dict(_summary(load_run(run)))["unusable cameras"] == (
        f"2 of {ORACLE_FRAMES} (3, 5; frame 3: non-finite fx): the exports and the viewer leave them out")
    rows = cli("results", "--root", str(run.parent), "--format", "csv")
    assert rows.exit_code == 0, rows.output
    import csv
    import io
    assert [int(r["unusable_cameras"]) for r in csv.DictReader(io.StringIO(rows.output))] == [2]
