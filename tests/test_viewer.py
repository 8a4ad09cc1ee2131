"""`ghost-pipe view` (issue 16) in a real headless browser: Debian's Chromium driven by Playwright loads the
viser page of a run, the scene arrives over the websocket, and a screenshot shows it.

What the browser received is read from the websocket itself (viser's wire format: two little-endian uint64,
the decompressed and the compressed length, then zstd-compressed msgpack with a "messages" list), so the
frustum count is the one the page got, not the server's own list."""

from __future__ import annotations

import io
import shutil
import socket
import struct
import time

import numpy as np
import pytest

viser = pytest.importorskip("viser", reason="the [view] extra (viser) is not installed")
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
if not shutil.which(CHROMIUM):
    pytest.skip("Debian's chromium is not installed (apt-get install chromium); .ci/run installs it",
                allow_module_level=True)

from PIL import Image  # noqa: E402

from ghost_pipe.datasets.synthetic import write_scene  # noqa: E402
from ghost_pipe.report.viewer import build_scene  # noqa: E402
from tests.pipeline_support import cli, cli_subprocess, job_dict, write_job  # noqa: E402

FRAMES = 16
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


@pytest.mark.slow     # a headless Chromium on the served scene (about 20 s); CI runs it with the slow ones
def test_the_browser_shows_the_cloud_and_one_frustum_per_frame(run_dir, tmp_path):
    scene = build_scene(run_dir, port=free_port(), max_points=50_000)
    received: list[dict] = []
    try:
        assert len(scene.frustums) == FRAMES and 0 < scene.cloud_points <= 50_000 and scene.mesh_faces > 0
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.on("websocket", lambda ws: ws.on(
                "framereceived", lambda payload: received.extend(viser_messages(payload))
                if isinstance(payload, bytes) else None))
            page.goto(f"http://127.0.0.1:{scene.server.get_port()}", wait_until="load")
            page.wait_for_selector("canvas", timeout=60_000)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not any(m["type"] == "ReplayDoneMessage" for m in received):
                page.wait_for_timeout(200)
            page.wait_for_timeout(3000)                    # a few frames of software rendering
            shot = np.asarray(Image.open(io.BytesIO(page.screenshot(path=str(tmp_path / "view.png")))).convert("RGB"))
            # The frame slider (its number box: the panel's first text input) to frame 5: the server sends
            # that frame's image and depth and draws its frustum larger.
            before = len(received)
            box = page.locator("input[type=text]").first
            box.fill("5")
            box.press("Enter")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and sum(m["type"] == "GuiUpdateMessage" for m in received[before:]) < 2:
                page.wait_for_timeout(200)
            browser.close()
    finally:
        scene.server.stop()
    after = received[before:]
    assert sum(m["type"] == "GuiUpdateMessage" for m in after) >= 2          # the image and the depth
    assert any(m["type"] == "SceneNodeUpdateMessage" and m["name"] == "/cameras/frame-000005" for m in after)
    kinds = [m["type"] for m in received[:before]]
    assert kinds.count("CameraFrustumMessage") == FRAMES, sorted(set(kinds))
    assert kinds.count("PointCloudMessage") == 1 and kinds.count("MeshMessage") == 1
    # The 3D view (left of the panel, below the software-rendering notice): the cloud and frustums cover
    # a good part of it; an empty scene is one flat background colour.
    view = shot[170:, :640].astype(int)
    background = np.median(view.reshape(-1, 3), axis=0)
    drawn = np.abs(view - background).sum(-1) > 60
    assert drawn.mean() > 0.02, f"only {drawn.mean():.2%} of the 3D view differs from the background"


def test_view_of_an_unknown_job_is_a_usage_error(tmp_path):
    """A job the root does not hold: exit code 2 and one line naming the job and where it was looked for."""
    result = cli("view", "nosuchjob", "--root", str(tmp_path))
    assert result.exit_code == 2, result.output
    assert result.output.splitlines() == [
        f"Error: no job 'nosuchjob' under {tmp_path} (no {tmp_path / 'nosuchjob' / 'job.toml'})"]


def test_view_errors_are_one_line(tmp_path, run_dir):
    port = free_port()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        result = cli("view", str(run_dir), "--port", str(port))
    assert result.exit_code == 1 and f"port {port}" in result.output and "--port" in result.output
