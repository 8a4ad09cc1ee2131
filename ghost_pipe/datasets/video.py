"""A video file decoded lazily with OpenCV: one frame in memory at a time, never the whole video."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2

from ghost_pipe.datasets.frame import DatasetError, Frame, FrameSource, require_readable


class VideoFile(FrameSource):
    """Every `stride`-th decoded frame, at most `max_frames` of them, with container timestamps.

    Timestamps come from the decoder's position (CAP_PROP_POS_MSEC, the container PTS), not from
    index / fps, which would be wrong for variable-frame-rate video. `len()` relies on the container's
    frame count, which some containers only estimate; iteration yields what actually decodes.
    """

    def __init__(self, path: str | Path, *, stride: int = 1, max_frames: int | None = None) -> None:
        self.path = Path(path)
        if stride < 1:
            raise ValueError(f"stride must be at least 1, got {stride}")
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        self.name = self.path.stem
        self.stride = stride
        self.max_frames = max_frames
        capture = self._open()
        try:
            self.fps = float(capture.get(cv2.CAP_PROP_FPS)) or None
            self.container_frame_count = max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
            self.width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
            self.height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        finally:
            capture.release()

    def _open(self) -> cv2.VideoCapture:
        require_readable(self.path, "video file")
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise DatasetError(self.path, "cannot open video (corrupt, or a codec OpenCV lacks)")
        return capture

    def __len__(self) -> int:
        count = -(-self.container_frame_count // self.stride)
        return count if self.max_frames is None else min(count, self.max_frames)

    def __iter__(self) -> Iterator[Frame]:
        capture = self._open()
        try:
            index = 0
            source_index = 0
            while self.max_frames is None or index < self.max_frames:
                wanted = source_index % self.stride == 0
                # grab() advances without the colour conversion; retrieve() only for the frames we keep.
                if not capture.grab():
                    break
                if wanted:
                    ok, bgr = capture.retrieve()
                    if not ok:
                        raise DatasetError(self.path, f"cannot decode frame {source_index}")
                    timestamp = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    yield Frame(index=index, source_index=source_index, timestamp=timestamp,
                                rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), path=self.path)
                    index += 1
                source_index += 1
            if index == 0:
                raise DatasetError(self.path, "no frame could be decoded")
        finally:
            capture.release()
