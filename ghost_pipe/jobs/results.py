"""`ghost-pipe results`: one row per job across a run root (frames, time, KV peak, metrics, output paths), as
a text table, CSV or Parquet, read from what the runs wrote (manifests, the stream table, metrics.json).

A job that has not got as far as a column leaves it empty (None in Parquet, "" in CSV, "-" in text).
"""

from __future__ import annotations

import csv
import io
import json
import tomllib
from pathlib import Path
from typing import Any

from ghost_pipe.io.parquet_schemas import RESULTS_SCHEMA
from ghost_pipe.io.run_folder import FUSED_PLY, JOB_FILE, MANIFEST_DIR, MESH_PLY, METRICS_JSON, manifest_file
from ghost_pipe.jobs.queue import job_status, list_jobs, run_dir_of
from ghost_pipe.stages.registry import STAGE_NAMES
from ghost_pipe.stages.substitution import Substitution, run_substitutions

MIB = 1 << 20

# The columns, in order (their types and meanings: io/parquet_schemas.py RESULTS_SCHEMA): the CSV header too.
NAMES: tuple[str, ...] = tuple(RESULTS_SCHEMA.names)


def hms(seconds: float | None) -> str:
    """Seconds as h:mm:ss ("-" for None): the time columns of `ghost-pipe status` and `results`."""
    if seconds is None:
        return "-"
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def job_row(run_dir: Path) -> dict[str, Any]:
    status = job_status(run_dir)
    try:
        spec = tomllib.loads((run_dir / JOB_FILE).read_text())
    except (OSError, ValueError):
        spec = {}
    stream = _json(run_dir / manifest_file("stream")).get("summary") or {}
    wall = [m.get("seconds") for m in (_json(p) for p in sorted((run_dir / MANIFEST_DIR).glob("*.json")))
            if isinstance(m.get("seconds"), (int, float))]
    metrics = _json(run_dir / METRICS_JSON)
    recon, depth, trajectory = (metrics.get(k) or {} for k in ("reconstruction", "depth", "trajectory"))
    row = {
        "job": status["job"], "state": status["state"], "input": (spec.get("input") or {}).get("path"),
        "frames": stream.get("frames"), "wall_s": round(sum(wall), 3) if wall else None,
        "model_fps": stream.get("model_fps"), "kv_peak_mib": _kv_peak_mib(run_dir) if stream else None,
        "acc_m": recon.get("acc"), "comp_m": recon.get("comp"), "nc": recon.get("nc"),
        "abs_rel": depth.get("abs_rel"), "ate_m": trajectory.get("ate_rmse"),
        "unusable_cameras": _unusable_cameras(run_dir) if stream else None,
    }
    for column, name in (("fused_ply", FUSED_PLY), ("mesh_ply", MESH_PLY), ("metrics_json", METRICS_JSON)):
        # Absolute: a results table is read from elsewhere (a notebook, DuckDB) than the root it was made under.
        row[column] = str((run_dir / name).resolve()) if (run_dir / name).is_file() else None
    # Every stage's, from its manifest (metrics.json lists only those behind its own figures).
    subs = [Substitution(**s).message() for s in run_substitutions(run_dir, STAGE_NAMES)]
    row["substitutions"] = "; ".join(subs) or None
    return row


def _unusable_cameras(run_dir: Path) -> int | None:
    """The frames the exports and the viewer would leave out, by their rule (stages/camera_check.py)."""
    from ghost_pipe.stages.camera_check import run_unusable_cameras
    try:
        return len(run_unusable_cameras(run_dir))
    except (OSError, ValueError, KeyError):
        return None


def _kv_peak_mib(run_dir: Path) -> float | None:
    from ghost_pipe.stages.stream_outputs import read_stream_table
    try:
        kv = read_stream_table(run_dir, columns=["kv_bytes"]).column("kv_bytes").to_pylist()
    except (OSError, ValueError, KeyError):
        return None
    return round(max(kv) / MIB, 3) if kv else None


def results(root: Path, jobs: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """The rows of `jobs` (names under `root` or run folders), or of every job under `root`."""
    run_dirs = [run_dir_of(root, job) for job in jobs] if jobs else [Path(r["path"]) for r in list_jobs(root)]
    return [job_row(d) for d in run_dirs]


def to_csv(rows: list[dict[str, Any]]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=NAMES, lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)
    return out.getvalue()


def to_parquet(rows: list[dict[str, Any]], path: Path) -> None:
    """The rows as a Parquet file, each column's meaning in its field metadata (`description`)."""
    import pyarrow as pa

    from ghost_pipe.io.parquet_schemas import write_table_atomic
    write_table_atomic(pa.Table.from_pylist(rows, schema=RESULTS_SCHEMA), path)


def to_text(rows: list[dict[str, Any]]) -> str:
    shown = ("job", "state", "frames", "wall_s", "model_fps", "kv_peak_mib", "acc_m", "comp_m", "abs_rel", "ate_m")
    header = ("job", "state", "frames", "time", "fps", "KV MiB", "acc m", "comp m", "AbsRel", "ATE m")

    def cell(name: str, value: Any) -> str:
        if value is None:
            return "-"
        if name == "wall_s":
            return hms(value)
        if isinstance(value, float):
            return f"{value:,.1f}" if name == "kv_peak_mib" else f"{value:.4g}"
        return str(value)

    table = [header] + [tuple(cell(n, r[n]) for n in shown) for r in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths)))
             for line in table]
    for r in rows:
        outputs = [r[k] for k in ("fused_ply", "mesh_ply", "metrics_json") if r[k]]
        if outputs:
            lines.append(f"{r['job']}: " + "  ".join(outputs))
        if r["substitutions"]:
            lines.append(f"{r['job']}: substituted: {r['substitutions']}")
    return "\n".join(lines)
