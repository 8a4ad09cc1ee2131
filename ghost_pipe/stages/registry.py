"""The stage registry: one record per stage, the only list of stages and of job-file parameter sections.

The runner (order, versions, outputs, skip-if-done), the executor backends (how to run a stage, what it
asks of a node), the job spec (sections and their parameter classes, validation) and the report read it;
adding a stage is adding a record here.

    decode   -> frames/                 (input, decode)
    stream   -> stream/, snapshots/     (model, stream)    reads decode; holds the model: the GPU stage
    track    -> track/                  (track)            reads stream; cameras from the model's depth
    refine   -> refine/                 (refine)           reads track; loop closure (the predictor on windows)
    fuse     -> fused.ply               (fuse)             reads refine (the point maps and refined cameras)
    mesh     -> mesh.ply                (mesh)             reads refine (TSDF) or fuse (Poisson)
    evaluate -> metrics.json            (evaluate)         reads refine

The stages form a graph, not a line: a stage's key hashes the keys of the stages it reads, so changing
[fuse] re-runs fuse (and a Poisson mesh) and leaves a TSDF mesh and the metrics as they are.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ghost_pipe.datasets.calibration import KnownIntrinsics, PerFrameIntrinsics
from ghost_pipe.io.run_folder import (FRAMES_DIR, FUSED_PLY, MESH_PLY, METRICS_JSON, REFINE_DIR, SNAPSHOT_DIR,
                                      STREAM_DIR, TRACK_DIR)
from ghost_pipe.stages.context import StageContext
from ghost_pipe.stages.inputs import DecodeParams
from ghost_pipe.stages.evaluate import EvaluateParams
from ghost_pipe.stages.fuse import FuseParams
from ghost_pipe.stages.mesh import MeshParams
from ghost_pipe.stages.oracle import OracleParams
from ghost_pipe.stages.refine import RefineParams
from ghost_pipe.stages.predictor import ModelParams
from ghost_pipe.stages.stream import StreamParams
from ghost_pipe.stages.track import TrackParams

# Job-file sections with a parameter class (its defaults are the spec's defaults, its validate() the checks).
# [oracle] belongs to no stage of its own: the oracle predictor's drift, part of the stream's identity.
SECTIONS: dict[str, type] = {"decode": DecodeParams, "model": ModelParams, "oracle": OracleParams,
                             "stream": StreamParams, "track": TrackParams, "refine": RefineParams, "fuse": FuseParams,
                             "mesh": MeshParams, "evaluate": EvaluateParams}


@dataclass(frozen=True)
class StageJob:
    """What a stage's run function is given: the job's name and input, every section's parameters, the
    stage's key, the SHA-256 of the weights the stream stage loads (None: none) and the input's known camera
    ([input] intrinsics or intrinsics_file, read by the job spec; None: none)."""

    name: str
    input_path: Path
    input_kind: str
    params: Mapping[str, Any]
    key: str
    checkpoint_sha256: str | None = None
    known_intrinsics: KnownIntrinsics | PerFrameIntrinsics | None = None


@dataclass(frozen=True)
class Stage:
    name: str
    version: int                          # bump when the outputs change for the same parameters
    sections: tuple[str, ...]             # the job-file sections that are this stage's parameters
    outputs: tuple[str, ...]              # run-folder paths it writes, removed before it re-runs
    run: Callable[[StageContext, StageJob], dict]
    checked: tuple[str, ...] = ()         # outputs that must be there with their recorded sizes for "done" (all)
    uses_gpu: bool = False                # holds the model (a cluster backend gives it a GPU)
    doc: str = field(default="", compare=False)
    # The stages whose outputs this one reads directly (what they read comes with them: their keys hold it).
    # Its key hashes theirs, so it re-runs when one of them does and not when a stage it never reads does.
    # A function of the job's data where that depends on a parameter (mesh: TSDF reads the point maps,
    # Poisson the fused cloud).
    reads: tuple[str, ...] | Callable[[Mapping[str, Any]], tuple[str, ...]] = ()
    # What identifies its inputs beyond its parameters and the stages it reads, hashed into its key under
    # this name and recorded in its manifest: "input" (the input file or folder, its fingerprint, the known
    # camera) or "model" (the predictor: preset, weights by SHA-256, device). The runner computes both.
    # Sections other than the last are covered by it ([input], [model]); the last is the stage's parameters.
    identity: str = ""
    resumes: bool = False                 # re-run without --force, it continues from its own outputs
    # Checks before it runs (the runner's): "disk", its predicted outputs against the free space; "memory",
    # the full cache against the memory it will live in.
    preflight: tuple[str, ...] = ()
    # Wall-clock limit of its process when the job's [limits] minutes does not set one; 0: none (the stages
    # whose time grows with the video: the stall limit catches a hang there).
    default_minutes: float = 0.0

    @property
    def checked_outputs(self) -> tuple[str, ...]:
        return self.checked or self.outputs

    @property
    def key_section(self) -> str:
        """The section whose values enter its key as parameters (the others: its identity)."""
        return self.sections[-1]

    def reads_for(self, data: Mapping[str, Any]) -> tuple[str, ...]:
        """The stages this one reads for a job's data (the spec's sections)."""
        return self.reads(data) if callable(self.reads) else self.reads


def _decode(ctx: StageContext, job: StageJob) -> dict:
    from ghost_pipe.stages.decode import run_decode
    return run_decode(ctx, job.input_path, job.input_kind, job.params["decode"], job.known_intrinsics)


def _stream(ctx: StageContext, job: StageJob) -> dict:
    from ghost_pipe.stages.stream import run_stream
    model = job.params["model"]
    meta = {"job": job.name, "checkpoint_sha256": (
        "none (oracle: ground truth)" if model.predictor == "oracle"
        else job.checkpoint_sha256 or "none (fixed random weights)")}
    return run_stream(ctx, model, job.params["stream"], job.key, table_meta=meta, oracle_input=_oracle_input(job))


def _oracle_input(job: StageJob) -> tuple:
    """What the oracle predictor reads: the input, its kind, the decode parameters, the [oracle] drift."""
    return job.input_path, job.input_kind, job.params["decode"], job.params["oracle"]


def _track(ctx: StageContext, job: StageJob) -> dict:
    from ghost_pipe.stages.track import run_track
    return run_track(ctx, job.params["track"])


def _refine(ctx: StageContext, job: StageJob) -> dict:
    from ghost_pipe.stages.refine import run_refine
    return run_refine(ctx, job.params["refine"], job.params["model"], _oracle_input(job))


def _fuse(ctx: StageContext, job: StageJob) -> dict:
    from ghost_pipe.stages.fuse import run_fuse
    return run_fuse(ctx, job.params["fuse"])


def _mesh(ctx: StageContext, job: StageJob) -> dict:
    from ghost_pipe.stages.mesh import run_mesh
    return run_mesh(ctx, job.params["mesh"])


def _evaluate(ctx: StageContext, job: StageJob) -> dict:
    from ghost_pipe.stages.evaluate import job_fields, run_evaluate
    return run_evaluate(ctx, job.input_path, job.input_kind, job.params["decode"], job.params["evaluate"],
                        job_fields(job.params["model"], job.params["stream"]))


# Bumped versions so far: decode 2 / stream 2 (source-resolution intrinsics), stream 3 (kv_alloc_bytes),
# fuse 2 (max_points), evaluate 2 (rotation error), stream 4 (retrieval descriptors), evaluate 3 (ATE, RPE),
# refine 2 (on the tracked cameras).
def _mesh_reads(data: Mapping[str, Any]) -> tuple[str, ...]:
    # TSDF integrates the (refined) depth maps; Poisson meshes fused.ply.
    return ("fuse",) if data["mesh"]["method"] == "poisson" else ("refine",)


# The registry's order is the run order, and every stage comes after the stages it reads. Refine reads the
# stream (whose key holds decode's): with refine off it writes nothing and what reads it reads the stream.
# Track reads the stream and refine reads track: refine_outputs.py is the one reader of what both wrote.
REGISTRY: tuple[Stage, ...] = (
    Stage("decode", 2, ("input", "decode"), (FRAMES_DIR,), _decode, identity="input", preflight=("disk",),
          doc="video, image folder or benchmark sequence -> frames at model resolution (PNG + Parquet)"),
    Stage("stream", 4, ("model", "stream"), (STREAM_DIR, SNAPSHOT_DIR), _stream, checked=(STREAM_DIR,),
          uses_gpu=True, reads=("decode",), identity="model", resumes=True, preflight=("memory", "disk"),
          doc="frames through StreamVGGT with the eviction policy, in chunks with snapshots"),
    # uses_gpu: its loop edges are fresh runs of the model (a few steps per loop).
    Stage("track", 1, ("track",), (TRACK_DIR,), _track, reads=("stream",), default_minutes=120.0,
          doc="cameras from the model's depth: self-calibrated intrinsics, checked Sim(3) edges frame to keyframe"),
    Stage("refine", 2, ("refine",), (REFINE_DIR,), _refine, uses_gpu=True, reads=("track",),
          doc="loop closure: retrieval, fresh window runs, verified Sim(3) loops, pose graph, per-frame corrections"),
    Stage("fuse", 2, ("fuse",), (FUSED_PLY,), _fuse, reads=("refine",), default_minutes=240.0,
          doc="confidence-filtered point maps -> one voxel cloud"),
    Stage("mesh", 1, ("mesh",), (MESH_PLY,), _mesh, reads=_mesh_reads, default_minutes=240.0,
          doc="TSDF (or Poisson) mesh"),
    # Evaluate reads the point maps and cameras (refine's reader), never fused.ply or mesh.ply.
    Stage("evaluate", 3, ("evaluate",), (METRICS_JSON,), _evaluate, reads=("refine",), default_minutes=120.0,
          doc="metrics against the input's ground truth (EVALUATION.md)"),
)
STAGES: dict[str, Stage] = {stage.name: stage for stage in REGISTRY}
STAGE_NAMES: tuple[str, ...] = tuple(STAGES)


def dependents(data: Mapping[str, Any], stage: str) -> tuple[str, ...]:
    """`stage` and every stage that reads its outputs, directly or through others, in run order: what
    re-runs when it does."""
    out = [stage]
    for later in STAGE_NAMES[STAGE_NAMES.index(stage) + 1:]:
        if any(name in out for name in STAGES[later].reads_for(data)):
            out.append(later)
    return tuple(out)


def get_stage(name: str) -> Stage:
    try:
        return STAGES[name]
    except KeyError:
        raise ValueError(f"unknown stage {name!r}; stages: {', '.join(STAGE_NAMES)}") from None
