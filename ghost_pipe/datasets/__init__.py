"""Benchmark readers (7-Scenes, NRGBD, Bonn, Long3D), image folders, videos and synthetic scenes.

Every reader yields `Frame`s lazily with whatever ground truth its dataset has. The synthetic scene
generator (`ghost_pipe.datasets.synthetic`) imports torch and is not imported here.
"""

from ghost_pipe.datasets.bonn import BonnSequence
from ghost_pipe.datasets.frame import DatasetError, Frame, FrameSource, IndexedFrameSource
from ghost_pipe.datasets.image_folder import ImageFolder
from ghost_pipe.datasets.long3d import Long3DScene
from ghost_pipe.datasets.nrgbd import NrgbdScene
from ghost_pipe.datasets.registry import DATASET_KINDS, list_sequences, open_sequence
from ghost_pipe.datasets.sampling import SAMPLING_PROTOCOLS, select_frames
from ghost_pipe.datasets.seven_scenes import SevenScenesSequence
from ghost_pipe.datasets.video import VideoFile

__all__ = [
    "DATASET_KINDS", "SAMPLING_PROTOCOLS", "BonnSequence", "DatasetError", "Frame", "FrameSource",
    "ImageFolder", "IndexedFrameSource", "Long3DScene", "NrgbdScene", "SevenScenesSequence", "VideoFile",
    "list_sequences", "open_sequence", "select_frames",
]
