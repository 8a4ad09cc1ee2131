"""`ghost-pipe view`: a run in the browser, with viser (the optional extra `[view]`).

The scene, in the run's world (frame 0's camera, OpenCV axes: +y down, so "up" is -y):
- the fused cloud (fused.ply), subsampled at random (fixed seed) to `max_points` so a browser holds it;
- the mesh (mesh.ply), decimated to `max_faces`, behind a checkbox (off at first: it hides the cloud);
- one camera frustum per frame (at most `max_frustums`, evenly spaced), placed by the predicted
  camera-to-world pose (refined where refine corrected it), its field of view from the job's known intrinsics
  where it has them, else the predicted (stages/intrinsics.py, through refine_outputs.iter_frames), coloured
  by time (viridis: early dark blue, late yellow); the frames whose camera is unusable (the exports' rule:
  stages/camera_check.py unusable_frames) are not shown, and the log line and the panel say which;
The panel: a frame slider whose value is the frame number (frame_index, as in frames.parquet: it runs over
the shown frames, its step their stride, and a number between two shown frames snaps to the nearer, the
caption saying which was asked and why it has no camera shown), showing
that frame's image and its predicted depth (colourised over its 2-98 % range, with a colour bar labelled with
that range in the run's units: metres for the oracle), its frustum drawn larger; a chunk slider showing the
retention at that chunk's end (which source frames each global layer still holds: layers down, frame bins
across, as the report's retention map).

Everything is read and prepared before the server starts, and the scene is added in one go: once
`build_scene` returns (and `ghost-pipe view` prints its URL) a browser that connects gets the whole scene.
Works on a running job too (what the stream has written so far; fuse and mesh when they exist).
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ghost_pipe.io.run_folder import FUSED_PLY, MESH_PLY
from ghost_pipe.report.data import ReportError, load_run
from ghost_pipe.report.retention import share_matrix
from ghost_pipe.stages.context import StageError
from ghost_pipe.stages.decoded_frames import load_rgb
from ghost_pipe.stages.camera_check import describe_frames, unusable_frames
from ghost_pipe.stages.refine_outputs import iter_frames
from ghost_pipe.stages.stream_outputs import open_chunk

PANEL_WIDTH = 320          # pixels of the panel's images
BAR_WIDTH = 12             # the depth colour bar's pixels across, right of the depth image after a gap
BAR_GAP = 4
LABEL_WIDTH = 56           # pixels right of the bar for its numbers
LABEL_FONT, LABEL_SCALE = 0, 0.36     # cv2.FONT_HERSHEY_SIMPLEX at 0.36: digits about 8 px tall
LABEL_TEXT, LABEL_BACKGROUND = (0, 0, 0), (255, 255, 255)


class ViewerError(ReportError):
    """A run the viewer cannot show, or viser missing; the message says what to do."""


@dataclass
class ViewerScene:
    """What `build_scene` put in the viser server (kept for the CLI's summary and the tests)."""

    server: object
    frames: list[int]                         # the frame index of each frustum
    left_out: dict[int, str] = field(default_factory=dict)   # frames not shown: why their camera is unusable
    frustums: list = field(default_factory=list)
    cloud_points: int = 0
    mesh_faces: int = 0
    chunks: list[int] = field(default_factory=list)     # frames_seen of each recorded retention moment
    frame_slider: object = None               # its value: the frame number shown
    frame_caption: object = None              # the markdown under it naming that frame
    retention_note: str | None = None         # why there is no retention panel, where there is none
    depth_image: object = None                # its .image: the array sent (depth + colour bar + labels)
    depth_panel: DepthPanel | None = None     # what that image shows


def _viser():
    try:
        import viser
    except ImportError:
        raise ViewerError("the viewer needs viser: pip install 'ghost-pipe[view]'") from None
    return viser


def time_colours(n: int) -> np.ndarray:
    """[n, 3] uint8 viridis colours from early to late."""
    from matplotlib import colormaps
    return (colormaps["viridis"](np.linspace(0.0, 1.0, max(n, 1)))[:n, :3] * 255).astype(np.uint8)


def colour_range(values: np.ndarray) -> tuple[float, float] | None:
    """The 2-98 % range of a map's finite values (None: none finite), what `colourise` spreads."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return None
    lo, hi = np.percentile(finite, [2, 98])
    return float(lo), float(hi)


def colourise(values: np.ndarray, cmap: str = "turbo", gamma: float = 1.0,
              value_range: tuple[float, float] | None = None) -> np.ndarray:
    """A float map -> uint8 RGB, `value_range` (by default its 2-98 % range) spread over the colour map
    (non-finite: black)."""
    from matplotlib import colormaps
    finite = np.isfinite(values)
    out = np.zeros(values.shape + (3,), np.uint8)
    value_range = value_range or colour_range(values)
    if value_range is None:
        return out
    lo, hi = value_range
    scaled = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0) ** gamma
    out[finite] = (colormaps[cmap](scaled[finite])[:, :3] * 255).astype(np.uint8)
    return out


@dataclass
class DepthPanel:
    """The panel's depth picture: the depth colourised over its 2-98 % range, then the colour bar (top: the
    high end) and its labels (`labels`: top, bottom), one array."""

    image: np.ndarray                          # [H, PANEL_WIDTH, 3] uint8
    value_range: tuple[float, float] | None    # (low, high) of the colour scale, in the run's units
    labels: tuple[str, str]


def depth_label(value: float, units: str) -> str:
    return f"{value:.2f} m" if units == "metres" else f"{value:.2f}"


def depth_panel(depth: np.ndarray, units: str, width: int = PANEL_WIDTH) -> DepthPanel:
    """`depth` [H, W] coloured with turbo over its 2-98 % range, and beside it a colour bar from that range's
    low end (bottom) to its high end (top), labelled with both ends in `units` ("metres": "1.23 m")."""
    import cv2
    value_range = colour_range(depth)
    picture = _fit_width(colourise(depth, value_range=value_range), width - BAR_GAP - BAR_WIDTH - LABEL_WIDTH)
    h = picture.shape[0]
    side = np.full((h, BAR_GAP + BAR_WIDTH + LABEL_WIDTH, 3), LABEL_BACKGROUND, np.uint8)
    if value_range is None:
        labels = ("no depth", "")
    else:
        lo, hi = value_range
        ramp = np.linspace(hi, lo, h, dtype=np.float64)[:, None].repeat(BAR_WIDTH, axis=1)
        side[:, BAR_GAP:BAR_GAP + BAR_WIDTH] = colourise(ramp, value_range=value_range)
        labels = (depth_label(hi, units), depth_label(lo, units))
    x = BAR_GAP + BAR_WIDTH + 3
    (_, text_h), _ = cv2.getTextSize("0", LABEL_FONT, LABEL_SCALE, 1)
    for text, y in ((labels[0], text_h + 1), (labels[1], h - 2)):
        cv2.putText(side, text, (x, y), LABEL_FONT, LABEL_SCALE, LABEL_TEXT, 1, cv2.LINE_AA)
    return DepthPanel(np.ascontiguousarray(np.concatenate([picture, side], axis=1)), value_range, labels)


def slider_range(frames: list[int]) -> tuple[int, int, int]:
    """(min, max, step) of a slider over sorted frame numbers: first, last and the stride between them (the
    strides' greatest common divisor where they differ, so that every one of them is on the slider)."""
    if len(frames) < 2:
        return frames[0], frames[0], 1
    return frames[0], frames[-1], int(np.gcd.reduce(np.diff(np.asarray(frames, dtype=np.int64))))


def nearest_frame(frames: list[int], value: float) -> int:
    """The position in sorted `frames` of the frame nearest `value` (the lower one on a tie)."""
    i = int(np.searchsorted(frames, value))
    if i == 0:
        return 0
    if i == len(frames):
        return len(frames) - 1
    return i - 1 if value - frames[i - 1] <= frames[i] - value else i


def _fit_width(image: np.ndarray, width: int = PANEL_WIDTH) -> np.ndarray:
    import cv2
    h, w = image.shape[:2]
    size = (width, max(1, round(h * width / w)))
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if w < width else cv2.INTER_AREA)


def _cloud(run_dir: Path, max_points: int) -> tuple[np.ndarray, np.ndarray] | None:
    import open3d as o3d
    path = run_dir / FUSED_PLY
    if not path.is_file():
        return None
    pcd = o3d.io.read_point_cloud(str(path))
    points = np.asarray(pcd.points, dtype=np.float32)
    if len(points) == 0:
        return None
    colours = (np.asarray(pcd.colors) * 255).astype(np.uint8) if pcd.has_colors() else None
    if len(points) > max_points:
        keep = np.sort(np.random.default_rng(0).choice(len(points), max_points, replace=False))
        points = points[keep]
        colours = colours[keep] if colours is not None else None
    if colours is None:                     # no colours: by height (-y is up)
        colours = colourise(-points[:, 1], "viridis")
    return points, colours


def _mesh(run_dir: Path, max_faces: int):
    import open3d as o3d
    path = run_dir / MESH_PLY
    if not path.is_file():
        return None
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        return None
    if len(mesh.triangles) > max_faces:
        mesh = mesh.simplify_quadric_decimation(max_faces)
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.int32)


def build_scene(run_dir: str | Path, host: str = "127.0.0.1", port: int = 8080, max_points: int = 300_000,
                max_faces: int = 200_000, max_frustums: int = 400,
                log: Callable[[str], None] | None = None) -> ViewerScene:
    """Read the run, then start a viser server on host:port and put the run in it; returns once the whole
    scene (cloud, mesh, cameras, panel) is in the server, whose threads serve it until `scene.server.stop()`.
    `log` hears one line when the reading starts (after the checks that fail fast)."""
    viser = _viser()
    run_dir = Path(run_dir)
    run = load_run(run_dir)
    _check_port_free(host, port)     # viser would quietly move to the next free port: say so instead
    if log:
        log(f"loading {run_dir} ...")
    poses, sizes = [], []
    for f in iter_frames(run_dir, arrays=("cam_from_world", "intrinsic"), columns=("width_px", "height_px")):
        poses.append((f.frame_index, np.asarray(f.arrays["cam_from_world"], np.float64),
                      np.asarray(f.arrays["intrinsic"], np.float64)))
        sizes.append((int(f.row["width_px"]), int(f.row["height_px"])))
    # The frames an export with intrinsics (colmap, nerfstudio) would leave out, by the same rule, so the
    # viewer and the exports hold the same frames; said, not dropped silently.
    left_out = (unusable_frames([p[0] for p in poses], np.stack([p[1] for p in poses]),
                                np.stack([p[2] for p in poses]), sizes) if poses else {})
    usable = [p for p in poses if p[0] not in left_out]
    if not usable:
        raise ViewerError(f"{run_dir}: no frame with a usable camera to show"
                          + (f" ({len(left_out)} unusable: {describe_frames(sorted(left_out))})" if left_out else ""))
    if left_out and log:
        first = sorted(left_out)[0]
        log(f"warning: {len(left_out)} of {len(poses)} frames not shown, their cameras unusable "
            f"({describe_frames(sorted(left_out))}; frame {first}: {left_out[first]}), as the exports leave them out")
    pick = np.unique(np.linspace(0, len(usable) - 1, min(max_frustums, len(usable))).round().astype(int))
    shown = [usable[i] for i in pick]
    depth_scale = float(np.nanmedian(run.column("depth_median"))) if run.column("depth_median") is not None else 1.0
    frustum_scale = 0.08 * (depth_scale if np.isfinite(depth_scale) and depth_scale > 0 else 1.0)
    # The slow part (the cloud read and subsampled, the mesh decimated) before the server exists: a browser
    # that finds the port open finds the scene in it.
    cloud = _cloud(run_dir, max_points)
    mesh = _mesh(run_dir, max_faces)

    # viser prints a box with its URL as it starts, before the scene is in it (whatever `verbose` says): kept
    # off the terminal, so that the one URL a user (or a script waiting for it) sees is the caller's, after.
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, verbose=False)
    scene = ViewerScene(server=server, frames=[p[0] for p in shown], left_out=left_out)
    with server.atomic():            # connected browsers get the scene in one piece
        _add_scene(server, run, scene, shown, cloud, mesh, depth_scale, frustum_scale)
    return scene


def _add_scene(server, run, scene: ViewerScene, shown, cloud, mesh, depth_scale: float, frustum_scale: float) -> None:
    from viser import transforms as vtf
    server.scene.set_up_direction("-y")
    cloud_handle = None
    if cloud is not None:
        cloud_handle = server.scene.add_point_cloud("/cloud", cloud[0], cloud[1], point_size=frustum_scale / 8,
                                                    point_shape="rounded")
        scene.cloud_points = len(cloud[0])
    mesh_handle = None
    if mesh is not None:
        mesh_handle = server.scene.add_mesh_simple("/mesh", mesh[0], mesh[1], color=(200, 200, 200),
                                                   side="double", visible=False)
        scene.mesh_faces = len(mesh[1])

    colours = time_colours(len(shown))
    for (frame, cam_from_world, K), colour in zip(shown, colours):
        world_from_cam = np.linalg.inv(cam_from_world)
        H, W = 2.0 * K[1, 2], 2.0 * K[0, 2]              # principal point at the centre (pose encoding)
        scene.frustums.append(server.scene.add_camera_frustum(
            f"/cameras/frame-{frame:06d}", fov=2.0 * math.atan2(H / 2.0, K[1, 1]), aspect=W / H,
            scale=frustum_scale, color=tuple(int(c) for c in colour),
            wxyz=vtf.SO3.from_matrix(world_from_cam[:3, :3]).wxyz, position=world_from_cam[:3, 3]))

    _look_from_behind(server, [np.linalg.inv(p[1]) for p in shown], depth_scale,
                      np.median(cloud[0], axis=0) if cloud is not None else None)
    _panel(server, run, scene, mesh_handle, cloud_handle, frustum_scale)


def _check_port_free(host: str, port: int) -> None:
    import socket
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # a closed port in TIME_WAIT is free
        try:
            probe.bind((host, port))
        except OSError as exc:
            raise ViewerError(f"port {port} on {host} is in use ({exc.strerror}): pick another with --port") from None


def _look_from_behind(server, world_from_cams: list[np.ndarray], depth_scale: float,
                      cloud_centre: np.ndarray | None) -> None:
    """The browser's first view: from behind and above the first camera, at the middle of the cameras and
    the cloud."""
    centres = np.stack([m[:3, 3] for m in world_from_cams])
    extent = max(float(np.ptp(centres, axis=0).max()), depth_scale if np.isfinite(depth_scale) else 1.0, 1e-3)
    look_at = centres.mean(0) if cloud_centre is None else (centres.mean(0) + cloud_centre) / 2
    forward = world_from_cams[0][:3, 2]
    up = np.array([0.0, -1.0, 0.0])
    server.initial_camera.look_at = tuple(look_at)
    server.initial_camera.up = tuple(up)
    server.initial_camera.position = tuple(look_at - 2.0 * extent * forward + 1.5 * extent * up)


def _panel(server, run, scene: ViewerScene, mesh_handle, cloud_handle, frustum_scale: float) -> None:
    gui = server.gui
    gui.add_markdown(f"**{run.job.get('job', {}).get('name', run.run_dir.name)}**: {run.num_frames:,} frames, "
                     + ("the oracle (ground truth)" if run.oracle else f"policy `{run.policy}`")
                     + f"; {scene.cloud_points:,} points shown"
                     + (f", mesh {scene.mesh_faces:,} faces" if scene.mesh_faces else "")
                     + (f"; {len(scene.left_out):,} frames not shown, their cameras unusable "
                        f"({describe_frames(sorted(scene.left_out))})" if scene.left_out else ""))
    if mesh_handle is not None:
        show_mesh = gui.add_checkbox("mesh", False)
        show_cloud = gui.add_checkbox("cloud", True)

        @show_mesh.on_update
        def _(_event) -> None:
            mesh_handle.visible = show_mesh.value

        @show_cloud.on_update
        def _(_event) -> None:
            if cloud_handle is not None:
                cloud_handle.visible = show_cloud.value

    frames = scene.frames
    low, high, step = slider_range(frames)
    strides = set(np.diff(frames).tolist())
    spacing = ("" if len(frames) < 2 else ", every frame" if strides == {1} else
               f", every {step} frames" if strides == {step} else f", frames {low}-{high}")
    with gui.add_folder("frame"):
        slider = gui.add_slider("frame", low, high, step, low,
                                hint="the frame number (frame_index in frames.parquet) of a shown camera")
        frame_caption = gui.add_markdown("")
        image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="image")
        depth = gui.add_image(np.zeros((8, 8, 3), np.uint8), format="png",    # lossless: the bar's labels
                              label=f"depth ({'m' if run.units == 'metres' else run.units}), 2-98 % range")
    scene.frame_slider, scene.frame_caption, scene.depth_image = slider, frame_caption, depth

    def show_frame(i: int, asked: int | None = None) -> None:
        frame = frames[i]
        for k, handle in enumerate(scene.frustums):
            handle.scale = frustum_scale * (2.5 if k == i else 1.0)
        row = int(np.searchsorted(run.stream["frame_index"], frame))
        frame_caption.content = (f"frame **{frame}** (source frame {int(run.stream['source_frame_index'][row])}): "
                                 f"camera {i + 1} of {len(frames)} shown{spacing}")
        if asked is not None and asked != frame:
            # Said, not snapped silently: the number typed has no camera shown, and why.
            why = (f"its camera is unusable: {scene.left_out[asked]}" if asked in scene.left_out
                   else "its camera is not among those shown")
            frame_caption.content += f"; frame {asked} has no camera shown ({why}): this is the nearest that has"
        try:
            image.image = _fit_width(load_rgb(run.image_path(frame)))
        except StageError:
            pass                # a decoded frame deleted since: the panel keeps the last image
        chunk, in_chunk = int(run.stream["chunk_index"][row]), int(run.stream["row_in_chunk"][row])
        scene.depth_panel = depth_panel(np.asarray(open_chunk(run.run_dir, chunk, ("depth",))["depth"][in_chunk],
                                                   np.float32), run.units)
        depth.image = scene.depth_panel.image

    asked: list[int] = []

    def on_frame(_event) -> None:
        i = nearest_frame(frames, slider.value)
        if frames[i] != slider.value:
            asked.append(int(round(slider.value)))
            slider.value = frames[i]      # a number between two shown frames: to the nearer (calls this again)
            return
        show_frame(i, asked.pop() if asked else None)

    slider.on_update(on_frame)
    show_frame(0)

    if run.oracle:
        scene.retention_note = "no retention record: an oracle run (the input's ground truth) has no KV cache"
    elif run.retention is None or len(run.retention["frames_seen"]) == 0:
        scene.retention_note = "no retention record in this run (policy `full`, or streamed before the record existed)"
    if scene.retention_note:
        gui.add_markdown(scene.retention_note)
        return
    scene.chunks = sorted(int(s) for s in np.unique(run.retention["frames_seen"]))
    with gui.add_folder("retention"):
        moment = gui.add_slider("chunk end", 0, len(scene.chunks) - 1, 1, len(scene.chunks) - 1)
        moment_caption = gui.add_markdown("")
        held = gui.add_image(np.zeros((8, 8, 3), np.uint8), label="layers (rows) x source frames")

    def show_moment(i: int) -> None:
        seen = scene.chunks[i]
        share, edges = share_matrix(run, seen)
        rows = np.repeat(colourise(share, "inferno", gamma=0.5), max(1, 96 // share.shape[0]), axis=0)
        held.image = _fit_width(rows)
        moment_caption.content = (f"after {seen:,} frames: each row a global layer, each column a bin of source "
                                  f"frames {int(edges[0])}-{int(edges[-1])}; bright = more of that layer's cache")

    moment.on_update(lambda _event: show_moment(int(moment.value)))
    show_moment(len(scene.chunks) - 1)
