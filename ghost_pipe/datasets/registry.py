"""Opening a sequence by dataset kind, as the CLI and the bench matrix name them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ghost_pipe.datasets.bonn import BonnSequence, bonn_sequences
from ghost_pipe.datasets.frame import FrameSource
from ghost_pipe.datasets.image_folder import ImageFolder
from ghost_pipe.datasets.long3d import Long3DScene, long3d_scenes
from ghost_pipe.datasets.nrgbd import NrgbdScene, nrgbd_scenes
from ghost_pipe.datasets.seven_scenes import SevenScenesSequence, seven_scenes_test_sequences
from ghost_pipe.datasets.video import VideoFile

# kind -> (reader of one sequence, lister of a benchmark root's evaluated sequences)
_READERS: dict[str, tuple[type[FrameSource], Any]] = {
    "7scenes": (SevenScenesSequence, seven_scenes_test_sequences),
    "nrgbd": (NrgbdScene, nrgbd_scenes),
    "bonn": (BonnSequence, bonn_sequences),
    "long3d": (Long3DScene, long3d_scenes),
    "images": (ImageFolder, None),
    "video": (VideoFile, None),
}
DATASET_KINDS = tuple(_READERS)


def open_sequence(kind: str, path: str | Path, **options: Any) -> FrameSource:
    """The reader for one sequence folder (or video file) of `kind`; options go to the reader
    (e.g. max_frames, sampling, depth_file)."""
    return _reader(kind)[0](path, **options)


def list_sequences(kind: str, root: str | Path) -> list[Path]:
    """The sequences a benchmark evaluates under its ROOT (EVALUATION.md section 4, "Sequences")."""
    lister = _reader(kind)[1]
    if lister is None:
        raise ValueError(f"dataset kind {kind!r} has no benchmark root; open the folder or file directly")
    return lister(root)


def _reader(kind: str) -> tuple[type[FrameSource], Any]:
    try:
        return _READERS[kind]
    except KeyError:
        raise ValueError(f"unknown dataset kind {kind!r}; known: {', '.join(DATASET_KINDS)}") from None
