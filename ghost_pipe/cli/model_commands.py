"""The model: training the built-in demo model, the demo, fetching the official checkpoint."""

from __future__ import annotations

import click

from ghost_pipe.cli.common import job_errors, log_line, start_stage_server
from ghost_pipe.cli.group import main


@main.command("train-demo-model")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder: model.safetensors, model_card.{md,json}, checkpoints/, events.jsonl.")
@click.option("--preset", default="demo", show_default=True, help="Model size to train (demo: the built-in model).")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Schedule length in optimizer steps (default: fitted to --minutes from a measured step time).")
@click.option("--minutes", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Time budget of this session; when spent, training stops after a checkpoint (--resume goes on).")
@click.option("--frames", type=click.IntRange(min=2), default=8, show_default=True, help="Frames per training clip.")
@click.option("--height", type=click.IntRange(min=1), default=98, show_default=True, help="Clip height (multiple of the preset's patch size).")
@click.option("--width", type=click.IntRange(min=1), default=126, show_default=True, help="Clip width (multiple of the preset's patch size).")
@click.option("--batch", type=click.IntRange(min=1), default=1, show_default=True, help="Clips per optimizer step.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=3e-4, show_default=True,
              help="Peak learning rate (AdamW, warmup then cosine).")
@click.option("--seed", type=int, default=0, show_default=True, help="Fixes the initialisation and the training clips.")
@click.option("--pool-size", type=click.IntRange(min=0), default=0, show_default=True,
              help="Clips rendered once into a pool and drawn from (0: a fresh clip every step).")
@click.option("--pool-dir", type=click.Path(file_okay=False), default=None,
              help="Where the clip pool is kept [OUT/pool]; runs with the same seed and size can share one.")
@click.option("--layer-scale", type=click.FloatRange(min=0, min_open=True), default=0.01, show_default=True,
              help="LayerScale initial value (1.0 learns faster on the shallow demo stacks).")
@click.option("--ramp-steps", type=click.IntRange(min=0), default=0, show_default=True,
              help="Steps over which the camera and point losses ramp in (depth first); 0: all from the start.")
@click.option("--init-weights", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Start from these weights (model.safetensors of an earlier run of the same preset).")
@click.option("--stride-max", type=click.IntRange(min=1), default=8, show_default=True,
              help="Largest frame stride of a training clip (camera motion per frame; drawn from 1..N).")
@click.option("--camera-weight", type=click.FloatRange(min=0), default=1.0, show_default=True,
              help="Weight of the camera loss against depth and points (VGGT: 1).")
@click.option("--context-frames", type=click.IntRange(min=0), default=0, show_default=True,
              help="Each frame attends to the first frame and the newest N frames, as a bounded cache holds "
                   "them on a long video (the recent policy at N+1 frames a layer); 0: every earlier frame.")
@click.option("--supersample", type=click.IntRange(min=1), default=1, show_default=True,
              help="Render the clips' images at N times their size and bring them down as decode does "
                   "(Lanczos, 8-bit), as the demo's frames are; 1: direct renders.")
@click.option("--chunk-frames", type=click.IntRange(min=0), default=0, show_default=True,
              help="With --context-frames: run each clip through the model N frames at a time, the carried "
                   "cache detached between chunks (truncated gradients; memory bounded by the chunk, so clips "
                   "as long as a streamed video fit); 0: the clip in one pass.")
@click.option("--eval-every", type=click.IntRange(min=0), default=0, show_default=True,
              help="Held-out metrics every N steps into events.jsonl (the learning curve); 0: only at the end.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its latest valid checkpoint, with its recipe.")
@click.option("--export", "export_only", is_flag=True,
              help="Write --out/model.safetensors from its latest checkpoint and stop (no training, no card).")
@click.option("--checkpoint-minutes", type=click.FloatRange(min=0), default=5.0, show_default=True,
              help="Minutes between checkpoints (0: after every step); one is always written at the end.")
@click.option("--eval-clips", type=click.IntRange(min=0), default=8, show_default=True,
              help="Held-out synthetic clips measured at the end (0: none).")
@click.option("--device", default=None, help="cuda, mps or cpu (default: the first of them this machine has).")
@click.pass_context
def train_demo_model_cmd(ctx: click.Context, out_dir: str, preset: str, steps: int | None, minutes: float | None,
                         frames: int, height: int, width: int, batch: int, lr: float, seed: int, pool_size: int,
                         pool_dir: str | None, layer_scale: float, ramp_steps: int, init_weights: str,
                         stride_max: int, camera_weight: float, context_frames: int, supersample: int,
                         chunk_frames: int, eval_every: int, resume: bool, export_only: bool,
                         checkpoint_minutes: float, eval_clips: int, device: str | None) -> None:
    """Train a small model (the demo preset by default) on synthetic clips, rendered on the fly or from a
    pre-rendered pool, from scratch or from --init-weights; write its weights and a model card with held-out
    metrics against the trivial baselines."""
    from click.core import ParameterSource

    from ghost_pipe.training import TrainConfig, TrainConfigError, TrainingError, train
    if export_only:
        from ghost_pipe.training.loop import export_latest_weights
        try:
            step, path = export_latest_weights(out_dir)
        except TrainingError as exc:
            raise click.ClickException(str(exc)) from None
        click.echo(f"wrote {path} from the checkpoint at step {step}")
        return

    recipe = {"preset": preset, "steps": steps, "frames": frames, "height": height, "width": width, "batch": batch,
              "lr": lr, "seed": seed, "pool_size": pool_size, "layer_scale": layer_scale, "ramp_steps": ramp_steps,
              "init_weights": init_weights or "", "stride_range": (1, stride_max), "camera_weight": camera_weight,
              "context_frames": context_frames, "supersample": supersample, "chunk_frames": chunk_frames}
    param_of = {"stride_range": "stride_max"}          # recipe keys whose option has another name
    explicit = {k: v for k, v in recipe.items()
                if ctx.get_parameter_source(param_of.get(k, k)) is not ParameterSource.DEFAULT}
    if not resume and steps is None and minutes is None:
        raise click.UsageError("give --steps N, --minutes M, or both")
    try:
        result = train(out_dir, None if resume else TrainConfig(**recipe), resume=resume, explicit=explicit,
                       minutes=minutes, checkpoint_minutes=checkpoint_minutes, device=device, eval_clips=eval_clips,
                       pool_dir=pool_dir, eval_every=eval_every)
    except TrainConfigError as exc:
        raise click.UsageError(str(exc)) from exc
    except TrainingError as exc:
        raise click.ClickException(str(exc)) from exc
    cfg = result.config
    click.echo(f"trained {result.steps_done}/{cfg.steps} steps ({result.stop_reason}) in "
               f"{result.wall_time_s / 60:.1f} min: preset {cfg.preset}, {cfg.frames} frames at {cfg.width}x{cfg.height}")
    model, baseline = result.held_out["model"], result.held_out["baseline"]
    if model:
        click.echo(f"held-out ({result.held_out['clips']} clips): depth AbsRel {model['abs_rel']:.3f} vs "
                   f"{baseline['abs_rel']:.3f} (mean depth map); rotation error {model['rotation_deg_all_pairs']:.2f} "
                   f"vs {baseline['rotation_deg_all_pairs']:.2f} deg (identity)")
    click.echo(f"weights {result.weights}; model card {result.card_md}")
    if not result.complete:
        click.echo(f"schedule not finished: continue with  ghost-pipe train-demo-model --out {out_dir} --resume")


@main.command("demo")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=str), default="outputs/demo",
              show_default=True, help="Folder for the scene, the job file and the run folder.")
@click.option("--frames", type=click.IntRange(min=2), default=240, show_default=True, help="Frames to render and stream.")
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False, path_type=str), default=None,
              help="The official checkpoints.pth: runs the full-size model (use with --video).")
@click.option("--video", type=click.Path(exists=True, dir_okay=False, path_type=str), default=None,
              help="A real video instead of the synthetic room (no ground truth, so no metrics).")
@click.option("--width", type=int, default=None, help="Model input width (multiple of 14) [126 on the built-in demo model, 518 with --checkpoint].")
@click.option("--progress/--no-progress", default=None, help="tqdm bars [default: only on a terminal].")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a setting of the demo's job (e.g. --set stream.policy=recent); repeatable.")
@job_errors
def demo_cmd(out_dir: str, frames: int, checkpoint: str | None, video: str | None, width: int | None,
             progress: bool | None, overrides: tuple[str, ...]) -> None:
    """The whole pipeline on a synthetic room with ground truth: scene -> decode -> stream (GHOST) -> fuse ->
    mesh -> evaluate, then a summary. No downloads, no GPU; one to two minutes on two cores (the README's
    figures). --set model.predictor=oracle --set stream.policy=full runs the scene's ground truth through the
    same stages instead of the model: a check of the stages after it."""
    start_stage_server()
    from ghost_pipe.experiments.demo import run_demo

    if width is not None and width % 14:
        raise click.UsageError(f"--width {width} is not a multiple of 14")
    if checkpoint and not video:
        click.echo("note: --checkpoint without --video runs the official model on the synthetic room", err=True)
    result = run_demo(out_dir, frames=frames, checkpoint=checkpoint, video=video, width=width,
                      show_progress=progress, log=log_line, overrides=overrides)
    click.echo("")
    for line in result.lines:
        click.echo(line)


@main.command("fetch-checkpoint")
@click.argument("name", default="streamvggt", metavar="[streamvggt|vggt-1b|hf://OWNER/REPO/FILE]")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Put the file in this folder [default: the Hugging Face cache, where hf:// names find it].")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="The Hugging Face cache [default: HF_HUB_CACHE, or HF_HOME/hub, or ~/.cache/huggingface/hub].")
@click.option("--offline", is_flag=True, help="Never touch the network: check the file already in the cache "
              "(also with HF_HUB_OFFLINE=1).")
@click.option("--preset", type=click.Choice(["vggt-1b", "demo", "small", "tiny"]), default="vggt-1b", show_default=True,
              help="The architecture the file is loaded into once, strictly, to confirm it.")
@click.option("--no-load", is_flag=True, help="Check size and SHA-256 only, skip the strict load (~5 GB of RAM).")
@click.option("--from", "from_file", type=click.Path(dir_okay=False, path_type=str), default=None,
              help="A file downloaded by hand: check it and copy it to --out [default: the ghost-pipe user cache's "
                   "checkpoints/OWNER--REPO/]; no network.")
@click.option("--sha256", "sha256", default=None, metavar="HEX",
              help="With --from: the SHA-256 the Hub's file page shows; a file that differs is refused.")
def fetch_checkpoint_cmd(name: str, out_dir: str | None, cache_dir: str | None, offline: bool, preset: str,
                         no_load: bool, from_file: str | None, sha256: str | None) -> None:
    """Download the official StreamVGGT checkpoint (or VGGT-1B) from the Hugging Face Hub, check its size and
    SHA-256, load it once strictly; prints the path and the `[model] checkpoint` line for a job file. Without
    a network: download it by hand and pass it with --from (and --sha256)."""
    from ghost_pipe.model import CheckpointError, load_streamvggt
    from ghost_pipe.io.hub import HubError, fetch, parse_ref, place
    try:
        ref = parse_ref(name)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    if sha256 and not from_file:
        raise click.UsageError("--sha256 checks a file given with --from")
    try:
        if from_file:
            fetched = place(ref, from_file, out_dir=out_dir, expected_sha256=sha256)
        else:
            fetched = fetch(ref, cache_dir=cache_dir, out_dir=out_dir, offline=offline)
    except HubError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{ref.uri}: {fetched.path}")
    click.echo(f"  {fetched.size:,} bytes, SHA-256 {fetched.sha256} (checked against {fetched.checked_against})")
    if not no_load:
        try:
            model = load_streamvggt(fetched.path, preset=preset)
        except CheckpointError as exc:
            raise click.ClickException(f"{fetched.path}: does not load as preset {preset}: {exc}") from None
        count = sum(p.numel() for p in model.parameters())
        del model
        click.echo(f"  loaded strictly as preset {preset}: {count:,} parameters, every key and shape as expected")
    line = f'checkpoint = "{ref.uri}"' if out_dir is None and not from_file else f'checkpoint = "{fetched.path}"'
    click.echo(f"job file, [model]:  {line}")
