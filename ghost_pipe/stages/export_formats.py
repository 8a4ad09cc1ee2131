"""The export-format registry: format name -> its writer, the run-folder inputs it needs, the cameras its
files carry and one line for the CLI's help. The only list of formats: `run_export` (stages/export.py) and
the `export` command's `--format` choices and help read it, so adding a format is one record here and its
writer in stages/export_writers.py.

Importing it imports no writer: the CLI reads the records when it starts, and the writers import numpy,
Open3D and torch, so each record's writer imports them when it is first called.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from ghost_pipe.io.run_folder import FUSED_PLY, MESH_PLY

if TYPE_CHECKING:
    from ghost_pipe.stages.export_writers import ExportSource

MAX_POINTS = 200_000      # COLMAP points3D: a cloud size that COLMAP's GUI and text readers handle quickly
MAX_FACES = 300_000       # GLB: a mesh a browser viewer opens in a second or two


@dataclass(frozen=True)
class RunInput:
    """A stage's output that a format cannot be written without; a run lacking it is refused, naming the
    stage to run."""

    path: str          # in the run folder
    stage: str         # the stage that writes it


FUSED_CLOUD = RunInput(FUSED_PLY, "fuse")
MESH = RunInput(MESH_PLY, "mesh")


@dataclass(frozen=True)
class ExportFormat:
    name: str
    write: Callable[[ExportSource, Path], None]   # (the run's usable frames, the output folder)
    description: str                              # the CLI's help: what the folder holds
    needs: tuple[RunInput, ...] = ()
    # The cameras its files carry, which decides the frames left out as unusable (stages/export.py):
    # "poses" checks the poses, "intrinsics" the focal lengths and principal points too, "none" nothing.
    cameras: Literal["none", "poses", "intrinsics"] = "poses"
    # The resolutions its images and cameras can be written at (`--resolution`), the default first: "source"
    # the input's own frames, "model" the decoded frames the model saw; () for a format without images.
    resolutions: tuple[str, ...] = ()


def _writers():
    """The writers' module, imported when a writer is first called (see the module's docstring)."""
    from ghost_pipe.stages import export_writers
    return export_writers


REGISTRY: tuple[ExportFormat, ...] = (
    ExportFormat("ply", lambda source, out: _writers().export_ply(source, out),
                 "cloud, mesh and camera centres", needs=(FUSED_CLOUD,)),
    ExportFormat("colmap", lambda source, out: _writers().export_colmap(source, out),
                 "binary + text sparse model + images, at the source resolution (or --resolution model)",
                 cameras="intrinsics", resolutions=("source", "model")),
    ExportFormat("nerfstudio", lambda source, out: _writers().export_nerfstudio(source, out),
                 "transforms.json + images + sparse_pc.ply, at the source resolution (or --resolution model)",
                 cameras="intrinsics", resolutions=("source", "model")),
    ExportFormat("tum", lambda source, out: _writers().export_tum(source, out), "trajectory.txt"),
    ExportFormat("glb", lambda source, out: _writers().export_glb(source, out), "decimated mesh",
                 needs=(MESH,), cameras="none"),
)
EXPORT_FORMATS: dict[str, ExportFormat] = {fmt.name: fmt for fmt in REGISTRY}
FORMAT_NAMES: tuple[str, ...] = tuple(EXPORT_FORMATS)
RESOLUTIONS: tuple[str, ...] = tuple(dict.fromkeys(r for fmt in REGISTRY for r in fmt.resolutions))


def formats_help() -> str:
    """`--format`'s help: one clause per format, in the registry's order."""
    return "; ".join(f"{fmt.name}: {fmt.description}" for fmt in REGISTRY) + "."


__all__ = ["EXPORT_FORMATS", "ExportFormat", "FORMAT_NAMES", "FUSED_CLOUD", "MAX_FACES", "MAX_POINTS", "MESH",
           "REGISTRY", "RESOLUTIONS", "RunInput", "formats_help"]
