"""Decode stage: a video, an image folder or a benchmark sequence -> frames at model resolution, lossless.

    frames/images/000000.png ...   the model's input after the official preprocessing, as 8-bit PNG: the
                                   preprocessing quantises to uint8 before dividing by 255, so the PNG holds
                                   exactly the tensor the model sees
    frames/frames.parquet          frame index, source frame index, container timestamp, sizes, each frame's
                                   source -> model pixel map; with known intrinsics ([input] intrinsics or
                                   intrinsics_file) the camera at the source resolution in its file metadata
                                   (a per-frame table's: each decoded frame's, in frame_index order)

Frames are read one at a time from the dataset readers (`ghost_pipe.datasets`); the whole video is never in
memory. The folder is built under a temporary name and renamed when complete.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Literal

import cv2
import numpy as np
import torch

from ghost_pipe.datasets.calibration import CalibrationError, KnownIntrinsics, PerFrameIntrinsics
from ghost_pipe.datasets.frame import DatasetError, Frame, FrameSource, IndexedFrameSource
from ghost_pipe.datasets.sampling import nearest_to_grid
from ghost_pipe.io.atomic import commit_dir
from ghost_pipe.io.run_folder import FRAMES_DIR, FRAMES_TABLE
from ghost_pipe.io.parquet_schemas import (FRAMES_SCHEMA, KNOWN_INTRINSICS_META, SOURCE_MAP_COLUMNS, make_table,
                                           write_table_atomic)
from ghost_pipe.model.heap_reuse import keep_freed_memory
from ghost_pipe.model.preprocess import preprocess_image, target_size
from ghost_pipe.stages.context import StageContext, StageError
from ghost_pipe.stages.params import check_choices, param

INPUT_KINDS = ("auto", "video", "images", "7scenes", "nrgbd", "bonn", "long3d")   # as ghost_pipe.datasets.registry
GT_KINDS = ("7scenes", "nrgbd", "bonn", "long3d")   # inputs that carry ground truth


@dataclass(frozen=True)
class DecodeParams:
    width: int = param(518, "model input width, pixels (518 = official); the height follows the aspect ratio")
    mode: Literal["crop", "pad", "eval"] = param(
        "crop", "crop / pad: the official preprocessing; eval: the benchmark evaluators' crop-resize "
                "(datasets/crop_resize.py), for comparable metrics")
    start: int = param(0, "first source frame considered")
    end: int = param(0, "one past the last source frame considered; 0 = to the end")
    stride: int = param(1, "every stride-th source frame")
    target_frames: int = param(0, "> 0: choose the stride so that about this many frames remain")
    max_frames: int = param(0, "> 0: at most this many frames")
    reduce: Literal["first", "linspace"] = param(
        "first", "how max_frames cuts: keep the first frames, or linspace: spread them evenly")
    require_all_frames: bool = param(
        False, "refuse an input that decodes fewer frames than it declares (a video cut short); false: warn and go on")
    # Videos, by presentation time (seconds from the video's start, as frames.parquet's timestamp_s), beside
    # the frame-index options: right for variable-frame-rate video, where index / fps is not the time.
    start_s: float = param(0.0, "a video's first time considered, seconds; 0 = the start")
    end_s: float = param(0.0, "a video's frames before this time, seconds; 0 = to the end")
    fps: float = param(0.0, "> 0: at most this many frames a second, the frames nearest a regular time grid")

    # Added after runs existed: in the stage key only when set (jobs/runner.key_params), so older
    # run folders keep their keys.
    KEY_WHEN_SET = ("require_all_frames", "start_s", "end_s", "fps")

    def by_time(self) -> bool:
        """Whether the selection needs the frames' presentation timestamps (a video's)."""
        return bool(self.start_s or self.end_s or self.fps)

    def validate(self) -> None:
        if self.width < 14 or self.width % 14:
            raise ValueError(f"[decode] width must be a positive multiple of 14, got {self.width}")
        check_choices(self, "decode")
        for name in ("start", "end", "target_frames", "max_frames"):
            if getattr(self, name) < 0:
                raise ValueError(f"[decode] {name} must be >= 0, got {getattr(self, name)}")
        if self.stride < 1:
            raise ValueError(f"[decode] stride must be >= 1, got {self.stride}")
        if self.target_frames and self.stride != 1:
            raise ValueError("[decode] give stride or target_frames, not both")
        if self.end and self.end <= self.start:
            raise ValueError(f"[decode] end ({self.end}) must be greater than start ({self.start})")
        for name in ("start_s", "end_s", "fps"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"[decode] {name} must be a number of seconds >= 0, got {value}"
                                 if name != "fps" else f"[decode] fps must be >= 0 (0 = every frame), got {value}")
        if self.start_s and self.start:
            raise ValueError("[decode] give start (a frame index) or start_s (seconds), not both")
        if self.end_s and self.end:
            raise ValueError("[decode] give end (a frame index) or end_s (seconds), not both")
        if self.end_s and self.end_s <= self.start_s:
            raise ValueError(f"[decode] end_s ({self.end_s}) must be greater than start_s ({self.start_s})")
        if self.fps and (self.stride != 1 or self.target_frames):
            raise ValueError("[decode] give fps (frames a second, by time) or stride / target_frames (by frame "
                             "count), not both")


VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts", ".mts")


def detect_kind(path: Path) -> str:
    """The input kind of a path, from its layout (every benchmark has a recognisable file)."""
    if path.is_file():
        return "video"
    if not path.is_dir():
        raise DatasetError(path, "input does not exist")
    if next(path.glob("frame-*.color.png"), None) is not None:
        return "7scenes"
    if (path / "poses.txt").is_file() and (path / "images").is_dir() and (path / "depth").is_dir():
        return "nrgbd"
    if (path / "groundtruth.txt").is_file() and (path / "rgb").is_dir():
        return "bonn"
    if (path / "images" / "scan_images").is_dir():
        return "long3d"
    return "images"


def open_source(path: str | Path, kind: str = "auto") -> tuple[FrameSource, str]:
    """The dataset reader for an input, over all its frames (decode does its own selection), and its kind."""
    from ghost_pipe.datasets.registry import open_sequence
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "input does not exist")
    if kind == "auto":
        kind = detect_kind(path)
    if kind not in INPUT_KINDS:
        raise ValueError(f"unknown input kind {kind!r}; known: {', '.join(INPUT_KINDS)}")
    if kind == "video":
        if path.is_dir():
            raise DatasetError(path, "is a folder, not a video file (use kind = \"images\")")
        return open_sequence("video", path), kind
    if path.is_file():
        raise DatasetError(path, f"is a file; input kind {kind!r} needs a folder")
    return open_sequence(kind, path, sampling="first"), kind


def select_indices(num_source: int, p: DecodeParams, timestamps: list[float | None] | None = None) -> list[int]:
    """Source frame indices the decode flags choose from a sequence of `num_source` frames; the time options
    (start_s, end_s, fps) choose by the frames' presentation `timestamps` (seconds, in presentation order: a
    video's `VideoFile.timestamps()`), which they need."""
    end = min(p.end or num_source, num_source)
    candidates: range | list[int] = range(p.start, end)
    if p.by_time():
        if timestamps is None or len(timestamps) < end or any(t is None for t in timestamps[p.start:end]):
            raise ValueError("[decode] start_s / end_s / fps select by the frames' presentation timestamps, "
                             "which this input does not have; use start / end / stride")
        eps = 1e-6                       # a microsecond: a time written in the job matches its frame's PTS
        candidates = [i for i in candidates if timestamps[i] >= p.start_s - eps
                      and not (p.end_s and timestamps[i] >= p.end_s - eps)]
        if p.fps:
            candidates = [candidates[j] for j in nearest_to_grid([timestamps[i] for i in candidates], p.fps)]
    stride = p.stride
    if p.target_frames:
        # nerfstudio's rule: spacing = available // target ("results may not be exact").
        stride = max(1, len(candidates) // p.target_frames)
    chosen = list(candidates[::stride])
    if p.max_frames and len(chosen) > p.max_frames:
        if p.reduce == "first":
            chosen = chosen[: p.max_frames]
        else:
            positions = np.linspace(0, len(chosen) - 1, p.max_frames, dtype=int)
            chosen = [chosen[i] for i in positions]
    return chosen


def iter_selected(source: FrameSource, p: DecodeParams) -> Iterator[Frame]:
    """Selected frames in order, one in memory at a time; `Frame.index` renumbered 0, 1, ..."""
    from ghost_pipe.datasets.video import VideoFile
    if isinstance(source, IndexedFrameSource):
        for index, source_index in enumerate(select_indices(len(source), p)):
            frame = source[source_index]     # reader built over all frames: position == source index
            frame.index = index
            yield frame
        return
    assert isinstance(source, VideoFile)
    lazy = not (p.by_time() or p.target_frames or (p.max_frames and p.reduce == "linspace"))
    if lazy:
        # Needs no frame count (containers only estimate it): start/stride/end/first-N decided on the fly.
        wanted = None
        step, end, limit = p.stride, p.end or math.inf, p.max_frames or math.inf
    else:
        # By time: the presentation timestamps from the container's packets (no decoding), then by index.
        stamps = source.timestamps() if p.by_time() else None
        wanted = select_indices(len(source) if stamps is None else len(stamps), p, stamps)
        if not wanted:
            return
        end, limit = wanted[-1] + 1, len(wanted)
    first = p.start if wanted is None else wanted[0]
    wanted_set = set(wanted) if wanted is not None else None
    # The reader converts to RGB only the frames asked for (the others are decoded and dropped).
    reader = (VideoFile(source.path, stride=math.gcd(first, step) or 1) if wanted_set is None
              else VideoFile(source.path, only=wanted_set))
    index = 0
    try:
        for frame in reader:
            i = frame.source_index
            if i >= end or index >= limit:
                break
            if i < first or (wanted_set is not None and i not in wanted_set) or (wanted_set is None and (i - first) % step):
                continue
            frame.index = index
            index += 1
            yield frame
    except DatasetError as exc:
        if index == 0:
            raise
        raise DatasetError(source.path, f"decoding failed after {index} frames ({exc.problem})") from None


def selected_indices(source: FrameSource, p: DecodeParams) -> list[int]:
    """The source indices the selection takes, before decoding (the progress bar, the truncation check, the
    plan): from the declared frame count, or for the time options from the video's presentation timestamps
    (a packet scan)."""
    from ghost_pipe.datasets.video import VideoFile
    if p.by_time() and isinstance(source, VideoFile):
        stamps = source.timestamps()
        return select_indices(len(stamps), p, stamps)
    return select_indices(len(source), p)


def model_size(width: int, height: int, p: DecodeParams) -> tuple[int, int]:
    """(H, W) of a source frame of this size after the preprocessing (eval: the crop-mode size)."""
    new_w, new_h = target_size(width, height, mode="crop" if p.mode == "eval" else p.mode, target=p.width)
    if p.mode in ("crop", "eval"):
        return min(new_h, p.width), new_w
    return p.width, p.width


def probe(path: str | Path, kind: str, p: DecodeParams) -> dict:
    """Open the input and read its first selected frame: kind, model-resolution size, frame estimate.

    Used to validate a job before anything runs (a missing file, a file that is not a video, a video with
    no frames, a selection that is empty all fail here with one line)."""
    source, kind = open_source(path, kind)
    try:
        frame = next(iter_selected(source, p))
    except StopIteration:
        by_time = f", start_s={p.start_s}, end_s={p.end_s}, fps={p.fps}" if p.by_time() else ""
        raise DatasetError(path, f"no frames selected (start={p.start}, end={p.end}, stride={p.stride}{by_time}, "
                                 f"{len(source)} source frames)") from None
    height, width = model_size(frame.width, frame.height, p)
    selected = selected_indices(source, p)      # a video's: its container's count, or its timestamps
    return {"kind": kind, "height": height, "width": width, "frames_estimate": len(selected),
            "source_width": frame.width, "source_height": frame.height, "source_indices": selected,
            "source_turn_deg": upright_turn(source)}


def upright_turn(source: FrameSource) -> int | None:
    """The clockwise degrees a video's display matrix turned its stored frames to make them upright (0: none),
    None where that is not known or not a plain turn (images, a matrix with a flip): for known intrinsics
    given for the frames as stored."""
    from ghost_pipe.datasets.video import VideoFile
    if not isinstance(source, VideoFile) or source.mirrored:
        return None
    return source.rotation_deg


def source_to_model(frame: Frame, p: DecodeParams, height: int, width: int) -> tuple[float, float, float, float]:
    """(scale_x, scale_y, offset_x, offset_y) with u_model = scale_x u_source + offset_x (and v alike), pixel
    centres at integer coordinates: the resize, crop or pad the preprocessing applied to this frame. With it,
    K_source = [[fx / sx, 0, (cx - ox) / sx], [0, fy / sy, (cy - oy) / sy], [0, 0, 1]]."""
    w, h = frame.width, frame.height
    if p.mode == "eval":
        from ghost_pipe.datasets.crop_resize import source_to_model as crop_resize_map
        s, ox, oy = crop_resize_map(w, h, frame.intrinsic, width, height)
        return s, s, ox, oy
    new_w, new_h = target_size(w, h, mode=p.mode, target=p.width)
    sx, sy = new_w / w, new_h / h
    ox, oy = 0.5 * sx - 0.5, 0.5 * sy - 0.5               # resizing scales pixel corners, not centres
    if p.mode == "crop" and new_h > height:
        oy -= (new_h - height) // 2
    elif p.mode == "pad":
        ox += (width - new_w) // 2
        oy += (height - new_h) // 2
    return sx, sy, ox, oy


def preprocess(frame: Frame, p: DecodeParams) -> torch.Tensor:
    """One source frame -> the float [3, H, W] model input of the job's preprocessing mode."""
    if p.mode == "eval":
        from ghost_pipe.datasets.crop_resize import crop_resize_frame
        height, width = model_size(frame.width, frame.height, p)
        rgb = crop_resize_frame(frame, width, height).rgb
        return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
    return preprocess_image(frame.rgb, mode=p.mode, target=p.width)


def quantise(image: torch.Tensor) -> np.ndarray:
    """float [3, H, W] in {k / 255} -> uint8 H x W x 3 (exact: the preprocessing's values are k / 255)."""
    return (image * 255.0).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()


def load_frame(path: str | Path) -> torch.Tensor:
    """A decoded frame PNG -> the float [3, H, W] tensor the model sees (as `preprocess_image` made it)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise StageError(f"{path}: cannot read decoded frame (deleted or corrupt; re-run decode)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0


def load_rgb(path: str | Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise StageError(f"{path}: cannot read decoded frame (deleted or corrupt; re-run decode)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def run_decode(ctx: StageContext, input_path: str | Path, kind: str, p: DecodeParams,
               known: KnownIntrinsics | PerFrameIntrinsics | None = None) -> dict:
    """Write frames/ (PNG per frame + frames.parquet). Returns a summary for the stage manifest.

    `known`: the input's known camera at the source resolution; every frame must fit it (its size, the
    principal point inside), and frames.parquet records it (file metadata KNOWN_INTRINSICS_META) beside
    each frame's source -> model pixel map, which takes it to the model's grid (stages/intrinsics.py). A
    per-frame table (PerFrameIntrinsics) needs a row for every decoded source frame; each frame's camera is
    recorded, in frame_index order."""
    p.validate()
    # Each decoded frame is a fresh 6 MB array at 1080p, which glibc would map and unmap anew every frame (a
    # thousand page faults a frame with PyAV's arrays: tests/benchmarks/README.md, "Video decode"); kept
    # freed memory reuses it, as the CPU step does.
    keep_freed_memory()
    source, kind = open_source(input_path, kind)
    # The reader's warnings (a benchmark scene of another length) and the calibration's (distortion ignored).
    for message in (*getattr(source, "warnings", ()), *(known.warnings if known else ())):
        ctx.warn(message)
        ctx.emit("input_warning", message=message)
    final = ctx.path(FRAMES_DIR)
    tmp = ctx.path(f".{FRAMES_DIR}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "images").mkdir(parents=True)
    columns: dict[str, list] = {name: [] for name in FRAMES_SCHEMA.names}
    size: tuple[int, int] | None = None
    fits: tuple[int, int] | None = None                  # the source size checked against `known`
    per_frame = isinstance(known, PerFrameIntrinsics)
    cameras: dict[str, list[float]] = {k: [] for k in ("fx", "fy", "cx", "cy")}   # a per-frame table's, decoded
    total = len(selected_indices(source, p)) if len(source) else None
    bar = ctx.progress(total=total, desc="decode")
    try:
        for frame in iter_selected(source, p):
            ctx.check_stop()
            if known is not None and (per_frame or (frame.width, frame.height) != fits):
                if fits is not None and (frame.width, frame.height) != fits:  # a camera in pixels: of one size
                    raise StageError(f"{frame.path or input_path}: frame {frame.source_index} is "
                                     f"{frame.width}x{frame.height}, the first {fits[0]}x{fits[1]}: known intrinsics "
                                     f"({known.origin}) are for one source size; give frames of one size")
                try:
                    camera = known.camera_for(frame.source_index)
                    camera.check_frame(frame.width, frame.height, f"frame {frame.source_index} of {input_path}",
                                       upright_turn(source))
                except CalibrationError as exc:
                    raise StageError(str(exc)) from None
                fits = (frame.width, frame.height)
                if per_frame:
                    for key in cameras:
                        cameras[key].append(getattr(camera, key))
            image = preprocess(frame, p)
            if size is None:
                size = (image.shape[1], image.shape[2])
            elif (image.shape[1], image.shape[2]) != size:
                raise StageError(f"{frame.path}: frame {frame.source_index} is {image.shape[2]}x{image.shape[1]} "
                                 f"after preprocessing, the first frame {size[1]}x{size[0]}: mixed frame sizes "
                                 "are not supported")
            name = f"images/{frame.index:06d}.png"
            # PNG level 1: lossless and fast; the frames are read back once per later stage.
            if not cv2.imwrite(str(tmp / name), cv2.cvtColor(quantise(image), cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                raise StageError(f"{tmp / name}: cannot write frame (disk full?)")
            columns["frame_index"].append(frame.index)
            columns["source_frame_index"].append(frame.source_index)
            columns["timestamp_s"].append(frame.timestamp)
            columns["image_path"].append(f"{FRAMES_DIR}/{name}")
            columns["width_px"].append(size[1])
            columns["height_px"].append(size[0])
            columns["orig_width_px"].append(frame.width)
            columns["orig_height_px"].append(frame.height)
            for key, value in zip(SOURCE_MAP_COLUMNS, source_to_model(frame, p, *size)):
                columns[key].append(value)
            bar.update(1)
            ctx.on_progress("decode", len(columns["frame_index"]), total or 0)
    except DatasetError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise StageError(str(exc)) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        bar.close()
    n = len(columns["frame_index"])
    if n == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        raise StageError(f"{input_path}: no frames decoded (selection {asdict(p)})")
    missing = (total or 0) - n
    if missing > 0:
        # The source declared more than it gave (a video whose index survived a cut, a container's count).
        last = columns["source_frame_index"][-1]
        message = (f"{input_path}: declares {len(source)} frames ({total} selected) but only {n} decoded; the "
                   f"input ends after source frame {last} (a truncated or damaged file?)")
        if p.require_all_frames:
            shutil.rmtree(tmp, ignore_errors=True)
            raise StageError(message + "; [decode] require_all_frames = true refuses it")
        ctx.warn(message + "; the run goes on with what decoded ([decode] require_all_frames = true refuses)")
        ctx.emit("input_truncated", declared=len(source), selected=total, decoded=n, last_source_frame=last)
    meta = {"source_path": str(Path(input_path).resolve()), "source_kind": kind,
            "source_frames": len(source), "fps": getattr(source, "fps", None),
            "preprocess_mode": p.mode, "target_width": p.width,
            "scale_units": "none (no world quantities in this table)"}
    summary_known = None
    if per_frame:
        meta[KNOWN_INTRINSICS_META] = {"per_frame": cameras, "width": fits[0], "height": fits[1],
                                       "origin": known.origin}
        summary_known = {"per_frame": n, "fx_range": [min(cameras["fx"]), max(cameras["fx"])],
                         "width": fits[0], "height": fits[1], "origin": known.origin}
    elif known is not None:                # absent without known intrinsics: the table's bytes stay as they were
        meta[KNOWN_INTRINSICS_META] = summary_known = {
            "fx": known.fx, "fy": known.fy, "cx": known.cx, "cy": known.cy,
            "width": fits[0], "height": fits[1], "origin": known.origin}
    write_table_atomic(make_table(columns, FRAMES_SCHEMA, meta), tmp / Path(FRAMES_TABLE).name)
    commit_dir(tmp, final)
    return {"frames": n, "height": size[0], "width": size[1], "kind": kind, "source_frames": len(source),
            **({"frames_selected": total, "frames_missing": missing} if missing > 0 else {}),
            **({"known_intrinsics": summary_known} if known is not None else {})}
