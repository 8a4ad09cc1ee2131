"""Evaluation and benchmarks: eval, bench."""

from __future__ import annotations


import click

from ghost_pipe.cli.common import job_errors, log_line, start_stage_server
from ghost_pipe.cli.group import main


@main.command("eval")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=str))
@click.option("--dataset", type=click.Choice(["7scenes", "nrgbd", "bonn", "long3d"]), default=None,
              help="Dataset kind of the ground truth [default: the run's input kind].")
@click.option("--root", "data_root", type=click.Path(file_okay=False, path_type=str), default=None,
              help="The dataset's root folder (with --sequence) [default: the run's own input].")
@click.option("--sequence", default=None, help="Sequence folder under --root, e.g. chess/seq-03 (7-Scenes).")
@click.option("--progress/--no-progress", default=None, help="tqdm bars [default: only on a terminal].")
@job_errors
def eval_cmd(run_dir: str, dataset: str | None, data_root: str | None, sequence: str | None,
             progress: bool | None) -> None:
    """Evaluate the finished run RUN_DIR against a sequence's ground truth (by default its own input, as
    job.toml names it); print the metrics and write RUN_DIR/metrics.json."""
    from pathlib import Path

    from ghost_pipe.experiments.evaluation import evaluate_run, metrics_lines, summary_line
    metrics = evaluate_run(run_dir, dataset, data_root, sequence, show_progress=progress)
    click.echo(summary_line(metrics))
    for line in metrics_lines(metrics):
        click.echo(line)
    if str(metrics.get("weights", "")).startswith("fixed random weights"):
        click.echo("note: fixed random weights (no checkpoint): the numbers only exercise the machinery")
    click.echo(f"wrote {Path(run_dir) / 'metrics.json'}")


@main.command("bench")
@click.argument("matrix_file", type=click.Path(dir_okay=False, path_type=str))
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Bench folder: a run folder per cell, results.md, results.parquet "
                   "[default: $GHOST_PIPE_ROOT or ./outputs, then bench/<name>].")
@click.option("--dry-run", is_flag=True, help="List the cells the matrix expands to, run nothing.")
@click.option("--progress/--no-progress", default=None, help="tqdm bars [default: only on a terminal].")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a setting of the matrix file (e.g. --set decode.max_frames=100); repeatable.")
@job_errors
def bench_cmd(matrix_file: str, out_dir: str | None, dry_run: bool, progress: bool | None,
              overrides: tuple[str, ...]) -> None:
    """Run MATRIX_FILE's policies x budgets x sequences (one job per cell; cells already done are skipped)
    and write a results table laid out like the paper's: Acc / Comp / NC, KV GiB, frames/s."""
    if not dry_run:
        start_stage_server()
    from ghost_pipe.experiments.bench_matrix import default_out, load_matrix
    from ghost_pipe.experiments.bench_results import mean_table
    from ghost_pipe.experiments.bench_run import describe, run_bench

    matrix = load_matrix(matrix_file, overrides)
    if dry_run:
        for line in describe(matrix):
            click.echo(line)
        click.echo(f"out: {out_dir or default_out(matrix)}")
        return
    result = run_bench(matrix, out_dir, show_progress=progress, log=log_line)
    for line in mean_table(matrix, result.rows):
        click.echo(line)
    click.echo(f"wrote {result.markdown} and {result.parquet} ({len(matrix.cells)} cells: "
               f"{sum(s == 'done' for s in result.status.values())} run, "
               f"{sum(s == 'cached' for s in result.status.values())} up to date, {len(result.failed)} failed)")
    if result.failed:
        raise click.ClickException(f"{len(result.failed)} of {len(matrix.cells)} cells failed: "
                                   + "; ".join(f"{c}: {result.errors[c]}" for c in result.failed[:3]))
