"""Memory-safe meshing (issue 20): the TSDF grid's size is counted before integrating and bounded by
`[mesh] max_memory_gb`. The case that crashed Open3D: 300 small frames of an untrained model, default mesh
settings, run as a user runs it (a separate process, its peak RSS read from the kernel)."""

from __future__ import annotations

import json
import resource
import subprocess
import sys

import pytest

from ghost_pipe.datasets.synthetic import write_scene
from ghost_pipe.stages.mesh import grid_bytes
from tests.pipeline_support import job_dict, write_job


@pytest.mark.slow
def test_300_tiny_frames_mesh_with_default_settings_in_bounded_memory(tmp_path):
    write_scene(tmp_path / "scene", 300, seed=2, width=126, height=98)
    job = write_job(tmp_path / "long.toml", job_dict("long", tmp_path / "scene" / "seq-01", kind="7scenes",
                                                     stream={"chunk_size": 100}, mesh={},
                                                     evaluate={"run": "off"}))
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    done = subprocess.run([sys.executable, "-c", "from ghost_pipe.cli import main; main()", "run", str(job),
                           "--root", str(tmp_path / "out"), "--no-progress"], capture_output=True, text=True,
                          timeout=900, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    peak_gib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
    assert peak_gib < 2.0 or peak_gib <= before / 2**20, f"peak RSS {peak_gib:.2f} GiB"
    # Said, not silent: warned, and recorded as a substitution in the stage's summary.
    assert "mesh.voxel_size" in done.stderr and "would need more than max_memory_gb = 2.0 GB" in done.stderr
    events = [json.loads(line) for line in (tmp_path / "out" / "long" / "events.jsonl").read_text().splitlines()]
    mesh = next(e for e in events if e["event"] == "stage_done" and e["stage"] == "mesh")["summary"]
    assert mesh["method"] == "tsdf" and mesh["faces"] > 0 and mesh["frames_integrated"] == 300
    assert mesh["grid_bytes"] == grid_bytes(mesh["blocks"], 8) <= 2 * 2**30
    (sub,) = mesh["substitutions"]
    assert sub["parameter"] == "mesh.voxel_size" and sub["used"] == mesh["voxel_size"] > sub["requested"]
