"""A video file decoded lazily with PyAV (FFmpeg's libraries): one frame in memory at a time, never the whole
video; the video as a phone writes it.

- Rotation: a phone films portrait by storing landscape frames and a display matrix in the container (90
  degrees, 270 for the other hand). Every frame is turned upright the way FFmpeg's own `ffmpeg` does
  (fftools' autorotate: the quarter turns and the mirror flips of the matrix), so a portrait video comes out
  portrait; `rotation_deg` is the matrix's clockwise turn as FFmpeg reads it (a mirror reads as 180 with a
  flip; `mirrored` says whether it flips). A matrix that is not a quarter turn is warned and left.
- Variable frame rate: each frame's `timestamp` is its presentation timestamp, PTS x time_base in seconds
  from the stream's start, exact (a rational, rounded once), never index / fps.
- A codec the build cannot decode is refused at open with its name and what to do (README: which codecs
  work).

PyAV rather than OpenCV's FFmpeg backend (tests/benchmarks/README.md, "Video decode"): both decode the same
codecs to the same pixels and time frames alike, but PyAV decodes a 10-minute 1080p video with 3-17 % less
CPU at the same memory, names the codec of a file it cannot decode, keeps the display matrix's flips, and
lists the presentation timestamps without decoding (`timestamps()`, for time-based selection).
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from fractions import Fraction
from pathlib import Path

import numpy as np

from ghost_pipe.datasets.frame import DatasetError, Frame, FrameSource, require_readable

REENCODE = "re-encode it to H.264, e.g. `ffmpeg -i {name} -c:v libx264 -crf 18 {stem}-h264.mp4`, and use that"


class VideoFile(FrameSource):
    """Every `stride`-th decoded frame (or those whose source index is in `only`), at most `max_frames` of them,
    upright, with presentation timestamps.

    `len()` relies on the container's frame count, which some containers (Matroska, WebM) only estimate from
    the duration; iteration yields what actually decodes. `width` and `height` are the upright frame's.
    """

    def __init__(self, path: str | Path, *, stride: int = 1, max_frames: int | None = None,
                 only: Collection[int] | None = None) -> None:
        self.path = Path(path)
        if stride < 1:
            raise ValueError(f"stride must be at least 1, got {stride}")
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        self.name = self.path.stem
        self.stride = stride
        self.max_frames = max_frames
        self.only = None if only is None else frozenset(only)
        self.warnings: list[str] = []
        self._timestamps: list[float | None] | None = None
        container = self._open()
        try:
            stream = container.streams.video[0]
            self.codec = stream.codec_context.name
            rate = stream.guessed_rate or stream.average_rate
            self.fps = float(rate) if rate else None
            self.container_frame_count = int(stream.frames or 0) or self._estimated_count(container, stream)
            first = next(self._frames(container, stream), None)
            if first is None:
                raise DatasetError(self.path, f"no frame could be decoded (codec {self.codec})")
            turn = orientation(first)
            self.rotation_deg = turn[0] if turn else 0
            # A flip in the matrix (determinant < 0): a known camera cannot be turned by rotation_deg alone.
            self.mirrored = bool(turn) and int(turn[1][0]) * int(turn[1][4]) - int(turn[1][1]) * int(turn[1][3]) < 0
            if turn and turn[0] not in (0, 90, 180, 270):
                self.warnings.append(f"{self.path}: its display matrix turns the picture by {turn[0]} degrees, "
                                     "not a quarter turn; the frames are used as stored, unrotated")
            rgb = upright(first)
            self.height, self.width = int(rgb.shape[0]), int(rgb.shape[1])
        finally:
            container.close()

    def _open(self):
        import av
        require_readable(self.path, "video file")
        try:
            container = av.open(str(self.path))
        except av.error.FFmpegError as exc:
            raise DatasetError(self.path, f"cannot open video (not a video file, or corrupt: {exc.strerror})") from None
        if not container.streams.video:
            container.close()
            raise DatasetError(self.path, "cannot open video: the file has no video stream (audio only?)")
        stream = container.streams.video[0]
        if stream.codec_context is None:
            container.close()
            raise DatasetError(self.path, f"cannot decode its video codec ({_codec_description(self.path)}): this "
                                          f"FFmpeg build (PyAV {av.__version__}) has no decoder for it; "
                                          + REENCODE.format(name=self.path.name, stem=self.path.stem))
        stream.thread_type = "AUTO"           # frame and slice threads: as fast as OpenCV's backend, or faster
        return container

    @staticmethod
    def _estimated_count(container, stream) -> int:
        """Frames from the duration and the frame rate, for containers that do not store a count."""
        rate = stream.guessed_rate or stream.average_rate
        if stream.duration is not None and stream.time_base:
            seconds = stream.duration * stream.time_base
        elif container.duration is not None:
            seconds = Fraction(container.duration, 1_000_000)
        else:
            return 0
        return int(round(seconds * rate)) if rate else 0

    def _frames(self, container, stream) -> Iterator:
        """Decoded frames in presentation order. A packet the decoder rejects is skipped, as FFmpeg and OpenCV
        do (a damaged stretch of a long recording); the end of a truncated file ends the video."""
        import av
        try:
            for packet in container.demux(stream):
                try:
                    frames = packet.decode()
                except av.error.FFmpegError:  # InvalidDataError mostly: a packet that does not decode
                    continue
                yield from frames
        except av.error.FFmpegError as exc:   # an unreadable stretch the demuxer cannot pass: the end
            self.warnings.append(f"{self.path}: reading stopped early ({exc.strerror})")

    def __len__(self) -> int:
        count = -(-self.container_frame_count // self.stride)
        return count if self.max_frames is None else min(count, self.max_frames)

    def __iter__(self) -> Iterator[Frame]:
        container = self._open()
        try:
            stream = container.streams.video[0]
            origin, time_base = stream.start_time or 0, stream.time_base
            index = 0
            last = max(self.only, default=-1) if self.only is not None else None
            for source_index, av_frame in enumerate(self._frames(container, stream)):
                if self.max_frames is not None and index >= self.max_frames:
                    break
                if last is not None and source_index > last:
                    break
                if source_index % self.stride or (self.only is not None and source_index not in self.only):
                    continue                  # decoded (inter-coded video must be), never converted to RGB
                yield Frame(index=index, source_index=source_index,
                            timestamp=_seconds(av_frame, origin, time_base), rgb=upright(av_frame), path=self.path)
                index += 1
            if index == 0:
                raise DatasetError(self.path, "no frame could be decoded")
        finally:
            container.close()

    def timestamps(self) -> list[float | None]:
        """Every frame's presentation timestamp (seconds, as `Frame.timestamp`) in presentation order, read
        from the container's packets without decoding them: what time-based selection needs up front."""
        if self._timestamps is None:
            self._timestamps = self._scan_timestamps()
        return self._timestamps

    def _scan_timestamps(self) -> list[float | None]:
        import av
        container = self._open()
        try:
            stream = container.streams.video[0]
            origin, time_base = stream.start_time or 0, stream.time_base
            stamps = []
            try:
                for packet in container.demux(stream):
                    if packet.size and not packet.is_discard and not packet.is_corrupt:
                        stamps.append(packet.pts)
            except av.error.FFmpegError:          # a truncated file: its readable packets, as decoding stops
                pass
        finally:
            container.close()
        if any(pts is None for pts in stamps):       # a raw stream: no container times
            return [None] * len(stamps)
        return [float((pts - origin) * time_base) for pts in sorted(stamps)]


def _seconds(av_frame, origin: int, time_base: Fraction) -> float | None:
    pts = av_frame.pts if av_frame.pts is not None else av_frame.best_effort_timestamp
    return None if pts is None or time_base is None else float((pts - origin) * time_base)


def orientation(av_frame) -> tuple[int, np.ndarray] | None:
    """(clockwise degrees, the 3x3 display matrix as stored) of a decoded frame, or None without a matrix."""
    from av.sidedata.sidedata import Type       # imported once, then a dictionary look-up per frame
    side = av_frame.side_data
    if Type.DISPLAYMATRIX not in side:
        return None
    matrix = np.frombuffer(bytes(side[Type.DISPLAYMATRIX]), dtype=np.int32)      # native order, as FFmpeg
    theta = -round(av_frame.rotation)             # av_display_rotation_get is counter-clockwise
    return int(theta % 360), matrix


def upright(av_frame) -> np.ndarray:
    """The decoded frame as RGB uint8 H x W x 3, turned as its display matrix says, exactly as fftools does
    (ffmpeg_filter.c, insert of transpose / hflip / vflip): m[3] and m[0], m[4] pick the flipped variants."""
    rgb = av_frame.to_ndarray(format="rgb24")
    turn = orientation(av_frame)
    if turn is None:
        return rgb
    theta, m = turn
    if theta == 90:
        rgb = rgb.transpose(1, 0, 2) if m[3] > 0 else np.rot90(rgb, -1)        # transpose cclock_flip / clock
    elif theta == 180:
        if m[0] < 0:
            rgb = rgb[:, ::-1]                                                  # hflip
        if m[4] < 0:
            rgb = rgb[::-1]                                                     # vflip
    elif theta == 270:
        rgb = np.rot90(rgb, -1)[::-1] if m[3] < 0 else np.rot90(rgb, 1)        # transpose clock_flip / cclock
    elif theta == 0 and m[4] < 0:
        rgb = rgb[::-1]                                                         # vflip
    return np.ascontiguousarray(rgb)


def _codec_description(path: Path) -> str:
    """FFmpeg's own words for a stream it has no decoder for ('Video: none (QZXV / 0x56585A51)'): PyAV does
    not expose the codec tag of such a stream, the probe's log line names it. Only on this error path."""
    import re

    import av
    import av.logging
    previous, repeats = av.logging.get_level(), av.logging.get_skip_repeated()
    av.logging.set_level(av.logging.WARNING)
    av.logging.set_skip_repeated(False)         # the same file asked about twice: the line both times
    try:
        with av.logging.Capture() as logs:
            try:
                av.open(str(path)).close()
            except av.error.FFmpegError:
                pass
    finally:
        av.logging.set_level(previous)
        av.logging.set_skip_repeated(repeats)
    for _, _, message in logs:
        found = re.search(r"\(Video: ([^)]*\))", message)
        if found:
            return found.group(1).strip()
    return "unknown to FFmpeg"
