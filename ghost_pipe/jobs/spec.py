"""Job specs: a TOML file -> a validated, fully resolved job (every parameter explicit, paths absolute).

    include = ["../configs/cpu-tiny.toml"]   # optional: partial specs merged first, in order
    [job]      name, description, root (the run root, e.g. storage every Ray node sees; relative to the job
               file; `--root` overrides it; "" = $GHOST_PIPE_ROOT or ./outputs)
    [input]    path (relative to the job file), kind (auto | video | images | 7scenes | nrgbd | bonn | long3d),
               intrinsics = [fx, fy, cx, cy] or intrinsics_file = "PATH" (relative to the job file): the known
               camera, pixels at the source resolution (datasets/calibration.py; [] and "" = none); the file
               may be a per-frame table (CSV frame,fx,fy,cx,cy or a JSON list) for a zooming video
    [decode]   [model]   [stream] (+ [stream.policy_params])   [fuse]   [mesh]   [evaluate]   (the stages')
    [limits]   how each stage's process is supervised: time, stall and memory limits (jobs/limits.py)
    [slurm]    partition, account, time limit, GPUs, CPUs, memory, sbatch options (jobs/slurm_params.py)

Defaults come from the parameter dataclasses (the stage registry's and LimitsParams), so a spec can be as short as `[input] path = ...`.
Each key is declared once in its section's class (type, default, help: stages/params.py `param`); values are
checked against the declared types, and `ghost-pipe config` prints them (jobs/config_reference.py).
Unknown sections or keys, wrong types and impossible values are `JobSpecError`s with one line naming the
file and the key. The resolved spec is written to the run folder as `job.toml`.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, fields
from functools import cached_property
from pathlib import Path
from typing import Any

from ghost_pipe.datasets.calibration import (CalibrationError, KnownIntrinsics, PerFrameIntrinsics, from_exif,
                                              from_values, read_intrinsics_file)
from ghost_pipe.io.run_folder import NAME_PATTERN, NAME_RULE
from ghost_pipe.io.toml_writer import dumps
from ghost_pipe.stages.inputs import INPUT_KINDS
from ghost_pipe.jobs.limits import LimitsParams
from ghost_pipe.jobs.slurm_params import SlurmParams
from ghost_pipe.stages.params import check_section, param
from ghost_pipe.stages.registry import SECTIONS as PARAMS

EXIF = "exif"          # [input] intrinsics = "exif": the photos' EXIF focal length (datasets/calibration.from_exif)

SPEC_VERSION = 1
# Every table with a parameter class: the stages' sections, [limits] (how the runner supervises them) and
# [slurm] (what the slurm backend asks the cluster for).
TABLES = {**PARAMS, "limits": LimitsParams, "slurm": SlurmParams}


@dataclass(frozen=True)
class JobTable:
    """[job]: the job's name and where its run folder goes (read by `parse`, not a stage's parameters)."""

    name: str = param("", "the job's name, its run folder's; \"\" = the job file's name (or the input's)")
    description: str = param("", "free text about the job, kept in its resolved job.toml")
    root: str = param("", "the run root (relative to the job file; --root overrides it); "
                          "\"\" = $GHOST_PIPE_ROOT or ./outputs")
    spec_version: int = param(SPEC_VERSION, "the job-file format's version (ghost-pipe writes the current one)")


@dataclass(frozen=True)
class InputTable:
    """[input]: what the job reconstructs (read by `parse`; [input] kind and the known camera go to decode)."""

    path: str = param("", "the input (required): a video, an image folder or a dataset sequence, relative to "
                          "the job file")
    kind: str = param("auto", f"what the input is: {' | '.join(INPUT_KINDS)} (auto: from its layout)")
    # A list or "exif": `parse` checks it (and datasets/calibration.py the values).
    intrinsics: Any = param([], "the known camera [fx, fy, cx, cy], pixels at the source resolution, or \"exif\" "
                                "(the photos' EXIF); [] = none", shown="list|exif")
    intrinsics_file: str = param("", "the known camera's file: COLMAP cameras.txt, a 3x3 matrix, JSON fx/fy/cx/cy, "
                                     "or a per-frame CSV / JSON table; relative to the job file; \"\" = none")


# Every section of a job file with the class that declares its keys, in the order `ghost-pipe config` shows.
ALL_TABLES: dict[str, type] = {"job": JobTable, "input": InputTable, **TABLES}


class JobSpecError(ValueError):
    """A job spec that cannot run: the message names the file and the key."""


def defaults() -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for section, cls in ALL_TABLES.items():
        out[section] = asdict(cls())
    return out


def known_policies() -> tuple[str, ...]:
    """Eviction policies this build offers: the names the eviction package's registry knows."""
    from ghost_pipe.eviction import policy_names
    return policy_names()


def merge_tables(base: dict, top: dict) -> dict:
    """`top` over `base`, tables merged key by key (how `include` files combine)."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = value
    return out


def read_toml_with_includes(path: Path, error: type[ValueError] = JobSpecError, what: str = "job file",
                            seen: tuple[Path, ...] = ()) -> dict:
    """A TOML file with its `include = [...]` files merged first, in order (paths relative to the file).
    Job files and bench matrix files share this; `error` is the caller's one-line error class."""
    if path in seen:
        raise error(f"{seen[0]}: include cycle ({' -> '.join(str(p) for p in seen + (path,))})")
    if not path.is_file():
        raise error(f"{path}: {what} not found" if not seen else f"{seen[0]}: included file {path} not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
    includes = data.pop("include", [])
    if isinstance(includes, str):
        includes = [includes]
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise error(f"{path}: include must be a path or a list of paths")
    merged: dict = {}
    for inc in includes:
        merged = merge_tables(merged, read_toml_with_includes((path.parent / inc).resolve(), error, what,
                                                              seen + (path,)))
    return merge_tables(merged, data)


def _check_types(data: dict, origin: str) -> dict:
    """`data` checked against the sections' declarations (stages/params.py) and merged over the defaults."""
    base = defaults()
    out: dict[str, dict[str, Any]] = {}
    for section, values in data.items():
        if section not in ALL_TABLES:
            raise JobSpecError(f"{origin}: unknown section [{section}] (known: {', '.join(base)})")
        if not isinstance(values, dict):
            raise JobSpecError(f"{origin}: [{section}] must be a table")
        try:
            out[section] = check_section(ALL_TABLES[section], section, values)
        except ValueError as exc:
            raise JobSpecError(f"{origin}: {exc}") from None
    return merge_tables(base, out)


@dataclass
class JobSpec:
    """A resolved job: `data` holds every section with every key."""

    data: dict[str, dict[str, Any]]
    origin: str = "<spec>"

    @property
    def name(self) -> str:
        return self.data["job"]["name"]

    @property
    def input_path(self) -> Path:
        return Path(self.data["input"]["path"])

    @property
    def input_kind(self) -> str:
        return self.data["input"]["kind"]

    @cached_property
    def known_intrinsics(self) -> KnownIntrinsics | PerFrameIntrinsics | None:
        """The camera `[input] intrinsics` or `intrinsics_file` gives (source resolution; a per-frame table's
        cameras, by source frame index), None without one;
        CalibrationError for one that cannot be used (`parse` turns it into a JobSpecError)."""
        inp = self.data["input"]
        if inp.get("intrinsics_file"):
            return read_intrinsics_file(inp["intrinsics_file"])
        if inp.get("intrinsics") == EXIF:
            return from_exif(self._photos())
        if inp.get("intrinsics"):
            return from_values(inp["intrinsics"])
        return None

    def _photos(self) -> list[Path]:
        """The input's photos, for `intrinsics = "exif"`: an image folder's, in the order it is read."""
        from ghost_pipe.datasets.frame import DatasetError
        from ghost_pipe.datasets.image_folder import ImageFolder
        path = self.input_path
        if not path.is_dir() or self.input_kind not in ("auto", "images"):
            raise CalibrationError(f"[input] intrinsics = \"exif\" reads the EXIF of an image folder's photos; "
                                   f"{path} is not one: give intrinsics = [fx, fy, cx, cy] or an intrinsics_file")
        try:
            return ImageFolder(path).image_paths
        except DatasetError as exc:
            raise CalibrationError(f"[input] intrinsics = \"exif\": {exc}") from None

    def params(self, section: str):
        cls = TABLES[section]
        return cls(**{f.name: self.data[section][f.name] for f in fields(cls)})

    def identity(self) -> dict[str, str]:
        """What makes two specs the same job (the rest are parameters that may change between runs)."""
        return {"name": self.name, "input_path": str(self.input_path)}

    def to_toml(self) -> str:
        header = ("# Resolved job spec written by ghost-pipe: every parameter explicit. "
                  "`ghost-pipe resume` reads this file.\n")
        return header + dumps(self.data)


def intrinsics_error(spec: JobSpec, exc: CalibrationError) -> JobSpecError:
    """The one-line error of known intrinsics that cannot be used (the message names the key or the file)."""
    where = "[input] intrinsics_file " if spec.data["input"]["intrinsics_file"] else ""
    return JobSpecError(f"{spec.origin}: {where}{exc}")


def parse(data: dict, origin: str, base_dir: Path, default_name: str = "") -> JobSpec:
    """Validate a spec dict (as read from TOML); relative paths are taken relative to `base_dir`."""
    data = _check_types(data, origin)
    job, inp, model, stream = data["job"], data["input"], data["model"], data["stream"]
    job["name"] = job["name"] or default_name
    job["spec_version"] = SPEC_VERSION
    if not NAME_PATTERN.match(job["name"]):
        raise JobSpecError(f"{origin}: [job] name {job['name']!r} must be {NAME_RULE}")
    if not inp["path"]:
        raise JobSpecError(f"{origin}: [input] path is required")
    inp["path"] = str((base_dir / inp["path"]).resolve())
    if job["root"]:
        job["root"] = str((base_dir / job["root"]).resolve())
    if not isinstance(inp["intrinsics"], list) and inp["intrinsics"] != EXIF:
        raise JobSpecError(f"{origin}: [input] intrinsics must be four numbers [fx, fy, cx, cy] (pixels at the "
                           f"source resolution) or \"exif\" (an image folder's EXIF focal length), got "
                           f"{inp['intrinsics']!r}")
    if inp["intrinsics"] and inp["intrinsics_file"]:
        raise JobSpecError(f"{origin}: [input] give intrinsics or intrinsics_file, not both")
    if inp["intrinsics_file"]:
        inp["intrinsics_file"] = str((base_dir / inp["intrinsics_file"]).resolve())
    if inp["kind"] not in INPUT_KINDS:
        raise JobSpecError(f"{origin}: [input] kind {inp['kind']!r} is unknown; known: {', '.join(INPUT_KINDS)}")
    if model["checkpoint"].startswith("hf://"):        # a Hugging Face name (io/hub.py), looked up at run time
        from ghost_pipe.io.hub import parse_ref
        try:
            parse_ref(model["checkpoint"])
        except ValueError as exc:
            raise JobSpecError(f"{origin}: [model] checkpoint {exc}") from None
    elif model["checkpoint"]:
        model["checkpoint"] = str((base_dir / model["checkpoint"]).resolve())
    spec = JobSpec(data, origin)
    try:
        spec.known_intrinsics          # read and checked once here; the stages are handed the values
    except CalibrationError as exc:
        raise intrinsics_error(spec, exc) from None
    for section in TABLES:                 # each section's own checks (its params class's validate())
        try:
            spec.params(section).validate()
        except ValueError as exc:
            raise JobSpecError(f"{origin}: {exc}") from None
    # Checks across sections.
    if model["predictor"] == "oracle" and stream["policy"] != "full":
        raise JobSpecError(f"{origin}: [model] predictor = \"oracle\" has no KV cache: set [stream] policy = \"full\"")
    return spec


def parse_override(text: str) -> tuple[list[str], Any]:
    """`section.key=value` (or `section.table.key=value`) -> (path, value). The value is read as a TOML value
    (`3`, `0.5`, `true`, `"x"`, `[1, 2]`, `{ a = 1 }`); anything that is not one is taken as a plain string,
    so `--set stream.policy=ghost` needs no quotes."""
    key, sep, raw = text.partition("=")
    path = [part.strip() for part in key.split(".")]
    if not sep or len(path) < 2 or not all(path):
        raise JobSpecError(f"--set {text}: expected SECTION.KEY=VALUE (e.g. stream.budget=40000)")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path, value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    """`data` with each `--set` override applied in order (checked with the file by `parse`)."""
    out = merge_tables({}, data)
    for text in overrides:
        path, value = parse_override(text)
        table = out
        for part in path[:-1]:
            nxt = table.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise JobSpecError(f"--set {text}: {'.'.join(path[:-1])} is not a table")
            table = nxt
        table[path[-1]] = value
    return out


def load_job(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> JobSpec:
    """Read, merge includes, apply `--set` overrides, validate and resolve a job file."""
    path = Path(path).resolve()
    data = read_toml_with_includes(path)
    origin = str(path)
    if overrides:
        data = apply_overrides(data, overrides)
        origin = f"{path} with --set {' --set '.join(overrides)}"
    return parse(data, origin, path.parent, default_name=path.stem)


def check_budget(spec: JobSpec, height: int, width: int) -> None:
    """GHOST.md: a layer budget below two frames' tokens (B_l < 2P) is invalid; checked when the job is
    validated, with the cache's own rule for the job's allocation, before any model is built."""
    s = spec.data["stream"]
    if s["policy"] == "full":
        return
    from ghost_pipe.model import get_config
    cfg = get_config(spec.data["model"]["preset"])
    per_frame = cfg.tokens_per_frame(height, width)
    from ghost_pipe.eviction import make_policy
    try:
        policy = make_policy(s["policy"], s["budget"], cfg.depth, s["allocation"] or None, **dict(s["policy_params"]))
        policy.set_tokens_per_frame(per_frame)
    except (ValueError, TypeError) as exc:
        raise JobSpecError(f"{spec.origin}: [stream] {exc} ({width}x{height} frames have {per_frame} tokens, "
                           f"{cfg.depth} layers)") from None
