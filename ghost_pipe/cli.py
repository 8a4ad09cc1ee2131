"""The ghost-pipe command line: thin wrappers that parse, call and print.

Expected problems (bad input files, bad configuration) are raised as `click.UsageError` /
`click.ClickException` with a one-line message; click turns them into exit code 2 / 1 without a traceback.
"""

from __future__ import annotations

import click


@click.group()
@click.version_option(package_name="ghost-pipe")
def main() -> None:
    """Reconstruct 3D scenes from long videos with StreamVGGT and a bounded (GHOST) KV cache."""


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


@main.command("stream")
@click.argument("images", type=click.Path(exists=True, file_okay=False, path_type=str))
@click.option("--preset", default="small", show_default=True, help="Model size: vggt-1b, small, tiny.")
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Official checkpoints.pth / model.pt / .safetensors; omitted: fixed random weights.")
@click.option("--device", default=None, help="cuda, mps or cpu (default: the best available).")
@click.option("--max-frames", type=int, default=None, help="Stop after this many frames.")
def stream_cmd(images: str, preset: str, checkpoint: str | None, device: str | None, max_frames: int | None) -> None:
    """Stream an image folder through StreamVGGT one frame at a time and print what each step did."""
    import time
    from pathlib import Path

    import torch
    from tqdm import tqdm

    from ghost_pipe.model import CheckpointError, get_config, load_streamvggt
    from ghost_pipe.model.preprocess import load_and_preprocess_images

    try:
        get_config(preset)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    paths = sorted(p for p in Path(images).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:max_frames]
    if not paths:
        raise click.UsageError(f"{images}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    device = device or ("cuda" if torch.cuda.is_available() else "mps" if torch.backends.mps.is_available() else "cpu")
    try:
        model = load_streamvggt(checkpoint, preset=preset, device=device)
    except CheckpointError as exc:
        raise click.ClickException(str(exc)) from exc
    if checkpoint is None:
        click.echo(f"model: preset {preset} with FIXED RANDOM weights (no checkpoint): the geometry means nothing; "
                   "this only shows the machinery.")
    state = model.new_state()
    start = time.perf_counter()
    rows = []
    for path in tqdm(paths, desc="stream", unit="frame", disable=None):
        try:
            image = load_and_preprocess_images([path])[0]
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
def profile_layers_cmd(inputs, out_path, preset, checkpoint, total_budget, tau, max_frames, width, device) -> None:
    """Measure each global layer's input/output cosine similarity over image folders or videos (no eviction)
    and write a layer profile for `allocation = PATH` budgets."""
    import json
    from pathlib import Path

    import torch
    from tqdm import tqdm

    from ghost_pipe.cache.profiling import profile_layers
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

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        model = load_streamvggt(checkpoint, preset=preset, device=device)
    except (CheckpointError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    with tqdm(desc="profile", unit="frame", disable=None) as bar:
        try:
            profile = profile_layers(model, (frames_of(p) for p in inputs), total_budget, tau, progress=bar.update)
        except ValueError as exc:
            raise click.ClickException(str(exc)) from exc
    profile["preset"] = preset
    profile["checkpoint"] = checkpoint
    profile["inputs"] = list(inputs)
    Path(out_path).write_text(json.dumps(profile, indent=2))
    click.echo(f"profiled {profile['frames_profiled']} frames; wrote {out_path}")
    for l, (rho, b) in enumerate(zip(profile["cos_sim_per_layer"], profile["budgets_per_layer"])):
        click.echo(f"  layer {l:2d}  rho {rho:.4f}  budget {b}")
