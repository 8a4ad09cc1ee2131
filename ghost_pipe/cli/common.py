"""What the commands share: the run root and backend options, --set and the decode shortcuts, JOB_FILE|INPUT
targets, and the one place expected errors become one-line messages and exit codes."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ghost_pipe.jobs.backends.registry import BACKEND_NAMES, DEFAULT_BACKEND


class ConfigError(click.ClickException):
    """A job spec or input that cannot run: one line, exit code 2 (click's usage-error code)."""

    exit_code = 2


class PartialBatch(click.ClickException):
    """Several jobs in one command, some done and some failed: one line naming the failed, EXIT_PARTIAL (a
    script can tell "requeue these" from "nothing worked")."""

    exit_code = 3


def root_option(func):
    return click.option("--root", type=click.Path(file_okay=False, path_type=str), default=None,
                        help="Run root holding one folder per job [default: a job file's [job] root, else "
                             "$GHOST_PIPE_ROOT, else ./outputs].")(func)


def run_root(root: str | None, spec=None):
    """--root, else the job's [job] root, else $GHOST_PIPE_ROOT, else ./outputs."""
    from ghost_pipe.jobs.queue import default_root
    from pathlib import Path
    return Path(root) if root else default_root(spec)


def backend_options(func):
    """--backend (a name of the backends' registry) and --address."""
    func = click.option("--address", default=None, metavar="ADDR",
                        help="Ray cluster address (host:port, ray://host:port or auto) [default: $RAY_ADDRESS, "
                             "a running local cluster, else a new local Ray instance]. Ray backend only.")(func)
    return click.option("--backend", type=click.Choice(BACKEND_NAMES), default=DEFAULT_BACKEND, show_default=True,
                        help="Where stages run: in this process, as Ray tasks on a cluster (pip install "
                             "'ghost-pipe[ray]'), or each job as a Slurm batch job (pip install 'ghost-pipe[slurm]'); "
                             "for ray and slurm the run root must be on storage every node sees.")(func)


def slurm_options(func):
    """Shortcuts for [slurm] settings (--set slurm.KEY=VALUE reaches every one)."""
    options = [
        click.option("--partition", default=None, help="slurm.partition: the Slurm partition."),
        click.option("--account", default=None, help="slurm.account: the Slurm account to charge."),
        click.option("--qos", default=None, help="slurm.qos: the Slurm quality of service."),
        click.option("--time-limit", "time_minutes", type=click.IntRange(min=1), default=None,
                     help="slurm.time_minutes: the allocation's time limit in minutes (longer runs requeue)."),
        click.option("--gpus", type=click.IntRange(min=0), default=None, help="slurm.gpus: GPUs per job."),
        click.option("--cpus", type=click.IntRange(min=1), default=None, help="slurm.cpus: CPUs per task."),
        click.option("--mem-gb", type=click.FloatRange(min=0), default=None, help="slurm.mem_gb: memory per job."),
        click.option("--sbatch", "sbatch_options", multiple=True, metavar="--NAME[=VALUE]",
                     help="slurm.sbatch: one more sbatch option (repeatable), e.g. --sbatch=--constraint=a100."),
    ]
    return _with_options(func, options)


def _with_options(func, options: list):
    """`func` decorated with click `options`, which --help lists in the order given."""
    for option in reversed(options):
        func = option(func)
    return func


def _shortcut_overrides(kwargs: dict, section: str, keys: tuple[str, ...]) -> tuple[str, ...]:
    """Shortcut flags popped from `kwargs` as `--set SECTION.KEY=VALUE` overrides (JSON strings, numbers and
    lists are TOML values: typed and checked as in the file); flags not given add nothing."""
    import json
    out = []
    for key in keys:
        value = kwargs.pop(key, None)
        if value is not None and value != ():
            out.append(f"{section}.{key}={json.dumps(list(value) if isinstance(value, tuple) else value)}")
    return tuple(out)


def slurm_overrides(kwargs: dict) -> tuple[str, ...]:
    """The --partition ... --sbatch shortcuts as --set overrides (removed from kwargs)."""
    kwargs["sbatch"] = kwargs.pop("sbatch_options", ())
    return _shortcut_overrides(kwargs, "slurm", ("partition", "account", "qos", "time_minutes", "gpus", "cpus",
                                                 "mem_gb", "sbatch"))


# What an interrupted command can do next: commands that stream resume from a snapshot; the others start over.
_INTERRUPTED = {
    "eval_cmd": "interrupted; nothing was written: `ghost-pipe eval` again evaluates from the start",
    "export_cmd": "interrupted; the export is incomplete: run `ghost-pipe export` again",
    "bench_cmd": "interrupted; finished cells are kept: `ghost-pipe bench` again runs only the rest",
}


_INTERRUPTED_DEFAULT = "interrupted; `ghost-pipe resume JOB` continues from the last snapshot"


# Exit codes (README, "Exit codes"): what a script that requeues needs to tell apart.
EXIT_FAILED = 1            # a stage failed or the job was refused (click's error exit)


EXIT_CONFIG = 2            # the job file or the command line is wrong (click's usage exit)


EXIT_PARTIAL = 3           # several jobs in one command: some finished, some failed (each named)


EXIT_CHECKPOINTED = 75     # SIGUSR1: progress saved on request, `resume` continues (sysexits' EX_TEMPFAIL)


EXIT_INTERRUPTED = 130     # Ctrl-C (128 + SIGINT): stopped, resumable


EXIT_TERMINATED = 143      # SIGTERM (128 + SIGTERM: a scheduler's or kill's stop): stopped, resumable


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that the same clean stop runs; exits EXIT_TERMINATED."""


def _named(message: str) -> str:
    """The interruption message with the job's real name where a runner of this process stopped one."""
    runner = sys.modules.get("ghost_pipe.jobs.runner")
    names = list(dict.fromkeys(getattr(runner, "INTERRUPTED_JOBS", []) if runner else []))
    if "resume JOB" not in message or not names:
        return message
    return message.replace("`ghost-pipe resume JOB`", " / ".join(f"`ghost-pipe resume {n}`" for n in names))


def job_errors(func):
    """Map the jobs layer's expected errors onto one-line click errors and the exit codes above."""
    import functools
    interrupted = _INTERRUPTED.get(func.__name__, _INTERRUPTED_DEFAULT)

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        import signal

        # SIGTERM (kill, a scheduler's stop) ends a run like Ctrl-C: state "interrupted", resumable.
        try:
            previous = signal.signal(signal.SIGTERM, _interrupt)
        except ValueError:          # not the main thread: leave signals alone
            previous = None
        try:
            return func(*args, **kwargs)
        except KeyboardInterrupt as exc:
            click.echo(_named(interrupted), err=True)
            raise SystemExit(EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED) from None
        except Exception as exc:
            _raise_for_user(exc)
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    return wrapper


def _raise_for_user(exc: Exception) -> None:
    """The jobs layer's expected errors as one-line click errors and exit codes; returns for anything else.
    Its error classes are imported only here, once one was raised: importing them loads torch, which a
    command that runs stages does only after starting its fork server (start_stage_server)."""
    from ghost_pipe.jobs.lock import JobLockedError
    from ghost_pipe.io.path_errors import PATH_ERRNOS, path_error_message
    from ghost_pipe.jobs.runner import DISK_ERRNOS, JobCancelled, JobCheckpointed, JobFailed, disk_error_message
    from ghost_pipe.jobs.spec import JobSpecError
    from ghost_pipe.stages.context import StageError
    if isinstance(exc, JobSpecError):
        raise ConfigError(str(exc)) from None
    if isinstance(exc, (JobLockedError, JobFailed, JobCancelled, StageError)):
        raise click.ClickException(str(exc)) from None
    if isinstance(exc, OSError) and exc.errno in DISK_ERRNOS:
        raise click.ClickException(disk_error_message(exc, Path.cwd())) from None
    if isinstance(exc, OSError) and exc.errno in PATH_ERRNOS and exc.filename:
        raise click.ClickException(path_error_message(exc)) from None
    if isinstance(exc, JobCheckpointed):
        click.echo(str(exc), err=True)
        raise SystemExit(EXIT_CHECKPOINTED) from None


def start_stage_server() -> None:
    """First thing in a command that runs stages in this machine: the fork server's imports overlap the
    command's own (jobs/fork_server.py)."""
    from ghost_pipe.jobs.fork_server import start_early
    start_early()


def _interrupt(signum, frame) -> None:
    raise Terminated()


def log_line(message: str) -> None:
    click.echo(message, err=True)


def spec_override_options(func):
    """--set SECTION.KEY=VALUE (repeatable) and the common decode settings as shortcuts."""
    options = [
        click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                     help="Override a job-file setting (typed and checked like the file); repeatable, "
                          "e.g. --set stream.budget=40000 --set fuse.voxel_fraction=0.01."),
        click.option("--start", type=click.IntRange(min=0), default=None, help="decode.start: first source frame."),
        click.option("--end", type=click.IntRange(min=0), default=None, help="decode.end: one past the last source frame."),
        click.option("--stride", type=click.IntRange(min=1), default=None, help="decode.stride: every N-th frame."),
        click.option("--target-frames", type=click.IntRange(min=1), default=None,
                     help="decode.target_frames: choose the stride for about this many frames."),
        click.option("--max-frames", type=click.IntRange(min=1), default=None, help="decode.max_frames."),
        click.option("--start-s", type=click.FloatRange(min=0), default=None,
                     help="decode.start_s: a video's first time considered, in seconds (its frames' timestamps)."),
        click.option("--end-s", type=click.FloatRange(min=0), default=None,
                     help="decode.end_s: a video's frames before this time, in seconds."),
        click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="decode.fps: at most this many frames a second, by the video's timestamps."),
    ]
    return _with_options(func, options)


def _overrides(kwargs: dict) -> tuple[str, ...]:
    """The decode shortcuts (--start, --end, ...) and --checkpoint as overrides, then the --set ones."""
    import json
    shortcuts = _shortcut_overrides(kwargs, "decode", ("start", "end", "stride", "target_frames", "max_frames",
                                                       "start_s", "end_s", "fps"))
    checkpoint = kwargs.pop("checkpoint", None)
    if checkpoint:                  # a path on the command line is the shell's: relative to the working folder
        checkpoint = checkpoint if checkpoint.startswith("hf://") else str(Path(checkpoint).resolve())
        shortcuts += (f"model.checkpoint={json.dumps(checkpoint)}",)
    return shortcuts + tuple(kwargs.pop("overrides", ()))


def target_options(func):
    """JOB_FILE|INPUT... and what builds a job from an input (jobs/inputs.py)."""
    options = [
        click.argument("targets", nargs=-1, required=True, metavar="JOB_FILE|INPUT..."),
        click.option("--job", "template", type=click.Path(dir_okay=False, path_type=str), default=None,
                     help="With INPUTs: the job file they run with (its input and name replaced) [default: the "
                          "defaults; with no checkpoint or preset chosen, the built-in demo model]."),
        click.option("--name", default=None, help="With one INPUT: its job's name [default: the input's name]."),
        click.option("--checkpoint", default=None, metavar="FILE|hf://OWNER/REPO/FILE",
                     help="model.checkpoint: the official checkpoints.pth, model.pt or .safetensors."),
    ]
    return _with_options(func, options)


def specs_from(targets: tuple[str, ...], kwargs: dict, root: str | None) -> list:
    """The jobs the command line names: each job file (*.toml) with the overrides, then each INPUT (a video,
    an image folder, a dataset sequence, a folder of videos, a glob) as a job built by jobs/inputs.py."""
    from ghost_pipe.jobs.inputs import expand_inputs, input_specs, is_job_file
    template, name = kwargs.pop("template", None), kwargs.pop("name", None)
    overrides = _overrides(kwargs)
    files = [t for t in targets if is_job_file(t)]
    if files and (template or name):
        option = "--job" if template else "--name"
        raise click.UsageError(f"{option} is for INPUTs; {files[0]} is a job file (its [job] section says it)")
    from ghost_pipe.jobs.spec import load_job
    specs = [load_job(target, overrides) for target in files]
    inputs = [t for t in targets if not is_job_file(t)]
    if inputs:
        specs += input_specs(expand_inputs(inputs), Path(root) if root else None, template=template,
                             overrides=overrides, name=name, log=log_line)
    names = [spec.name for spec in specs]
    clash = next((n for n in names if names.count(n) > 1), None)
    if clash:
        raise ConfigError(f"two jobs of this command are both named {clash!r}: give each its own name")
    return specs


def print_summary(run_dir, summaries: dict) -> None:
    s = summaries.get("stream") or {}
    f = summaries.get("fuse") or {}
    m = summaries.get("mesh") or {}
    e = summaries.get("evaluate") or {}
    decoded = (summaries.get("decode") or {}).get("frames")
    # --until decode: no stream ran, so the frames decoded (never "? frames" for a run that did its work).
    parts = [f"{s['frames']} frames" if "frames" in s else
             f"{decoded} frames decoded" if decoded is not None else "? frames"]
    if s.get("model_fps"):
        # An oracle run streamed the input's ground truth: no model ran, so its rate is the oracle's.
        import tomllib
        try:
            predictor = tomllib.loads((Path(run_dir) / "job.toml").read_text())["model"]["predictor"]
        except (OSError, ValueError, KeyError):
            predictor = "model"
        parts.append(f"{'oracle' if predictor == 'oracle' else 'model'} {s['model_fps']} frames/s")
    if f.get("points"):
        parts.append(f"fused.ply {f['points']:,} points")
    if m.get("faces"):
        parts.append(f"mesh.ply {m['faces']:,} faces")
    t, r = summaries.get("track") or {}, summaries.get("refine") or {}
    if t.get("source"):
        parts.append("cameras tracked" if t["source"] == "odometry" else "cameras from the camera head")
    if r.get("skipped"):
        parts.append(f"refine skipped ({r['skipped']})")
    elif "loops_accepted" in r:
        parts.append(f"refine {r['loops_accepted']} of {r['candidates']} loops accepted")
    if e.get("reconstruction"):
        parts.append("metrics.json acc {acc:.4f} comp {comp:.4f} nc {nc:.3f}".format(**e["reconstruction"]))
    elif e.get("depth"):
        parts.append("metrics.json abs_rel {abs_rel:.4f}".format(**e["depth"]))
    click.echo(f"done: {run_dir} ({'; '.join(parts)})")


def print_plan(spec, root: str | None, *, force=(), until: str | None = None, calibrate_steps: int = 0,
                show_spec: bool = True, executor=None) -> None:
    from ghost_pipe.jobs.plan import format_plan, make_plan
    run_dir = run_root(root, spec) / spec.name
    click.echo(format_plan(make_plan(run_dir, spec, force=force, until=until, calibrate_steps=calibrate_steps,
                                     executor=executor), show_spec=show_spec))
