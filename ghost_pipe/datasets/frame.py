"""The unit every reader yields (`Frame`), the reader interfaces, and the error readers raise."""

from __future__ import annotations

import abc
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class DatasetError(ValueError):
    """Missing or corrupt input: the message names the file and what is wrong with it."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


def require_readable(path: str | Path, what: str) -> None:
    """DatasetError with the real reason when `path` cannot be opened for reading: missing, a folder, or the
    operating system's refusal (EACCES: permission denied, EIO, ...) named as such, so that an unreadable
    file is never reported as a corrupt one."""
    import errno
    try:
        with open(path, "rb"):
            pass
    except FileNotFoundError:
        raise DatasetError(path, f"{what} is missing") from None
    except IsADirectoryError:
        raise DatasetError(path, f"{what} is a folder, not a file") from None
    except PermissionError:
        raise DatasetError(path, f"{what} cannot be read: permission denied (EACCES); the file exists, so "
                                 "give this user read access (chmod / chown) or run as one that has it") from None
    except OSError as exc:
        code = errno.errorcode.get(exc.errno or 0, "?")
        raise DatasetError(path, f"{what} cannot be read: {exc.strerror} ({code})") from None


@dataclass
class Frame:
    """One frame of a sequence, with whatever ground truth the dataset has.

    `index` counts the frames a reader yields (0, 1, 2, ...); `source_index` is the frame's position in
    the original sequence or video before sampling. Poses are camera-from-world, OpenCV axes
    (x right, y down, z forward); depth is z in metres with 0 where it is invalid.
    """

    index: int
    source_index: int
    timestamp: float | None  # seconds, from the container or the file name; None where the set has none
    rgb: np.ndarray  # uint8 H x W x 3, RGB order
    depth: np.ndarray | None = None  # float32 H x W, metres, 0 = invalid
    cam_from_world: np.ndarray | None = None  # float64 4 x 4
    intrinsic: np.ndarray | None = None  # float64 3 x 3, pixel centres at integer coordinates
    path: Path | None = None  # the colour file the frame came from, for messages

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


class FrameSource(abc.ABC):
    """A sequence of frames in temporal order, decoded lazily: only the frame being read is in memory."""

    name: str = ""

    @abc.abstractmethod
    def __iter__(self) -> Iterator[Frame]: ...

    @abc.abstractmethod
    def __len__(self) -> int: ...

    def gt_points(self) -> np.ndarray | None:
        """The dataset's global ground-truth cloud (N x 3, metres, world frame), where it has one."""
        return None


class IndexedFrameSource(FrameSource):
    """A frame source whose frames are files that can be read in any order.

    Subclasses set `source_indices` (the sampled frames, in order) and implement `_load`.
    """

    source_indices: list[int]

    @abc.abstractmethod
    def _load(self, index: int, source_index: int) -> Frame: ...

    def __len__(self) -> int:
        return len(self.source_indices)

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        index %= len(self)
        return self._load(index, self.source_indices[index])

    def __iter__(self) -> Iterator[Frame]:
        for index, source_index in enumerate(self.source_indices):
            yield self._load(index, source_index)
