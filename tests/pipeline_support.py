"""Shared helpers of the pipeline and jobs tests: job files, in-process CLI calls, run-folder comparison."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from click.testing import CliRunner

from ghost_pipe.io.toml_writer import dumps

DATA = Path(__file__).parent / "data"
BUILDING = DATA / "example_building"
# Only columns that are wall-clock measurements may differ between two runs of the same job.
TIMING_COLUMNS = ("step_ms",)


def job_dict(name: str, input_path: Path, kind: str = "images", **sections: dict) -> dict:
    data = {
        "job": {"name": name},
        "input": {"path": str(input_path), "kind": kind},
        "decode": {"width": 126},
        # One torch thread: bit-identical across processes, and fast on a shared 2-core machine.
        "model": {"preset": "tiny", "device": "cpu", "seed": 1, "threads": 1},
        "stream": {"chunk_size": 2},
        "mesh": {"weight_threshold": 1.0},
    }
    for section, values in sections.items():
        data.setdefault(section, {}).update(values)
    return data


def write_job(path: Path, data: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(data))
    return path


def cli(*args: str):
    """Run the CLI in-process; returns click's Result."""
    from ghost_pipe.cli import main
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def cli_subprocess(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    import os
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run([sys.executable, "-c", "from ghost_pipe.cli import main; main()", *args],
                          capture_output=True, text=True, env=full_env, timeout=timeout)


def uninterrupted_run(root: Path, data: dict, timeout: float = 120) -> Path:
    """The reference a fault test compares against: `data` run once, start to end, in its own process."""
    name = data["job"]["name"]
    job = write_job(root / f"{name}.toml", data)
    done = cli_subprocess("run", str(job), "--root", str(root / "out"), timeout=timeout)
    assert done.returncode == 0, done.stderr
    return root / "out" / name


def oracle_scene_job(name: str, scene: Path, width: int, chunk_size: int, **sections: dict) -> dict:
    """The oracle's job on a synthetic scene (refine's and track's tests): `sections` merged over its defaults."""
    base = dict(decode={"width": width}, model={"predictor": "oracle"}, stream={"chunk_size": chunk_size},
                fuse={"voxel_size": 0.03, "conf_percentile": 0.0}, mesh={"method": "none"},
                evaluate={"max_frames": 8})
    for section, values in sections.items():
        base.setdefault(section, {}).update(values)
    return job_dict(name, scene / "seq-01", kind="7scenes", **base)


def run_job_data(tmp: Path, data: dict) -> Path:
    """`ghost-pipe run` of a job dict written under `tmp`; its run folder under tmp/out, after checking it ran."""
    job = write_job(tmp / f"{data['job']['name']}.toml", data)
    result = cli("run", str(job), "--root", str(tmp / "out"))
    assert result.exit_code == 0, result.output
    return tmp / "out" / data["job"]["name"]


def record_as_written(run_dir: Path, stage: str, *paths: Path) -> None:
    """Re-record rewritten outputs in the stage's manifest, as if the stage itself had written them (a test that
    poisons an output to stand for a bad model's; the runner and export otherwise refuse the changed file)."""
    from ghost_pipe.io.atomic import sha256_file
    manifest_path = run_dir / "manifests" / f"{stage}.json"
    manifest = json.loads(manifest_path.read_text())
    for path in paths:
        rel = path.relative_to(run_dir).as_posix()
        assert rel in manifest["outputs"], f"{rel} is not an output of {stage}"
        manifest["outputs"][rel] = {"size": path.stat().st_size, "sha256": sha256_file(path)}
    manifest_path.write_text(json.dumps(manifest))


def output_files(run_dir: Path) -> list[str]:
    """Every product of a run (not its bookkeeping: events, state, lock, manifests, job.toml)."""
    names = []
    for sub in ("frames", "stream", "track", "refine"):
        names += [str(p.relative_to(run_dir)) for p in sorted((run_dir / sub).rglob("*")) if p.is_file()]
    names += [n for n in ("fused.ply", "mesh.ply", "metrics.json") if (run_dir / n).is_file()]
    return names


def assert_same_outputs(a: Path, b: Path) -> None:
    """Arrays exactly equal, Parquet tables equal (timing columns aside), PLY and PNG files byte-equal."""
    files = output_files(a)
    assert files == output_files(b)
    assert any(f.endswith(".npy") for f in files) and "fused.ply" in files
    for rel in files:
        fa, fb = a / rel, b / rel
        if rel.endswith(".npy"):
            x, y = np.load(fa), np.load(fb)
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), rel
            assert fa.read_bytes() == fb.read_bytes(), rel
        elif rel.endswith(".parquet"):
            ta, tb = pq.read_table(fa), pq.read_table(fb)
            keep = [c for c in ta.column_names if c not in TIMING_COLUMNS]
            assert ta.select(keep).equals(tb.select(keep), check_metadata=True), rel
        elif rel.endswith(".json"):
            assert json.loads(fa.read_text()) == json.loads(fb.read_text()), rel
        else:
            assert fa.read_bytes() == fb.read_bytes(), rel


def oracle_run(root: Path, frames: int = 24, voxel: float = 0.03, seed: int = 3,
               scene_size: tuple[int, int] = (126, 98), decode: dict | None = None,
               until: str | None = None) -> tuple[Path, Path]:
    """A synthetic room streamed by the oracle predictor (ground truth), fused, meshed and evaluated (or up to
    stage `until`): (run folder, scene folder). Exact geometry for the stages after the model and for the
    exports. `decode`: [decode] values over the defaults (width 126, mode crop)."""
    from ghost_pipe.datasets.synthetic import write_scene
    write_scene(root / "scene", frames, seed=seed, width=scene_size[0], height=scene_size[1], gt_stride=2)
    job = write_job(root / "oracle.toml", job_dict(
        "oracle", root / "scene" / "seq-01", kind="7scenes",
        model={"predictor": "oracle"}, stream={"chunk_size": 8}, decode=decode or {},
        fuse={"voxel_size": voxel, "conf_percentile": 0.0},
        mesh={"method": "tsdf", "voxel_size": voxel / 2, "weight_threshold": 1.0},
        evaluate={"max_frames": 6}))
    result = cli("run", str(job), "--root", str(root / "out"), *(("--until", until) if until else ()))
    assert result.exit_code == 0, result.output
    return root / "out" / "oracle", root / "scene"
