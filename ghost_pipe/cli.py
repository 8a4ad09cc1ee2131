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
