"""Job commands: run, submit, plan, worker, status, results, resume, cancel."""

from __future__ import annotations

from pathlib import Path

import click

from ghost_pipe.cli.common import (EXIT_FAILED, PartialBatch, backend_options, job_errors, log_line, print_plan,
                                   print_summary, root_option, run_root, slurm_options, slurm_overrides,
                                   spec_override_options, specs_from, start_stage_server, target_options)
from ghost_pipe.cli.group import main
from ghost_pipe.jobs.backends.registry import DEFAULT_BACKEND, RESUME_BACKENDS


@main.command("run")
@target_options
@root_option
@click.option("--force", "force", multiple=True, metavar="STAGE",
              help="Re-run this stage (and so the later ones) even if it is up to date. Repeatable.")
@click.option("--until", "until", default=None, metavar="STAGE", help="Stop after this stage.")
@click.option("--progress/--no-progress", default=None, help="tqdm bars [default: only on a terminal].")
@click.option("--dry-run", is_flag=True, help="Print the plan (`ghost-pipe plan`) and stop.")
@spec_override_options
@job_errors
def run_cmd(targets: tuple[str, ...], root: str | None, force: tuple[str, ...], until: str | None,
            progress: bool | None, dry_run: bool, **spec_options) -> None:
    """Run each JOB_FILE (TOML) or INPUT in the foreground: decode -> stream -> track -> refine -> fuse -> mesh ->
    evaluate. An INPUT (a video, an image folder, a dataset sequence, a folder of videos, a glob) needs no job
    file: its job is the defaults (or --job TEMPLATE.toml) with --set on top, named after the input.

    Stages already done with the same inputs and parameters are skipped; an interrupted stream resumes from
    its last snapshot. Outputs go to ROOT/<job name>/. With several jobs, one that fails does not stop the
    others; the command fails at the end if any did. --set model.predictor=oracle --set stream.policy=full
    streams an input's ground truth (a dataset sequence or a synthetic scene) in place of the model's outputs.
    """
    if not dry_run:
        start_stage_server()
    from ghost_pipe.jobs.queue import run_job
    from ghost_pipe.jobs.lock import JobLockedError
    from ghost_pipe.jobs.runner import JobFailed
    from ghost_pipe.jobs.spec import JobSpecError
    from ghost_pipe.stages.context import StageError
    specs = specs_from(targets, spec_options, root)
    if dry_run:
        for spec in specs:
            print_plan(spec, root, force=force, until=until)
        return
    if len(specs) == 1:
        run_dir, summaries = run_job(run_root(root, specs[0]), specs[0], show_progress=progress, log=log_line,
                                     force=force, until=until)
        print_summary(run_dir, summaries)
        return
    failed = []
    for i, spec in enumerate(specs, 1):
        log_line(f"job {i}/{len(specs)}: {spec.name} ({spec.input_path})")
        try:
            run_dir, summaries = run_job(run_root(root, spec), spec, show_progress=progress, log=log_line,
                                         force=force, until=until)
        except (JobFailed, StageError, JobSpecError, JobLockedError) as exc:
            # One job's bad input (a corrupt video of a folder), lock or failure does not stop the others.
            failed.append(spec.name)
            log_line(f"{spec.name}: failed: {exc}")
            continue
        print_summary(run_dir, summaries)
    if failed:
        message = f"{len(failed)} of {len(specs)} jobs failed: {', '.join(failed)} (`ghost-pipe status` says why)"
        raise (PartialBatch if len(failed) < len(specs) else click.ClickException)(message)


@main.command("submit")
@target_options
@root_option
@backend_options
@click.option("--dry-run", is_flag=True, help="Print the plan (`ghost-pipe plan`) and queue nothing.")
@spec_override_options
@slurm_options
@job_errors
def submit_cmd(targets: tuple[str, ...], root: str | None, backend: str, address: str | None, dry_run: bool,
               **spec_options) -> None:
    """Validate each JOB_FILE or INPUT (as `run` takes them: one job per video of a folder or glob) and queue
    it for `ghost-pipe worker` (of the same --backend). With --backend ray the cluster is first checked for the
    resources every stage asks for (a GPU for the stream stage); with --backend slurm each job is submitted
    with sbatch at once (its [slurm] settings, or the options here)."""
    from ghost_pipe.jobs.backends.registry import get_backend, make_executor
    from ghost_pipe.jobs.queue import submit
    slurm = slurm_overrides(spec_options)
    if slurm and "slurm" not in get_backend(backend).sections:
        raise click.UsageError("--partition, --account, --qos, --time-limit, --gpus, --cpus, --mem-gb and "
                               "--sbatch are for --backend slurm")
    spec_options["overrides"] = tuple(spec_options.get("overrides", ())) + slurm
    specs = specs_from(targets, spec_options, root)
    with make_executor(backend, address=address) as executor:
        if dry_run:
            for spec in specs:
                print_plan(spec, root, executor=executor)
            return
        run_dirs = [submit(run_root(root, spec), spec, executor=executor) for spec in specs]
    submitted = get_backend(backend).submitted
    for run_dir in run_dirs:
        if submitted is not None:        # handed to the backend's scheduler (sbatch): its job id and log
            click.echo(submitted(run_dir))
        else:
            click.echo(f"queued {run_dir.name} ({run_dir})"
                       + (f" for the {backend} backend" if backend != "local" else ""))


@main.command("plan")
@target_options
@root_option
@click.option("--force", "force", multiple=True, metavar="STAGE", help="As `run --force`.")
@click.option("--until", "until", default=None, metavar="STAGE", help="As `run --until`.")
@click.option("--calibrate", "calibrate_steps", type=click.IntRange(min=0), default=0, show_default=True,
              help="Model steps on the first frames to measure the ETA (loads the model: minutes for vggt-1b); "
                   "0: the step time recorded on this machine for this shape, else an estimate.")
@click.option("--spec/--no-spec", "show_spec", default=True, help="Print the resolved job.toml after the plan.")
@spec_override_options
@job_errors
def plan_cmd(targets: tuple[str, ...], root: str | None, force: tuple[str, ...], until: str | None,
             calibrate_steps: int, show_spec: bool, **spec_options) -> None:
    """What `run JOB_FILE|INPUT...` would do, without doing it: the stages that run or are kept and why (the
    parameters that changed, old -> new), frames to decode, per-layer KV budgets, predicted KV memory
    against the device's and the full cache's, disk to be written, and an ETA (the step time recorded on this
    machine for this shape, else an estimate; --calibrate measures)."""
    for spec in specs_from(targets, spec_options, root):
        print_plan(spec, root, force=force, until=until, calibrate_steps=calibrate_steps, show_spec=show_spec)


@main.command("worker")
@root_option
@click.option("--watch", is_flag=True, help="Keep polling for new jobs instead of exiting when the queue is empty.")
@click.option("--poll", "poll_s", type=click.FloatRange(min=0.1), default=10.0, show_default=True,
              help="Seconds between polls with --watch.")
@click.option("--max-jobs", type=click.IntRange(min=1), default=None, help="Exit after this many jobs.")
@click.option("--progress/--no-progress", default=None, help="tqdm bars [default: only on a terminal].")
@backend_options
@click.option("--parallel", type=click.IntRange(min=0), default=0,
              help="Jobs run at once (ray backend) [default: the cluster's GPU count; local: 1].")
@click.option("--max-retries", type=click.IntRange(min=0), default=3, show_default=True,
              help="Ray backend: times a task whose worker or node died is retried (the stream from its last snapshot).")
@job_errors
def worker_cmd(root: str | None, watch: bool, poll_s: float, max_jobs: int | None, progress: bool | None,
               backend: str, address: str | None, parallel: int, max_retries: int) -> None:
    """Run queued (and interrupted) jobs one after another. A failed job is marked failed with its error
    and the worker goes on to the next (overnight mode). With --backend ray this process is the driver: it
    runs the jobs queued for ray, each stage a Ray task (the stream stage holding one GPU)."""
    from ghost_pipe.jobs.backends.registry import get_backend, make_executor
    record = get_backend(backend)
    if record.runs_here:
        start_stage_server()
    from ghost_pipe.jobs.queue import run_worker, submit_waiting
    if not record.parallel and parallel > 1:
        raise click.UsageError("--parallel is for --backend ray; the local worker runs one job at a time")
    if record.submit_waiting is not None:
        # Its scheduler (Slurm) runs the jobs; the worker only hands it those that none of its jobs holds.
        import time
        with make_executor(backend, address=address) as executor:
            while True:
                count = submit_waiting(run_root(root), executor, log_line)
                if not watch:
                    break
                time.sleep(poll_s)
        click.echo(f"worker: {count} job{'s' if count != 1 else ''} submitted to {record.scheduler}")
        return
    options = {"max_retries": max_retries} if "max_retries" in record.options else {}
    with make_executor(backend, address=address, **options) as executor:
        counts = run_worker(run_root(root), watch=watch, poll_s=poll_s, log=log_line, show_progress=progress,
                            max_jobs=max_jobs, executor=executor, parallel=parallel or executor.default_parallel())
    click.echo(f"worker: {counts['done']} done, {counts['failed']} failed, {counts['cancelled']} cancelled")
    if counts["failed"]:
        # It went on past them (overnight mode), but a script that runs it must see that a job failed.
        raise SystemExit(EXIT_FAILED)


@main.command("status")
@click.argument("job", required=False)
@root_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@job_errors
def status_cmd(job: str | None, root: str | None, as_json: bool) -> None:
    """Show every job (or JOB): state, backend, stage, frames done / total, rate, ETA, retries, last error."""
    import json

    from ghost_pipe.jobs.queue import job_status, list_jobs, run_dir_of
    from ghost_pipe.jobs.results import hms
    root_path = run_root(root)
    rows = [job_status(run_dir_of(root_path, job))] if job else list_jobs(root_path)
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    if not rows:
        click.echo(f"no jobs under {root_path}")
        return
    click.echo(f"{'job':<24} {'state':<12} {'backend':<7} {'stage':<9} {'frames':>13} {'rate/s':>8} {'ETA':>9} "
               f"{'KV MiB':>9} {'snapshot':>12} {'retries':>7}  last error")
    for r in rows:
        frames = f"{r['frames_done'] or 0}/{r['frames_total']}" if r.get("frames_total") else "-"
        rate = f"{r['rate_fps']:.2f}" if r.get("rate_fps") else "-"
        kv = f"{r['kv_mib']:,.1f}" if r.get("kv_mib") is not None else "-"
        snapshot = f"{hms(r['snapshot_age_s'])} ago" if r.get("snapshot_age_s") is not None else "-"
        error = (r.get("error") or "").splitlines()[0][:80] if r.get("error") else ""
        click.echo(f"{r['job']:<24} {r['state']:<12} {r.get('backend') or 'local':<7} {r.get('stage') or '-':<9} "
                   f"{frames:>13} {rate:>8} {hms(r.get('eta_s')):>9} {kv:>9} {snapshot:>12} "
                   f"{r.get('retries') or 0:>7}  {error}")
    for r in rows:
        if r.get("slurm_job_id"):
            click.echo(f"{r['job']}: Slurm job {r['slurm_job_id']} {r.get('slurm_state') or '-'}"
                       + (f" on {r['node']}" if r.get("node") else "") + f"; log: {r.get('slurm_log')}")
    # Why each failed job failed, in full, and whether a worker will take it again.
    for r in rows:
        if r["state"] == "failed" and r.get("error"):
            again = " (a worker takes it once more)" if r.get("retry") else ""
            click.echo(f"\n{r['job']}: failed in {r.get('stage') or '-'}: {r['error']}{again}")


@main.command("results")
@click.argument("jobs", nargs=-1, metavar="[JOB...]")
@root_option
@click.option("--format", "fmt", type=click.Choice(["text", "csv", "parquet"]), default="text", show_default=True,
              help="text: a table for the terminal; csv and parquet: one row per job, every column.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=str), default=None,
              help="Write the table to this file [default: the terminal; parquet needs a file].")
@job_errors
def results_cmd(jobs: tuple[str, ...], root: str | None, fmt: str, out_path: str | None) -> None:
    """One row per job (every job under the root, or each JOB): state, frames, time, model frames/s, KV peak,
    the metrics where the input has ground truth (Acc and Comp in metres, depth AbsRel, ATE) and the output
    files. Parquet columns carry their meaning and unit as field metadata (`description`)."""
    from ghost_pipe.io.atomic import write_text_atomic
    from ghost_pipe.jobs.results import results, to_csv, to_parquet, to_text
    rows = results(run_root(root), jobs)
    if fmt == "parquet":
        if not out_path:
            raise click.UsageError("--format parquet writes a file: give --out FILE.parquet")
        to_parquet(rows, Path(out_path))
        click.echo(f"{len(rows)} job{'s' if len(rows) != 1 else ''} -> {out_path}")
        return
    text = to_csv(rows) if fmt == "csv" else (to_text(rows) if rows else f"no jobs under {run_root(root)}") + "\n"
    if out_path:
        write_text_atomic(Path(out_path), text)
        click.echo(f"{len(rows)} job{'s' if len(rows) != 1 else ''} -> {out_path}")
    else:
        click.echo(text, nl=False)


@main.command("resume")
@click.argument("job")
@root_option
@click.option("--progress/--no-progress", default=None, help="tqdm bars [default: only on a terminal].")
@click.option("--backend", type=click.Choice(RESUME_BACKENDS), default=DEFAULT_BACKEND, show_default=True,
              help="local: continue here, in the foreground; slurm: submit it to Slurm again (sbatch).")
@job_errors
def resume_cmd(job: str, root: str | None, progress: bool | None, backend: str) -> None:
    """Continue JOB (a name under the root, or a run folder) from where it stopped, with its job.toml."""
    from ghost_pipe.jobs.backends.registry import get_backend, make_executor
    record = get_backend(backend)
    if record.runs_here:
        start_stage_server()
    from ghost_pipe.jobs.queue import resubmit, resume_job, run_dir_of
    if record.resubmit is not None:      # back to the backend's scheduler (sbatch), not run here
        run_dir = run_dir_of(run_root(root), job)
        with make_executor(backend) as executor:
            job_id = resubmit(run_dir, executor)
        click.echo(f"submitted {run_dir.name} to {record.scheduler} again as job {job_id}; "
                   "it resumes from its last snapshot")
        return
    run_dir, summaries = resume_job(run_root(root), job, show_progress=progress, log=log_line)
    print_summary(run_dir, summaries)


@main.command("cancel")
@click.argument("job")
@root_option
@job_errors
def cancel_cmd(job: str, root: str | None) -> None:
    """Cancel JOB: a running job stops after its current frame (resume continues it); a queued one is dropped."""
    from ghost_pipe.jobs.queue import cancel
    click.echo(cancel(run_root(root), job))
