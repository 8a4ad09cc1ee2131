"""The source frames behind a run's decoded frames, as image files at the source resolution (the COLMAP
export's default: the images a 3DGS trainer reads beside cameras at their resolution).

Decode records where each frame came from: frames.parquet's file metadata names the input (`source_path`,
`source_kind`), each row the frame's position in it (`source_frame_index`) and its size (`orig_width_px`,
`orig_height_px`). The input is opened again with the reader decode used (stages/inputs.open_source), so a
frame here holds the pixels decode preprocessed, before the crop and resize: 8-bit RGB, upright.

    write_source_frames(run_dir, frame_indices, dest)    the frames as files in `dest`; their names, in order

Names and files:
- an image folder's or a benchmark's frame keeps its file's name (`frame-000000.color.png`). The file is
  hard-linked into `dest` when both are on one file system, else copied, when its pixels read as they are (no
  EXIF rotation, every channel: what PIL and imageio give a trainer) are the frame's; a file they are not (an
  EXIF-rotated JPEG, a grey, 16-bit or RGBA image) is written as the frame's PNG, `<stem>.png`;
- a video's frame is decoded again and written as PNG (lossless), `frame_<source frame index:06d>.png`;
- a name met twice (two folders of a benchmark) gets the source frame index in front: `000012_<name>`.

The input must still be what the run decoded: a missing input, another frame count, a frame of another size,
or a first frame that does not preprocess to the decoded one is refused with a one-line StageError that
names `--resolution model` (the decoded frames, which the run folder holds).
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from ghost_pipe.datasets.frame import DatasetError, Frame, IndexedFrameSource
from ghost_pipe.io.parquet_schemas import read_metadata
from ghost_pipe.io.run_folder import FRAMES_TABLE
from ghost_pipe.stages.context import StageError
from ghost_pipe.stages.inputs import DecodeParams, open_source, preprocess, quantise
from ghost_pipe.stages.decoded_frames import load_rgb

VIDEO_FRAME_NAME = "frame_{:06d}.png"
# The first frame, preprocessed again, against its decoded PNG: mean absolute difference in grey levels. The
# same image resampled on another CPU differs by rounding (well under one level); another image by tens.
SAME_FRAME_LEVELS = 1.0
_ROWS = ("frame_index", "source_frame_index", "image_path", "orig_width_px", "orig_height_px")
_FALLBACK = "(--resolution model exports the decoded frames the run folder holds)"


def write_source_frames(run_dir: str | Path, frame_indices: list[int], dest: Path) -> list[str]:
    """The source frames of the run's frames `frame_indices` (decode's numbering) written into `dest`
    (module docstring); returns each one's file name, in the order given."""
    run_dir = Path(run_dir)
    meta = read_metadata(run_dir / FRAMES_TABLE)
    rows = {r["frame_index"]: r for r in pq.read_table(run_dir / FRAMES_TABLE, columns=list(_ROWS)).to_pylist()}
    wanted = [rows[i] for i in frame_indices]
    input_path = meta.get("source_path")
    if not input_path:
        raise StageError(f"{run_dir / FRAMES_TABLE}: names no input (a run decoded before it was recorded) "
                         f"{_FALLBACK}")
    try:
        source, kind = open_source(input_path, meta.get("source_kind", "auto"))
    except DatasetError as exc:
        raise StageError(f"{exc}: the run's input cannot be opened again for its source frames {_FALLBACK}") from None
    declared = meta.get("source_frames")
    if declared is not None and int(declared) != len(source):
        raise StageError(f"{input_path}: has {len(source)} frames, {declared} when the run decoded it: not the "
                         f"input the run used {_FALLBACK}")
    params = DecodeParams(width=int(meta.get("target_width", 518)), mode=meta.get("preprocess_mode", "crop"))
    dest.mkdir(parents=True, exist_ok=True)
    names: dict[int, str] = {}
    used: set[str] = set()
    try:
        for n, (row, frame) in enumerate(_frames(source, wanted)):
            if (frame.width, frame.height) != (row["orig_width_px"], row["orig_height_px"]):
                raise StageError(f"{frame.path or input_path}: source frame {row['source_frame_index']} is "
                                 f"{frame.width}x{frame.height}, {row['orig_width_px']}x{row['orig_height_px']} "
                                 f"when the run decoded it: not the input the run used {_FALLBACK}")
            if n == 0:
                _check_same_frame(frame, row, run_dir, params, input_path)
            names[row["frame_index"]] = _write(frame, row["source_frame_index"], kind == "video", dest, used)
    except DatasetError as exc:
        raise StageError(f"{exc} {_FALLBACK}") from None
    return [names[i] for i in frame_indices]


def _frames(source, wanted: list[dict]) -> Iterator[tuple[dict, Frame]]:
    """(row, its source frame) for each wanted row: read by index from a folder or a benchmark, decoded in
    order from a video (one frame in memory; every frame between them decoded, the others not converted)."""
    if isinstance(source, IndexedFrameSource):
        for row in wanted:
            yield row, source[row["source_frame_index"]]
        return
    from ghost_pipe.datasets.video import VideoFile
    by_index = {row["source_frame_index"]: row for row in wanted}
    order = sorted(by_index)
    if not order:
        return
    stride = math.gcd(*order) or 1
    left = set(order)
    for frame in VideoFile(source.path, stride=stride):
        if frame.source_index in left:
            left.discard(frame.source_index)
            yield by_index[frame.source_index], frame
            if not left:
                return
        if frame.source_index > order[-1]:
            break
    raise StageError(f"{source.path}: the video ends before source frame {min(left)}, which the run decoded: not "
                     f"the input the run used {_FALLBACK}")


def _check_same_frame(frame: Frame, row: dict, run_dir: Path, params: DecodeParams, input_path: str) -> None:
    """StageError unless `frame`, preprocessed as decode did, is the run's decoded frame (within resampling's
    rounding on another CPU)."""
    again = quantise(preprocess(frame, params)).astype(np.float64)
    decoded = load_rgb(run_dir / row["image_path"]).astype(np.float64)
    differs = again.shape != decoded.shape or float(np.abs(again - decoded).mean()) > SAME_FRAME_LEVELS
    if differs:
        raise StageError(f"{frame.path or input_path}: source frame {row['source_frame_index']} is not the frame the "
                         f"run decoded ({row['image_path']}): the input changed since the run {_FALLBACK}")


def _unique(name: str, source_index: int, used: set[str]) -> str:
    if name in used:
        name = f"{source_index:06d}_{name}"
    used.add(name)
    return name


def _write(frame: Frame, source_index: int, from_video: bool, dest: Path, used: set[str]) -> str:
    """One frame into `dest` (module docstring): its file linked or copied where its pixels are the frame's,
    else the frame as PNG; returns the name."""
    path = frame.path
    if from_video or path is None:
        name = _unique(VIDEO_FRAME_NAME.format(source_index), source_index, used)
        _write_png(dest / name, frame.rgb)
        return name
    if _reads_as(path, frame.rgb):
        name = _unique(path.name, source_index, used)
        _link_or_copy(path, dest / name)
    else:
        name = _unique(f"{path.stem}.png", source_index, used)
        _write_png(dest / name, frame.rgb)
    return name


def _reads_as(path: Path, rgb: np.ndarray) -> bool:
    """Whether the file's pixels as stored (no EXIF rotation, every channel and bit) are `rgb`'s."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return (raw is not None and raw.dtype == np.uint8 and raw.ndim == 3 and raw.shape[2] == 3
            and raw.shape[:2] == rgb.shape[:2] and np.array_equal(raw[:, :, ::-1], rgb))


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:                  # another file system (EXDEV), or one without hard links
        shutil.copyfile(src, dst)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    # PNG level 1: lossless and fast, as decode writes its frames.
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise StageError(f"{path}: cannot write the source frame (disk full?)")


__all__ = ["SAME_FRAME_LEVELS", "VIDEO_FRAME_NAME", "write_source_frames"]
