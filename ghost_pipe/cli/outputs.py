"""What a finished run gives: export, the Parquet schema reference, the viewer and the report."""

from __future__ import annotations

import click

from ghost_pipe.cli.common import job_errors, log_line, root_option, run_root
from ghost_pipe.cli.group import main
from ghost_pipe.stages.export_formats import (EXPORT_FORMATS, FORMAT_NAMES, MAX_FACES, MAX_POINTS, RESOLUTIONS,
                                              formats_help)
from ghost_pipe.stages.export_formats import REGISTRY as EXPORT_REGISTRY


@main.command("schema")
@click.argument("table", required=False)
@click.option("--format", "fmt", type=click.Choice(["text", "markdown"]), default="text", show_default=True,
              help="text: for the terminal; markdown: tables as in the README.")
def schema_cmd(table: str | None, fmt: str) -> None:
    """Every Parquet table the pipeline writes (or TABLE, a name it lists): its path in the run folder, what a
    row is, and each column's type and description, the text each file carries as field metadata."""
    # Imported here: pyarrow is not worth loading for every command.
    from ghost_pipe.io.parquet_schemas import TABLES, describe_tables, get_table
    try:
        tables = (get_table(table),) if table else TABLES
    except KeyError as exc:
        raise click.UsageError(exc.args[0]) from None
    click.echo(describe_tables(tables, fmt), nl=False)


@main.command("export")
@click.argument("job")
@click.option("--format", "fmt", type=click.Choice(FORMAT_NAMES), required=True, help=formats_help())
@click.option("--max-points", type=click.IntRange(min=1), default=MAX_POINTS, show_default=True,
              help="colmap: points3D is the fused cloud voxel-downsampled to at most this many points.")
@click.option("--max-faces", type=click.IntRange(min=1), default=MAX_FACES, show_default=True,
              help="glb: the mesh decimated to at most this many triangles.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Output folder [default: <run>/export/<format>].")
@click.option("--skip-bad-frames", is_flag=True,
              help="Leave out the frames whose camera is unusable (listed in skipped_frames.txt) instead of "
                   "refusing the export.")
@click.option("--resolution", type=click.Choice(RESOLUTIONS), default=None,
              help="colmap, nerfstudio: the images and cameras at the SOURCE resolution (the input's own frames "
                   "under their own names; the default) or the MODEL's (the decoded frames the model saw).")
@root_option
@job_errors
def export_cmd(job: str, fmt: str, max_points: int, max_faces: int, out_dir: str | None, root: str | None,
               skip_bad_frames: bool, resolution: str | None) -> None:
    """Export a finished JOB (a job name under the root, or a run folder) for other tools, into
    <run>/export/<format>/ or --out. Frames whose camera is unusable (non-finite, or a field of
    view no lens has) refuse the export, each named with its reason; --skip-bad-frames leaves them out."""
    from ghost_pipe.jobs.queue import run_dir_of
    from ghost_pipe.stages.camera_check import describe_frames
    from ghost_pipe.stages.export import SKIPPED_FILE, run_export
    if resolution is not None and resolution not in EXPORT_FORMATS[fmt].resolutions:
        takes = ", ".join(f.name for f in EXPORT_REGISTRY if f.resolutions)
        raise click.UsageError(f"--resolution chooses the images' and cameras' resolution of {takes}; {fmt} "
                               "has none to choose")
    out, skipped, written = run_export(run_dir_of(run_root(root), job), fmt, out_dir, max_points=max_points,
                                       max_faces=max_faces, skip_bad_frames=skip_bad_frames, resolution=resolution)
    click.echo(f"exported {job} as {fmt} to {out}")
    if skipped:
        first = min(skipped)
        log_line(f"warning: {len(skipped)} of {len(skipped) + written} frames left out, their cameras unusable: "
             f"{describe_frames(list(skipped))} (frame {first}: {skipped[first]}); list: {out / SKIPPED_FILE}")


@main.command("view")
@click.argument("job")
@root_option
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to serve on (0.0.0.0: every interface).")
@click.option("--port", type=click.IntRange(1, 65535), default=8080, show_default=True)
@click.option("--max-points", type=click.IntRange(min=1), default=300_000, show_default=True,
              help="Points of the fused cloud sent to the browser (a random subset past this).")
@click.option("--max-frustums", type=click.IntRange(min=1), default=400, show_default=True,
              help="Camera frustums drawn (evenly spaced frames past this).")
@job_errors
def view_cmd(job: str, root: str | None, host: str, port: int, max_points: int, max_frustums: int) -> None:
    """Look at JOB's run in a browser (viser): the fused cloud, the mesh (a toggle), the cameras coloured by
    time, each frame's image and depth (with its colour bar) by frame number, and which frames each layer
    holds at each chunk end. Prints the URL once the scene is served; serves until Ctrl-C. Needs the [view]
    extra: pip install 'ghost-pipe[view]'."""
    import time

    from ghost_pipe.jobs.queue import run_dir_of
    from ghost_pipe.report.viewer import build_scene
    scene = build_scene(run_dir_of(run_root(root), job), host=host, port=port, max_points=max_points,
                        max_frustums=max_frustums, log=click.echo)
    shown = "localhost" if host in ("127.0.0.1", "0.0.0.0") else host
    click.echo(f"viewer ready: http://{shown}:{scene.server.get_port()}  ({scene.cloud_points:,} points, "
               f"{len(scene.frustums)} cameras{f', mesh {scene.mesh_faces:,} faces' if scene.mesh_faces else ''})"
               # The server holds the whole scene now; a browser still has to receive and draw it.
               f"; a browser draws it {_draw_time(scene.cloud_points)} after it connects; Ctrl-C stops it")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        scene.server.stop()


def _draw_time(points: int) -> str:
    """What to expect after connecting: the default 300,000 points took about 15 s to appear in Chromium on two
    cores (issue 42's measurement), roughly in proportion to the points."""
    seconds = 15 * points / 300_000
    return "within seconds" if seconds < 3 else f"in about {round(seconds)} s"


@main.command("report")
@click.argument("job")
@root_option
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Output folder [default: <run>/report].")
@click.option("--progress/--no-progress", default=None, help="tqdm bar [default: only on a terminal].")
@job_errors
def report_cmd(job: str, root: str | None, out_dir: str | None, progress: bool | None) -> None:
    """Draw JOB's run report (a name under the root, or a run folder): PNG figures and one offline index.html
    (KV memory and retained positions per layer, retention map, token importance, trajectory, depth, metrics,
    parameters). Works on a running job too: it draws the chunks written so far."""
    from ghost_pipe.jobs.queue import run_dir_of
    from ghost_pipe.report import write_report
    result = write_report(run_dir_of(run_root(root), job), out_dir, show_progress=progress)
    for problem in result.failed:
        log_line(f"warning: figure {problem}")
    for note in result.skipped:
        log_line(f"note: not drawn: {note}")
    click.echo(f"report: {result.index} ({len(result.figures)} figures)")
