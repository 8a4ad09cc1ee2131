"""The GLB export in a browser's glTF viewer (issue 32): three.js's GLTFLoader from the npm registry, in
Debian's headless Chromium driven by Playwright (as tests/test_viewer.py drives it), software WebGL.

Two files: a wall built here in the pipeline's OpenCV axes in front of the first camera, its lower half
(OpenCV's +y is down) one colour and its upper half another, its triangles facing that camera; and the
export of an oracle run's TSDF mesh. The page frames what it loads as glTF viewers do (from +Z, +Y up,
looking at the middle of its bounding box), so the wall must show upright (lower colour below), front side
on (single-sided: a mirrored file is culled to nothing) and in its own colours (unlit, the sRGB values the
pipeline wrote: the file stores them linear and the viewer encodes them back); the run's mesh must cover a
good part of the view.

three.js is installed once per machine by `npm install` into a cache folder (GHOST_PIPE_NPM_CACHE, else
~/.cache/ghost-pipe/npm), pinned to THREE_VERSION; the test skips, saying why, when npm or Chromium is missing
or the npm registry cannot be reached; .ci/run installs both."""

from __future__ import annotations

import functools
import io
import json
import os
import shutil
import subprocess
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from ghost_pipe.io.gltf import write_glb
from tests.pipeline_support import cli, oracle_run

pytestmark = pytest.mark.slow     # npm, an oracle run and a browser: about 30 s; CI runs it with the slow ones

THREE_VERSION = "0.187.0"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--no-first-run", "--disable-quic"]
SIZE = (480, 360)                                   # the canvas, width x height
BACKGROUND = (255, 0, 255)                          # magenta: in neither the wall nor the synthetic room
LOWER, UPPER = (200, 60, 40), (40, 90, 200)         # the wall's halves, sRGB 8-bit

# The viewer: GLTFLoader's scene as loaded (its materials, no override), a camera on +Z framing the bounding
# box with +Y up (as model-viewer and three.js's own examples place it), or with ?view=first-camera a glTF
# camera at the origin (where the export puts the first camera), one render into a canvas that keeps its
# pixels; window.glbResult says when it is drawn, or why it failed.
PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><style>html, body { margin: 0; }</style>
<script type="importmap">
{"imports": {"three": "./three/build/three.module.js", "three/addons/": "./three/examples/jsm/"}}
</script></head>
<body><script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
const [width, height] = %(size)s;
const renderer = new THREE.WebGLRenderer({ preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
renderer.setSize(width, height);
document.body.appendChild(renderer.domElement);
const params = new URLSearchParams(location.search);
new GLTFLoader().load(params.get("glb"), (gltf) => {
  const scene = new THREE.Scene();
  scene.background = new THREE.Color().setRGB(...%(background)s.map((c) => c / 255), THREE.SRGBColorSpace);
  scene.add(gltf.scene);
  const box = new THREE.Box3().setFromObject(gltf.scene);
  const centre = box.getCenter(new THREE.Vector3()), extent = box.getSize(new THREE.Vector3());
  const camera = new THREE.PerspectiveCamera(40, width / height, 0.01, 100);
  if (params.get("view") === "first-camera") {
    camera.lookAt(0, 0, -1);             // at the origin, looking down -Z, +Y up: a glTF camera (spec 3.10)
  } else {
    const half = Math.tan(THREE.MathUtils.degToRad(20));
    const distance = 1.1 * Math.max(extent.y / 2, extent.x / 2 / camera.aspect) / half + extent.z / 2;
    camera.position.set(centre.x, centre.y, centre.z + distance);
    camera.lookAt(centre);
    camera.near = distance / 100; camera.far = distance * 10; camera.updateProjectionMatrix();
  }
  renderer.render(scene, camera);
  let triangles = 0, materials = new Set();
  gltf.scene.traverse((o) => { if (o.isMesh) { triangles += o.geometry.index.count / 3;
                                               materials.add(o.material.type); } });
  window.glbResult = { triangles, materials: [...materials] };
}, undefined, (error) => { window.glbResult = { error: String(error) }; });
</script></body></html>
"""


def _npm_cache() -> Path:
    return Path(os.environ.get("GHOST_PIPE_NPM_CACHE") or Path.home() / ".cache" / "ghost-pipe" / "npm")


@pytest.fixture(scope="session")
def three_js() -> Path:
    """The three package folder, installed by npm into the cache once (a second session finds it there)."""
    prefix = _npm_cache() / f"three-{THREE_VERSION}"
    package = prefix / "node_modules" / "three"
    try:
        if json.loads((package / "package.json").read_text())["version"] == THREE_VERSION:
            return package
    except (OSError, ValueError, KeyError):
        pass
    npm = shutil.which("npm")
    if npm is None:
        pytest.skip("npm is not installed (apt-get install npm): it fetches three.js; .ci/run installs it")
    prefix.mkdir(parents=True, exist_ok=True)
    done = subprocess.run([npm, "install", "--prefix", str(prefix), "--no-save", "--no-audit", "--no-fund",
                           "--no-package-lock", f"three@{THREE_VERSION}"],
                          capture_output=True, text=True, timeout=600)
    if done.returncode != 0 or not (package / "build" / "three.module.js").is_file():
        # The registry out of reach is the machine's condition, not the export's: said, as a missing npm is.
        pytest.skip(f"npm install three@{THREE_VERSION} into {prefix} failed (the npm registry out of reach?): "
                    f"{done.stderr.strip()[-500:]}")
    return package


@pytest.fixture(scope="module")
def site(three_js, tmp_path_factory):
    """A local web server on a folder holding the page and a link to three.js: (folder, base URL). Module
    scripts do not load from file:// pages, so the page is served as a user's viewer would be."""
    root = tmp_path_factory.mktemp("glb_site")
    (root / "index.html").write_text(PAGE % {"size": json.dumps(list(SIZE)),
                                             "background": json.dumps(list(BACKGROUND))})
    (root / "three").symlink_to(three_js, target_is_directory=True)

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args):          # the test's output, not one line a request
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(root)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield root, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def wall(path: Path) -> None:
    """Two 2 x 1 m panels at z = 3 m in OpenCV axes (in front of the first camera), the lower one (y from 0
    to 1: below the optical axis) LOWER, the upper UPPER; every triangle faces the camera at the origin."""
    vertices, colours, triangles = [], [], []
    for (top, bottom), colour in (((-1.0, 0.0), UPPER), ((0.0, 1.0), LOWER)):
        base = len(vertices)
        vertices += [(-1.0, top, 3.0), (1.0, top, 3.0), (1.0, bottom, 3.0), (-1.0, bottom, 3.0)]
        colours += [np.array(colour) / 255.0] * 4
        triangles += [(base, base + 2, base + 1), (base, base + 3, base + 2)]
    v, f = np.array(vertices), np.array(triangles)
    # Right-handed winding: the normal (b - a) x (c - a) points at the camera (-z), so the front side is
    # the one the camera saw.
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (normals[:, 2] < 0).all()
    write_glb(path, v, f, colors=np.array(colours))


def render(site, name: str, tmp_path: Path, view: str = "framed") -> tuple[np.ndarray, dict]:
    """The canvas as a screenshot [H, W, 3] once the page has drawn `name` (seen from `view`: framed or
    first-camera), and what the page reports."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    if not shutil.which(CHROMIUM):
        pytest.skip("Debian's chromium is not installed (apt-get install chromium); .ci/run installs it")
    from PIL import Image
    _, url = site
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
        try:
            page = browser.new_page(viewport={"width": SIZE[0], "height": SIZE[1]})
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{url}/index.html?glb={name}&view={view}", wait_until="load")
            page.wait_for_function("window.glbResult !== undefined", timeout=60_000)
            result = page.evaluate("window.glbResult")
            assert "error" not in result and not errors, (result, errors)
            # Software WebGL on a busy machine may show the canvas a moment after the render call: a
            # screenshot a second until something is drawn (as the viewer's browser test waits).
            start = time.monotonic()
            while True:
                shot = np.asarray(Image.open(io.BytesIO(page.locator("canvas").screenshot(
                    path=str(tmp_path / f"{name.replace('/', '_')}-{view}.png")))).convert("RGB"))
                if drawn(shot).mean() > 0.01 or time.monotonic() - start > 30:
                    return shot, result
                page.wait_for_timeout(1000)
        finally:
            browser.close()


def drawn(shot: np.ndarray) -> np.ndarray:
    """[H, W] True where the pixel is not the background."""
    return np.abs(shot.astype(int) - BACKGROUND).sum(-1) > 30


def near(shot: np.ndarray, colour: tuple[int, int, int], tolerance: int = 4) -> np.ndarray:
    return (np.abs(shot.astype(int) - colour) <= tolerance).all(-1)


def test_a_wall_in_front_of_the_first_camera_shows_upright_front_on_in_its_colours(site, tmp_path):
    root, _ = site
    """Seen by a glTF camera where the first camera was (origin, looking down -Z, +Y up), the wall is in
    front of it (a mirror, y flipped alone, puts it behind), upright and front side on; framed from +Z too."""
    wall(root / "wall.glb")
    for view in ("first-camera", "framed"):
        shot, result = render(site, "wall.glb", tmp_path, view)
        assert result == {"triangles": 4, "materials": ["MeshBasicMaterial"]}     # KHR_materials_unlit read
        check_wall(shot, view)


def check_wall(shot: np.ndarray, view: str) -> None:
    rows = shot.shape[0]
    top, bottom = shot[: rows // 2], shot[rows // 2:]
    # The wall fills the middle of the view (about 90 % of its height): each half mostly its own colour, to
    # within a few levels (8-bit rounding through linear and back), none of the other's.
    assert near(top, UPPER).mean() > 0.5 and near(bottom, LOWER).mean() > 0.5, (
        f"{view}: top {near(top, UPPER).mean():.1%} UPPER, bottom {near(bottom, LOWER).mean():.1%} LOWER")
    assert near(top, LOWER).sum() == 0 and near(bottom, UPPER).sum() == 0
    # What is drawn is the wall's two colours only: no lighting, no washed-out sRGB-as-linear.
    assert (near(shot, UPPER) | near(shot, LOWER))[drawn(shot)].mean() > 0.99


def test_an_oracle_runs_glb_export_renders(site, tmp_path_factory, tmp_path):
    root, _ = site
    work = tmp_path_factory.mktemp("glb_run")
    run_dir, _ = oracle_run(work, frames=12)
    result = cli("export", run_dir.name, "--format", "glb", "--max-faces", "20000", "--root", str(work / "out"),
                 "--out", str(root / "run"))
    assert result.exit_code == 0, result.output
    shot, page = render(site, "run/mesh.glb", tmp_path)
    assert 0 < page["triangles"] <= 20000 and page["materials"] == ["MeshBasicMaterial"]
    share = drawn(shot).mean()
    assert share > 0.2, f"only {share:.1%} of the view is the mesh"
    # The room's own colours, not one flat shade: many distinct colours drawn, their median that of the
    # colours in mesh.ply (sRGB), as the images had them (shown as if linear they would be some 50 levels
    # lighter: 142 -> 197 on this room).
    pixels = shot[drawn(shot)]
    assert len(np.unique(pixels // 8, axis=0)) > 50
    source = np.asarray(o3d.io.read_triangle_mesh(str(run_dir / "mesh.ply")).vertex_colors) * 255
    assert np.abs(np.median(pixels, axis=0) - np.median(source, axis=0)).max() < 12, (
        np.median(pixels, axis=0), np.median(source, axis=0))
