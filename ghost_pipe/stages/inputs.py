"""The input as the stages open it: its kinds, the decode parameters, the reader that opens a video, an image
folder or a benchmark sequence (`ghost_pipe.datasets`), which frames are selected, and the official
preprocessing to model resolution. The decode stage (stages/decode.py) writes what these select; the stages
after it that go back to the input (evaluate's ground truth, the oracle, the source-resolution frames) open it
with the same reader and parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal

import numpy as np
import torch

from ghost_pipe.datasets.frame import DatasetError, Frame, FrameSource, IndexedFrameSource
from ghost_pipe.datasets.sampling import nearest_to_grid
from ghost_pipe.model.preprocess import preprocess_image, target_size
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
