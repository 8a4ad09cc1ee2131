"""Developer tools: the bare model on a folder (`stream`), the layer profile (`profile-layers`), a synthetic scene
(`make-scene`)."""

from __future__ import annotations


import click

from ghost_pipe.cli.group import main


@main.command("stream")
@click.argument("images", type=click.Path(exists=True, file_okay=False, path_type=str))
@click.option("--preset", default="small", show_default=True, help="Model size: vggt-1b, demo, small, tiny.")
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Official checkpoints.pth / model.pt / .safetensors; omitted: the built-in weights of the demo "
                   "preset, fixed random weights for the others.")
@click.option("--width", type=click.IntRange(min=14), default=None,
              help="Model input width (multiple of 14) [126 for the demo preset, its training size; else 518].")
@click.option("--device", default=None, help="cuda, mps or cpu (default: the best available).")
@click.option("--max-frames", type=int, default=None, help="Stop after this many frames.")
def stream_cmd(images: str, preset: str, checkpoint: str | None, width: int | None, device: str | None,
               max_frames: int | None) -> None:
    """Stream an image folder through StreamVGGT one frame at a time and print what each step did (the bare
    model, full cache, no job: `ghost-pipe run FOLDER` runs the pipeline)."""
    import time
    from pathlib import Path

    from tqdm import tqdm

    from ghost_pipe.jobs.model_settings import CHECKPOINT_WIDTH, CPU_WIDTH
    from ghost_pipe.model import CheckpointError, get_config, load_streamvggt
    from ghost_pipe.model.builtin import builtin_weights, describe_weights
    from ghost_pipe.model.preprocess import load_and_preprocess_images

    try:
        get_config(preset)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    if width is not None and width % 14:
        raise click.UsageError(f"--width {width} is not a multiple of 14")
    width = width or (CPU_WIDTH if preset == "demo" and checkpoint is None else CHECKPOINT_WIDTH)
    from ghost_pipe.datasets.image_io import IMAGE_SUFFIXES
    paths = sorted(p for p in Path(images).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:max_frames]
    if not paths:
        raise click.UsageError(f"{images}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    from ghost_pipe.model.device import resolve_device
    device = resolve_device(device or "auto")
    weights = checkpoint or builtin_weights(preset)
    try:
        model = load_streamvggt(weights, preset=preset, device=device)
    except CheckpointError as exc:
        raise click.ClickException(str(exc)) from exc
    described, trained = describe_weights(preset, checkpoint)
    click.echo(f"model: preset {preset}, {described}" + ("" if trained else
               "; the geometry means nothing, this only shows the machinery"))
    state = model.new_state()
    start = time.perf_counter()
    rows = []
    for path in tqdm(paths, desc="stream", unit="frame", disable=None):
        try:
            image = load_and_preprocess_images([path], target=width)[0]
        except ValueError as exc:
            raise click.ClickException(str(exc)) from exc
        t0 = time.perf_counter()
        out = model.step(image, state)
        rows.append((path.name, time.perf_counter() - t0, state.kv_bytes(), out.depth.median().item(),
                     out.extrinsic[:, 3].norm().item()))
    total = time.perf_counter() - start
    click.echo(f"{'frame':>14} {'step s':>8} {'KV MiB':>9} {'med depth':>10} {'|t|':>8}")
    for name, dt, kv, med, tn in rows:
        click.echo(f"{name:>14} {dt:8.2f} {kv / 2**20:9.1f} {med:10.3f} {tn:8.3f}")
    click.echo(f"{len(rows)} frames at {image.shape[2]}x{image.shape[1]} in {total:.1f} s "
               f"({len(rows) / total:.2f} frames/s); KV cache {state.kv_bytes() / 2**20:.1f} MiB")


@main.command("profile-layers")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True, path_type=str))
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), help="Profile JSON to write.")
@click.option("--preset", default="vggt-1b", show_default=True)
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False), default=None)
@click.option("--total-budget", type=int, default=1_200_000, show_default=True, help="Tokens over all layers.")
@click.option("--tau", type=float, default=0.5, show_default=True, help="Softmax temperature.")
@click.option("--max-frames", type=int, default=64, show_default=True, help="Frames per sequence.")
@click.option("--width", type=int, default=518, show_default=True, help="Model input width (multiple of 14).")
@click.option("--device", default=None)
@click.option("--policy", default="full", show_default=True,
              help="Stream under this policy at --total-budget while measuring (the GHOST authors profiled "
                   "under ghost-reference); full: no eviction.")
@click.option("--cosine", type=click.Choice(["token", "channel"]), default="token", show_default=True,
              help="token: per token over channels (GHOST.md); channel: per channel along the tokens, as the "
                   "authors' profiler.")
def profile_layers_cmd(inputs, out_path, preset, checkpoint, total_budget, tau, max_frames, width, device,
                       policy, cosine) -> None:
    """Measure each global layer's input/output cosine similarity over image folders or videos (no eviction
    unless --policy) and write a layer profile for `allocation = PATH` budgets."""
    import json
    from pathlib import Path

    from tqdm import tqdm

    from ghost_pipe.eviction.profiling import profile_layers
    from ghost_pipe.model import CheckpointError, load_streamvggt
    from ghost_pipe.model.preprocess import preprocess_image

    if width % 14:
        raise click.UsageError(f"--width {width} is not a multiple of 14")

    def frames_of(path: str):
        p = Path(path)
        if p.is_dir():
            from ghost_pipe.datasets.image_folder import ImageFolder
            source = ImageFolder(p, max_frames=max_frames)
        else:
            from ghost_pipe.datasets.video import VideoFile
            source = VideoFile(p, max_frames=max_frames)
        for frame in source:
            yield preprocess_image(frame.rgb, target=width)

    from ghost_pipe.model.device import resolve_device
    device = resolve_device(device or "auto")
    try:
        model = load_streamvggt(checkpoint, preset=preset, device=device)
    except (CheckpointError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    with tqdm(desc="profile", unit="frame", disable=None) as bar:
        try:
            profile = profile_layers(model, (frames_of(p) for p in inputs), total_budget, tau, progress=bar.update,
                                     policy=policy, cosine=cosine)
        except ValueError as exc:
            raise click.ClickException(str(exc)) from exc
    profile["preset"] = preset
    profile["checkpoint"] = checkpoint
    profile["inputs"] = list(inputs)
    Path(out_path).write_text(json.dumps(profile, indent=2))
    click.echo(f"profiled {profile['frames_profiled']} frames; wrote {out_path}")
    for l, (rho, b) in enumerate(zip(profile["cos_sim_per_layer"], profile["budgets_per_layer"])):
        click.echo(f"  layer {l:2d}  rho {rho:.4f}  budget {b}")


@main.command("make-scene")
@click.option("--frames", type=click.IntRange(min=1), required=True, help="Number of frames to render.")
@click.option("--seed", type=int, default=0, show_default=True, help="Fixes the room, objects and camera path.")
@click.option("--width", type=click.IntRange(min=8), default=640, show_default=True, help="Image width.")
@click.option("--height", type=click.IntRange(min=8), default=480, show_default=True, help="Image height.")
@click.option("--video/--no-video", default=False, show_default=True, help="Also write video.mp4 (mp4v).")
@click.option("--gt-stride", type=click.IntRange(min=1), default=8, show_default=True,
              help="GT cloud: keep every Nth pixel row and column of every frame (1 = all pixels).")
@click.option("--device", default="cpu", show_default=True, help="Torch device to ray-cast on.")
@click.option("--hfov", type=click.FloatRange(min=1.0, max=179.0), default=None,
              help="Horizontal field of view, degrees [7-Scenes' Kinect: 62.7].")
@click.option("--path", "path", type=click.Choice(["circle", "figure8"]), default="circle", show_default=True,
              help="Camera path: circle (the room's middle, looking ahead at the walls) or figure8 (through the "
                   "whole room, the gaze turning on its own period: every place passed again and again, seen "
                   "from other directions; for long runs and loop closure).")
@click.argument("out", type=click.Path(file_okay=False))
def make_scene_cmd(frames: int, seed: int, width: int, height: int, video: bool, gt_stride: int, device: str,
                   hfov: float | None, path: str, out: str) -> None:
    """Render a synthetic room with exact GT (RGB, depth, poses, intrinsics, GT cloud) into OUT/ in the
    7-Scenes layout, so that it reads back as a 7-Scenes scene."""
    import time

    from tqdm import tqdm

    from ghost_pipe.datasets.synthetic import write_scene

    import math
    focal = None if hfov is None else width / 2.0 / math.tan(math.radians(hfov) / 2.0)
    start = time.perf_counter()
    with tqdm(total=frames, desc="make-scene", unit="frame", disable=None) as bar:
        try:
            written = write_scene(out, frames, seed=seed, width=width, height=height, video=video,
                                  gt_stride=gt_stride, device=device, on_frame=lambda _: bar.update(),
                                  focal=focal, path=path)
        except (FileExistsError, OSError, ValueError, RuntimeError) as exc:
            raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {written.num_frames} frames ({width}x{height}, seed {seed}) to {written.sequence_dir} "
               f"in 7-Scenes layout; GT cloud {written.gt_points:,} points"
               + (f"; video {written.video}" if written.video else "")
               + f" ({time.perf_counter() - start:.1f} s)")
