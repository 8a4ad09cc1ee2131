"""Jobs built from input paths: `ghost-pipe run INPUT...`, `submit INPUT...` and `plan INPUT...`, no job file.

A target on the command line is a job file (`*.toml`), or an input: a video, an image folder, a dataset
sequence, a folder of videos (one job each) or a glob pattern the shell left unexpanded (one job per match).
An input's job is the defaults, or `--job TEMPLATE.toml`, with `--set` overrides on top, named after the
input (`unique_names`), and written resolved to its run folder as every job is. With no checkpoint, preset
or predictor chosen anywhere (template, `--checkpoint`, `--set model.KEY=...`), it runs the built-in demo
model with its settings (jobs/model_settings.py): a run needs no download, and says so.
"""

from __future__ import annotations

import glob
import hashlib
import re
from pathlib import Path
from typing import Callable, Iterable

from ghost_pipe.datasets.image_io import IMAGE_SUFFIXES
from ghost_pipe.io.run_folder import JOB_FILE, NAME_PATTERN, NAME_RULE
from ghost_pipe.jobs.model_settings import model_sections
from ghost_pipe.jobs.spec import (JobSpec, JobSpecError, apply_overrides, load_job, merge_tables, parse,
                                  parse_override, read_toml_with_includes)
from ghost_pipe.stages.inputs import VIDEO_SUFFIXES, detect_kind

JOB_FILE_SUFFIX = ".toml"
BUILTIN_NOTE = ("no checkpoint given: the built-in demo model (5.7 M parameters, trained on synthetic rooms) at "
                "126 px, a quick look rather than a reconstruction of real footage; --checkpoint FILE runs the "
                "official StreamVGGT")
_GLOB_CHARS = re.compile(r"[*?\[]")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def is_job_file(target: str | Path) -> bool:
    return Path(target).suffix.lower() == JOB_FILE_SUFFIX


def expand_inputs(targets: Iterable[str]) -> list[Path]:
    """The inputs the command line names, in its order, each once: a glob pattern gives its matches (sorted),
    a folder that holds videos and is neither an image folder nor a dataset sequence gives each video in it."""
    out: list[Path] = []
    for target in targets:
        if _GLOB_CHARS.search(target) and not Path(target).exists():
            matches = sorted(glob.glob(target))
            if not matches:
                raise JobSpecError(f"{target}: no file or folder matches this pattern")
            paths = [Path(m) for m in matches]
        else:
            path = Path(target)
            if not path.exists():
                raise JobSpecError(f"{target}: no such file or folder")
            paths = _videos_in(path) or [path]
        for path in paths:
            path = path.resolve()
            if path not in out:
                out.append(path)
    return out


def _videos_in(folder: Path) -> list[Path]:
    """The videos directly in `folder` when it is a folder of videos (no images, no dataset layout), else []."""
    if not folder.is_dir() or detect_kind(folder) != "images":
        return []
    files = [p for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")]
    if any(p.suffix.lower() in IMAGE_SUFFIXES for p in files):
        return []
    return [p for p in files if p.suffix.lower() in VIDEO_SUFFIXES]


def job_name(path: Path) -> str:
    """A job name (jobs' NAME_PATTERN) from an input's file or folder name: `IMG_0042.MOV` -> `IMG_0042`."""
    stem = path.stem if path.is_file() else path.name
    name = _UNSAFE.sub("-", stem).strip("-._")[:100].rstrip("-._")
    return name or "input"


def _path_tag(path: Path) -> str:
    """Eight hex digits of the input's absolute path: the same input always gets the same tag."""
    return hashlib.sha256(str(path).encode()).hexdigest()[:8]


def unique_names(inputs: list[Path], root: Path) -> list[str]:
    """One name per input, stable across runs (so `run` again finds the same run folder and resumes it):
    the input's own name; its parent's name before it where two inputs share one (`chess-seq-01`); and a tag
    of its absolute path where that still clashes or where a run folder of that name holds another input."""
    own = [job_name(p) for p in inputs]
    names = [_fit(f"{job_name(p.parent)}-{n}") if own.count(n) > 1 else n for p, n in zip(inputs, own)]
    return [_fit(n, f"-{_path_tag(p)}") if names.count(n) > 1 or _taken_by_other(root / n, p) else n
            for p, n in zip(inputs, names)]


def _fit(name: str, suffix: str = "") -> str:
    return name[:100 - len(suffix)].rstrip("-._") + suffix


def _taken_by_other(run_dir: Path, path: Path) -> bool:
    """Whether `run_dir` is something other than this input's run folder (check_run_dir would refuse it)."""
    if not run_dir.exists():
        return False
    if not run_dir.is_dir():
        return True
    job_file = run_dir / JOB_FILE
    if not job_file.is_file():
        return any(run_dir.iterdir())
    try:
        return load_job(job_file).input_path != path
    except JobSpecError:
        return True


def _chooses(overrides: tuple[str, ...], section: str, key: str) -> bool:
    return any(parse_override(text)[0][:2] == [section, key] for text in overrides)


def input_specs(inputs: list[Path], root: Path | None = None, *, template: str | Path | None = None,
                overrides: tuple[str, ...] = (), name: str | None = None,
                log: Callable[[str], None] = lambda message: None) -> list[JobSpec]:
    """The job of each input: the template (or the defaults), `overrides`, its input path and its name.
    `root` (--root) decides which run folders the names must not clash with; None: the template's
    [job] root, else $GHOST_PIPE_ROOT, else ./outputs, as for a job file."""
    from ghost_pipe.jobs.queue import default_root
    if name is not None:
        if len(inputs) != 1:
            raise JobSpecError(f"--name {name}: names one job, but {len(inputs)} inputs were given")
        if not NAME_PATTERN.match(name):
            raise JobSpecError(f"--name {name!r}: must be {NAME_RULE}")
    base: dict = {}
    base_dir = Path.cwd()
    origin = "job built from the defaults"
    if template is not None:
        template = Path(template).resolve()
        if not template.is_file():
            raise JobSpecError(f"--job {template}: no such job file")
        base = read_toml_with_includes(template)
        base_dir = template.parent
        origin = f"job {template}"
    # No model chosen anywhere (no checkpoint, preset or predictor): the built-in demo model with its
    # settings, which the template and the overrides still override key by key.
    model = base.get("model", {})
    chosen = ("checkpoint", "preset", "predictor")
    if not any(model.get(key) or _chooses(overrides, "model", key) for key in chosen):
        base = merge_tables(model_sections(), base)
        log(BUILTIN_NOTE)
    if root is None:
        job_root = base.get("job", {}).get("root") or ""
        root = (base_dir / job_root).resolve() if job_root else default_root()
    names = [name] if name else unique_names(inputs, root)
    if overrides:
        origin += f" with --set {' --set '.join(overrides)}"
    specs = []
    for path, job in zip(inputs, names):
        data = merge_tables(base, {"job": {"name": job}, "input": {"path": str(path)}})
        specs.append(parse(apply_overrides(data, overrides), f"{path} ({origin})", base_dir))
    return specs
