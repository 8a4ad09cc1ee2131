"""`ghost-pipe bench`: a matrix file -> one job per (method, budget, sequence) cell -> a results table.

A matrix file is a job file without [job] and [input], plus [bench] and [methods.*]:

    include = ["../cpu-tiny.toml"]          # optional, as in job files: merged first, in order
    [bench]
    name = "main"                           # default: the file's stem; cells go to <run root>/bench/<name>/
    dataset = "7scenes"                     # input kind of every sequence (7scenes, nrgbd, bonn, long3d, ...)
    root = "${GHOST_PIPE_DATA:-../../data}/7scenes"   # the benchmark's root folder
    sequences = ["chess/seq-03"]            # relative to root; [] or absent = every sequence it evaluates
    budgets = [1200000]                     # total KV positions over all global layers
    policies = ["full", "ghost"]            # shorthand: one method per policy with its defaults
    [methods.ghost-frame]                   # a named setting (a row of the table)
    policy = "ghost"
    label = "GHOST, frame-level only"       # row label (default: the key)
    allocation = "cosine"                   # default: the policy's own
    budgets = [600000]                      # default: [bench] budgets
    params = { w_k = 0.0, w_f = 1.0 }       # policy parameters (GhostWeights fields, tau)
    sweep = { tau = [0.25, 0.5] }           # one method per value (cartesian product over the keys)
    [decode] [model] [stream] [fuse] [mesh] [evaluate]   # as in job files, for every cell

`${VAR}` and `${VAR:-default}` are expanded in every string; relative paths are taken relative to the
matrix file (as in job files). A method's policy, budget, allocation, camera_frames and params replace the [stream] ones.

Cells are ordinary jobs run with the normal runner in `<bench folder>/<cell>/`, so `ghost-pipe status --root
<bench folder>` lists them, and re-running the bench skips every stage that is done (the runner's rule).
The results are read back from the cells' own files (metrics.json, the stream table), never from memory,
so a cell finished in an earlier session counts exactly like a new one. Beside the cells:

    results.md       the mean over sequences (EVALUATION.md's aggregation), then one table per sequence
    results.parquet  the same numbers, one row per cell (scope "sequence") and per method x budget ("mean")
    bench.json       the expansion: every cell's method, budget, parameters, sequence, status and error
    events.jsonl     bench_start, cell_done (status, seconds), bench_done

This module reads a matrix file into its cells (bench_run.py runs them, bench_results.py tables them)."""

from __future__ import annotations

import copy
import itertools
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ghost_pipe.io.run_folder import NAME_PATTERN
from ghost_pipe.jobs.spec import (PARAMS, JobSpec, JobSpecError, apply_overrides, check_budget, known_policies, parse,
                                 read_toml_with_includes)


BENCH_KEYS = ("name", "description", "dataset", "root", "sequences", "budgets", "policies")
METHOD_KEYS = ("policy", "label", "allocation", "budgets", "camera_frames", "params", "sweep")
JOB_SECTIONS = tuple(PARAMS)          # the job-file sections a matrix may set (the stage registry's)
NAME = NAME_PATTERN
ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")
MAX_CELL_NAME = 100                  # the job-name limit (run_folder.NAME_PATTERN)


class MatrixError(JobSpecError):
    """A matrix file that cannot run: one line naming the file and the key (exit code 2)."""


@dataclass(frozen=True)
class Method:
    """One setting of the table's rows (before crossing with budgets)."""

    name: str
    label: str
    policy: str
    allocation: str = ""
    params: dict[str, float] = field(default_factory=dict)
    budgets: tuple[int, ...] = ()          # empty for policy full
    camera_frames: int | None = None       # None: the [stream] value
    where: str = ""                        # the matrix key that defines it, for error messages


@dataclass(frozen=True)
class Cell:
    name: str                              # run folder (and job) name
    method: Method
    budget: int | None                     # None for policy full
    sequence: str                          # as named relative to the root
    input_path: Path
    spec: JobSpec


@dataclass
class Matrix:
    path: Path
    name: str
    description: str
    dataset: str
    root: Path
    sequences: list[str]
    methods: list[Method]
    cells: list[Cell]
    base: dict[str, dict[str, Any]]        # the job sections every cell starts from


def _expand(value: Any, where: str, origin: str) -> Any:
    """${VAR} / ${VAR:-default} in every string (data roots and checkpoints differ between machines)."""
    if isinstance(value, dict):
        return {k: _expand(v, f"{where} {k}" if where else f"[{k}]", origin) for k, v in value.items()}
    if isinstance(value, list):
        return [_expand(v, where, origin) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        name, default = m.group(1), m.group(2)
        if os.environ.get(name):
            return os.environ[name]
        if default is not None:
            return default
        raise MatrixError(f"{origin}: {where}: environment variable {name} is not set")
    return ENV.sub(sub, value)


def _int_list(value: Any, where: str, origin: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                                              for v in value):
        raise MatrixError(f"{origin}: {where} must be a non-empty list of positive integers (KV positions), "
                          f"got {value!r}")
    if len(set(value)) != len(value):
        raise MatrixError(f"{origin}: {where} lists a budget twice")
    return tuple(value)


def _number(value: Any, where: str, origin: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MatrixError(f"{origin}: {where} must be a number, got {value!r}")
    return float(value)


def value_tag(value: float) -> str:
    return format(value, "g")


def budget_tag(budget: int) -> str:
    """A short, unambiguous folder-name form: 1200000 -> 1.2M, 600000 -> 600k, 1632 -> 1632."""
    if budget >= 1_000_000 and budget % 100_000 == 0:
        return f"{budget / 1_000_000:g}M"
    if budget >= 1000 and budget % 1000 == 0:
        return f"{budget // 1000}k"
    return str(budget)


def _slug(sequence: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", sequence).strip("-.") or "seq"


def _methods(data: dict, budgets: tuple[int, ...] | None, origin: str) -> list[Method]:
    policies = known_policies()
    raw: list[tuple[str, dict, str]] = []
    shorthand = data["bench"].get("policies", [])
    if not isinstance(shorthand, list) or not all(isinstance(p, str) for p in shorthand):
        raise MatrixError(f"{origin}: [bench] policies must be a list of policy names")
    for p in shorthand:
        raw.append((p, {"policy": p}, "[bench] policies"))
    methods = data.get("methods", {})
    if not isinstance(methods, dict):
        raise MatrixError(f"{origin}: [methods] must be a table of [methods.NAME] tables")
    for name, table in methods.items():
        if not isinstance(table, dict):
            raise MatrixError(f"{origin}: [methods.{name}] must be a table")
        raw.append((name, table, f"[methods.{name}]"))
    if not raw:
        raise MatrixError(f"{origin}: no methods: give [bench] policies or [methods.NAME] tables")

    out: list[Method] = []
    for name, table, where in raw:
        if not NAME.match(name):
            raise MatrixError(f"{origin}: {where}: method name {name!r} must be letters, digits, '.', '_' or '-' "
                              "(it names run folders)")
        unknown = sorted(set(table) - set(METHOD_KEYS))
        if unknown:
            raise MatrixError(f"{origin}: unknown key {where} {unknown[0]} (known: {', '.join(METHOD_KEYS)})")
        policy = table.get("policy")
        if policy not in policies:
            key = where if where.startswith("[bench]") else f"{where} policy"
            raise MatrixError(f"{origin}: {key}: policy {policy!r} is unknown; known: {', '.join(policies)}")
        label = table.get("label", name)
        allocation = table.get("allocation", "")
        if not isinstance(label, str) or not isinstance(allocation, str):
            raise MatrixError(f"{origin}: {where} label and allocation must be strings")
        camera = table.get("camera_frames")
        if camera is not None and (isinstance(camera, bool) or not isinstance(camera, int) or camera < 0):
            raise MatrixError(f"{origin}: {where} camera_frames must be an integer >= 0, got {camera!r}")
        params = table.get("params", {})
        sweep = table.get("sweep", {})
        if not isinstance(params, dict) or not isinstance(sweep, dict):
            raise MatrixError(f"{origin}: {where} params and sweep must be tables")
        params = {k: _number(v, f"{where} params.{k}", origin) for k, v in params.items()}
        axes: list[tuple[str, list[float]]] = []
        for k, values in sweep.items():
            if not isinstance(values, list) or not values:
                raise MatrixError(f"{origin}: {where} sweep.{k} must be a non-empty list of numbers")
            axes.append((k, [_number(v, f"{where} sweep.{k}", origin) for v in values]))
        if policy == "full":
            if params or sweep or "budgets" in table or allocation:
                raise MatrixError(f"{origin}: {where}: policy 'full' keeps every position and takes no "
                                  "budgets, allocation, params or sweep")
            method_budgets: tuple[int, ...] = ()
        elif "budgets" in table:
            method_budgets = _int_list(table["budgets"], f"{where} budgets", origin)
        elif budgets is None:
            raise MatrixError(f"{origin}: {where}: policy {policy!r} needs budgets ([bench] budgets or "
                              f"{where} budgets)")
        else:
            method_budgets = budgets
        combos = list(itertools.product(*[values for _, values in axes])) if axes else [()]
        for combo in combos:
            swept = dict(zip([k for k, _ in axes], combo))
            if len(axes) == 1:
                suffix = f"-{value_tag(combo[0])}"
            else:
                suffix = "".join(f"-{k}{value_tag(v)}" for k, v in swept.items())
            label_suffix = f" ({', '.join(f'{k}={value_tag(v)}' for k, v in swept.items())})" if swept else ""
            out.append(Method(name=name + suffix, label=label + label_suffix, policy=policy, allocation=allocation,
                              params={**params, **swept}, budgets=method_budgets, camera_frames=camera,
                              where=where))
    names = [m.name for m in out]
    for m in out:
        if names.count(m.name) > 1:
            raise MatrixError(f"{origin}: {m.where}: method {m.name!r} is defined twice")
    return out


def _check_params(method: Method, num_layers: int, origin: str) -> None:
    """Parameter names and values, by the cache's own constructor (the one place that knows them)."""
    if method.policy == "full":
        return
    from ghost_pipe.eviction import make_policy
    where = method.where
    try:
        # A huge budget and uniform layers: only the parameters are judged here, the budget per cell later.
        make_policy(method.policy, 10 ** 12, num_layers, "uniform", **dict(method.params))
    except TypeError:
        raise MatrixError(f"{origin}: {where} params: policy {method.policy!r} does not take "
                          f"{', '.join(sorted(method.params))}") from None
    except ValueError as exc:
        raise MatrixError(f"{origin}: {where} params: {exc}") from None


def _sequences(bench: dict, dataset: str, root: Path, origin: str) -> list[str]:
    from ghost_pipe.datasets.frame import DatasetError
    from ghost_pipe.datasets.registry import list_sequences
    sequences = bench.get("sequences", [])
    if sequences == "all":
        sequences = []
    if not isinstance(sequences, list) or not all(isinstance(s, str) and s for s in sequences):
        raise MatrixError(f"{origin}: [bench] sequences must be a list of folder names relative to the root")
    if not sequences:
        try:
            listed = list_sequences(dataset, root)
        except (DatasetError, ValueError) as exc:
            raise MatrixError(f"{origin}: [bench] sequences: {exc}") from None
        sequences = [p.relative_to(root).as_posix() for p in listed]
        if not sequences:
            raise MatrixError(f"{origin}: [bench] sequences: no {dataset} sequences under {root}")
    for s in sequences:
        path = root / s
        if dataset == "video" and path.is_file():
            continue
        if not path.is_dir():
            raise MatrixError(f"{origin}: [bench] sequences: no sequence {s!r} under {root}")
    if len(set(sequences)) != len(sequences):
        raise MatrixError(f"{origin}: [bench] sequences lists a sequence twice")
    return sequences


def load_matrix(path: str | Path, overrides: tuple[str, ...] = ()) -> Matrix:
    """Read, validate and expand a matrix file into its cells (each a validated job spec). Nothing runs.
    `overrides`: `--set SECTION.KEY=VALUE` applied to the file's tables (bench or job sections) first."""
    from ghost_pipe.datasets.registry import DATASET_KINDS
    from ghost_pipe.model import get_config

    path = Path(path).resolve()
    origin = str(path)
    data = _expand(read_toml_with_includes(path, MatrixError, "matrix file"), "", origin)
    if overrides:
        data = apply_overrides(data, overrides)
        origin = f"{origin} with --set {' --set '.join(overrides)}"
    for section in data:
        if section not in ("bench", "methods", *JOB_SECTIONS):
            hint = " (set per cell from [bench] and [methods])" if section in ("job", "input") else ""
            raise MatrixError(f"{origin}: unknown section [{section}]{hint} (known: bench, methods, "
                              f"{', '.join(JOB_SECTIONS)})")
    bench = data.get("bench")
    if not isinstance(bench, dict):
        raise MatrixError(f"{origin}: [bench] table is required (dataset, root, budgets, ...)")
    unknown = sorted(set(bench) - set(BENCH_KEYS))
    if unknown:
        raise MatrixError(f"{origin}: unknown key [bench] {unknown[0]} (known: {', '.join(BENCH_KEYS)})")
    name = bench.get("name", path.stem)
    if not isinstance(name, str) or not NAME.match(name):
        raise MatrixError(f"{origin}: [bench] name {name!r} must be letters, digits, '.', '_' or '-'")
    dataset = bench.get("dataset")
    if dataset not in DATASET_KINDS:
        raise MatrixError(f"{origin}: [bench] dataset {dataset!r} is unknown; known: {', '.join(DATASET_KINDS)}")
    root_value = bench.get("root")
    if not isinstance(root_value, str) or not root_value:
        raise MatrixError(f"{origin}: [bench] root (the benchmark's folder) is required")
    root = (path.parent / root_value).resolve()
    if not root.is_dir():
        raise MatrixError(f"{origin}: [bench] root: {root} does not exist")
    budgets = _int_list(bench["budgets"], "[bench] budgets", origin) if "budgets" in bench else None
    methods = _methods(data, budgets, origin)
    sequences = _sequences(bench, dataset, root, origin)

    base = {s: copy.deepcopy(data[s]) for s in JOB_SECTIONS if s in data}
    for section, values in base.items():
        if not isinstance(values, dict):
            raise MatrixError(f"{origin}: [{section}] must be a table")
    # The shared sections alone first, so that their errors name the file without a cell.
    probe_data = copy.deepcopy(base)
    probe_data["stream"] = {**probe_data.get("stream", {}), "policy": "full", "budget": 0, "policy_params": {}}
    probe_data["job"] = {"name": "bench-base"}
    probe_data["input"] = {"path": str(root), "kind": dataset}
    spec0 = parse(probe_data, origin, path.parent)
    num_layers = get_config(spec0.data["model"]["preset"]).depth
    for m in methods:
        _check_params(m, num_layers, origin)

    cells: list[Cell] = []
    names: dict[str, tuple] = {}
    for m in methods:
        for budget in (m.budgets or (None,)):
            for seq in sequences:
                cell_name = f"{m.name}__{budget_tag(budget)}__{_slug(seq)}" if budget else f"{m.name}__{_slug(seq)}"
                if len(cell_name) > MAX_CELL_NAME:
                    raise MatrixError(f"{origin}: cell name {cell_name!r} is longer than {MAX_CELL_NAME} characters; "
                                      "use shorter method names")
                if cell_name in names:
                    raise MatrixError(f"{origin}: two cells would share the run folder {cell_name!r}")
                names[cell_name] = (m.name, budget, seq)
                cell_data = copy.deepcopy(base)
                stream = cell_data.setdefault("stream", {})
                stream.update(policy=m.policy, budget=budget or 0, allocation=m.allocation,
                              policy_params=dict(m.params))
                if m.camera_frames is not None:
                    stream["camera_frames"] = m.camera_frames
                cell_data["job"] = {"name": cell_name,
                                    "description": f"bench {name}: {m.label}"
                                                   + (f", budget {budget}" if budget else "") + f", {seq}"}
                cell_data["input"] = {"path": str(root / seq), "kind": dataset}
                where = f"{m.where}" + (f" budget {budget}" if budget else "") + f", sequence {seq}"
                spec = parse(cell_data, f"{origin}: {where}", path.parent)
                cells.append(Cell(cell_name, m, budget, seq, root / seq, spec))
    description = bench.get("description", "")
    return Matrix(path, name, description if isinstance(description, str) else "", dataset, root, sequences,
                  methods, cells, base)


def default_out(matrix: Matrix) -> Path:
    from ghost_pipe.jobs.queue import default_root
    return default_root() / "bench" / matrix.name


def validate_cells(matrix: Matrix, out: Path) -> None:
    """What can be checked before anything runs: every sequence opens with frames, every budget fits the
    frame size (B_l >= 2P), the checkpoint exists, and no cell's folder belongs to another job."""
    from ghost_pipe.datasets.frame import DatasetError
    from ghost_pipe.jobs.queue import check_run_dir
    from ghost_pipe.stages.inputs import probe
    origin = str(matrix.path)
    from ghost_pipe.io.hub import HubError, resolve_checkpoint
    checkpoint = matrix.cells[0].spec.data["model"]["checkpoint"] if matrix.cells else ""
    try:
        checkpoint = resolve_checkpoint(checkpoint) if checkpoint else ""
    except HubError as exc:
        raise MatrixError(f"{origin}: [model] checkpoint {exc}") from None
    if checkpoint and not Path(checkpoint).is_file():
        from ghost_pipe.model.checkpoint import MISSING_CHECKPOINT_HINT
        raise MatrixError(f"{origin}: [model] checkpoint {checkpoint}: file not found; {MISSING_CHECKPOINT_HINT}")
    sizes: dict[str, dict] = {}
    for cell in matrix.cells:
        if cell.sequence not in sizes:
            try:
                sizes[cell.sequence] = probe(cell.input_path, cell.spec.input_kind, cell.spec.params("decode"))
            except DatasetError as exc:
                raise MatrixError(f"{origin}: [bench] sequences: {exc}") from None
            except ValueError as exc:
                raise MatrixError(f"{origin}: {exc}") from None
        info = sizes[cell.sequence]
        check_budget(cell.spec, info["height"], info["width"])
        check_run_dir(out / cell.name, cell.spec)
