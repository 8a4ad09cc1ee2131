"""The training recipe (issue 6): losses in closed form, clip ground truth, a loss that falls, weights that load
and stream, and a resumed run that is bit-identical to an uninterrupted one."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from ghost_pipe.cli import main
from ghost_pipe.io.events import read_events
from ghost_pipe.model import load_streamvggt
from ghost_pipe.model.pose_encoding import pose_encoding_to_extri_intri, quat_to_rotation, rotation_to_quat
from ghost_pipe.training import LossWeights, TrainConfig, TrainingError, clip_loss, train
from ghost_pipe.training.checkpointing import CHECKPOINT_DIR
from ghost_pipe.training.data import (
    HELD_OUT_SEED_BASE,
    TRAIN_SEED_LOW,
    held_out_clip_spec,
    render_training_clip,
    train_clip_spec,
)
from ghost_pipe.training.evaluation import median_scaled_depth_errors, relative_rotation_errors
from ghost_pipe.training.loop import build_training_model, loss_weights, make_optimizer, train_step
from ghost_pipe.training.losses import gt_pose_encoding, scene_scale

TINY = TrainConfig(preset="tiny", frames=3, height=56, width=70)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def clip():
    return render_training_clip(train_clip_spec(TINY, 0, 0), TINY, "cpu")


def perfect_prediction(clip, depth_conf: torch.Tensor, points_conf: torch.Tensor) -> dict[str, torch.Tensor]:
    scale = scene_scale(clip.points, clip.valid)
    S, H, W = clip.depth.shape
    return {"depth": clip.depth / scale, "depth_conf": depth_conf, "points": clip.points / scale,
            "points_conf": points_conf, "pose_enc": gt_pose_encoding(clip.cam_from_first, clip.intrinsic, H, W, scale)}


def yaw(angle_deg: float) -> torch.Tensor:
    a = math.radians(angle_deg)
    return torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])


# ---------------------------------------------------------------- data


def test_clip_ground_truth_is_in_the_first_frames_camera(clip):
    assert clip.images.shape == (3, 3, 56, 70) and clip.valid.all()
    torch.testing.assert_close(clip.cam_from_first[0], torch.eye(4), atol=1e-5, rtol=0)
    # Frame 0's points are its own camera points: their z is its depth.
    torch.testing.assert_close(clip.points[0, ..., 2], clip.depth[0], atol=1e-4, rtol=1e-5)
    # Every later frame: camera_i = cam_i_from_first * points_first has z = depth_i.
    for i in range(1, 3):
        R, t = clip.cam_from_first[i, :3, :3], clip.cam_from_first[i, :3, 3]
        torch.testing.assert_close((clip.points[i] @ R.T + t)[..., 2], clip.depth[i], atol=1e-3, rtol=1e-4)
    # The camera moved between the first and last frame (a clip is not a still).
    assert clip.cam_from_first[-1, :3, 3].norm() > 1e-3


def test_clip_stream_is_deterministic_and_disjoint_from_held_out():
    assert train_clip_spec(TINY, 5, 1) == train_clip_spec(TINY, 5, 1)
    assert train_clip_spec(TINY, 5, 1) != train_clip_spec(TINY, 6, 1)
    assert train_clip_spec(TINY, 5, 1) != train_clip_spec(dataclasses.replace(TINY, seed=1), 5, 1)
    train_seeds = {train_clip_spec(TINY, s, 0).scene_seed for s in range(200)}
    held_out = {held_out_clip_spec(TINY, i).scene_seed for i in range(50)}
    assert min(train_seeds) >= TRAIN_SEED_LOW and max(held_out) < TRAIN_SEED_LOW and not train_seeds & held_out
    assert min(held_out) == HELD_OUT_SEED_BASE and len(train_seeds) == 200    # a fresh scene per clip
    # Held-out clips do not depend on the run's seed: every run is measured on the same scenes.
    assert held_out_clip_spec(TINY, 3) == held_out_clip_spec(dataclasses.replace(TINY, seed=7), 3)
    lo, hi = TINY.stride_range
    assert all(lo <= train_clip_spec(TINY, s, 0).stride <= hi for s in range(50))


# ---------------------------------------------------------------- losses


def test_perfect_prediction_leaves_only_the_confidence_term(clip):
    g = torch.Generator().manual_seed(0)
    depth_conf = 1 + 3 * torch.rand(clip.depth.shape, generator=g)
    points_conf = 1 + 3 * torch.rand(clip.depth.shape, generator=g)
    alpha = 0.2
    total, parts = clip_loss(perfect_prediction(clip, depth_conf, points_conf), clip, LossWeights(alpha=alpha))
    expected_depth = -alpha * float(torch.log(depth_conf).mean())
    expected_points = -alpha * float(torch.log(points_conf).mean())
    assert parts["depth"] == pytest.approx(expected_depth, rel=1e-5)
    assert parts["points"] == pytest.approx(expected_points, rel=1e-5)
    assert parts["camera"] == pytest.approx(0.0, abs=1e-5)
    assert float(total) == pytest.approx(expected_depth + expected_points, rel=1e-5)


def test_constant_offsets_give_their_size_and_scale_cancels(clip):
    ones = torch.ones_like(clip.depth)
    pred = perfect_prediction(clip, ones, ones)
    pred["depth"] = pred["depth"] + 0.3                                   # conf 1: log term 0, gradients equal
    pred["points"] = pred["points"] + torch.tensor([0.3, 0.0, 0.4])      # |offset| = 0.5
    _, parts = clip_loss(pred, clip, LossWeights(gradient=1.0))
    assert parts["depth"] == pytest.approx(0.3, rel=1e-4)
    assert parts["points"] == pytest.approx(0.5, rel=1e-4)
    # The same scene 2.5x larger: the ground truth is normalised by its own scale, so the loss is unchanged.
    k = 2.5
    big_poses = clip.cam_from_first.clone()
    big_poses[:, :3, 3] *= k
    big = dataclasses.replace(clip, depth=clip.depth * k, points=clip.points * k, cam_from_first=big_poses)
    torch.manual_seed(0)
    noisy = {name: value * (1 + 0.1 * torch.rand_like(value)) for name, value in pred.items()}
    loss_small, _ = clip_loss(noisy, clip)
    loss_big, _ = clip_loss(noisy, big)
    assert float(loss_big) == pytest.approx(float(loss_small), rel=1e-4)


def test_camera_loss_is_sign_invariant_and_gt_encoding_inverts(clip):
    ones = torch.ones_like(clip.depth)
    pred = perfect_prediction(clip, ones, ones)
    flipped = dict(pred, pose_enc=torch.cat([pred["pose_enc"][:, :3], -pred["pose_enc"][:, 3:7],
                                             pred["pose_enc"][:, 7:]], -1))
    _, parts = clip_loss(flipped, clip)
    assert parts["camera_rotation"] == 0.0 and parts["camera"] == pytest.approx(0.0, abs=1e-6)
    # A genuinely different rotation (10 deg about y on every frame) is penalised.
    q_turned = rotation_to_quat(yaw(10.0) @ quat_to_rotation(pred["pose_enc"][:, 3:7]))
    _, turned = clip_loss(dict(pred, pose_enc=torch.cat([pred["pose_enc"][:, :3], q_turned,
                                                         pred["pose_enc"][:, 7:]], -1)), clip)
    assert turned["camera_rotation"] > 0.05
    # The GT encoding decodes back to the clip's poses (translation in scene units) and intrinsics (the FoV
    # comes from the focal length).
    S, H, W = clip.depth.shape
    scale = scene_scale(clip.points, clip.valid)
    extrinsic, intrinsic = pose_encoding_to_extri_intri(gt_pose_encoding(clip.cam_from_first, clip.intrinsic, H, W,
                                                                         scale), H, W)
    torch.testing.assert_close(extrinsic[:, :3, :3], clip.cam_from_first[:, :3, :3], atol=1e-5, rtol=0)
    torch.testing.assert_close(extrinsic[:, :3, 3] * scale, clip.cam_from_first[:, :3, 3], atol=1e-5, rtol=0)
    torch.testing.assert_close(intrinsic, clip.intrinsic.expand(S, 3, 3), atol=1e-3, rtol=1e-5)


# ---------------------------------------------------------------- evaluation


def test_evaluation_metrics_in_closed_form(clip):
    errors = median_scaled_depth_errors(3.0 * clip.depth, clip.depth, clip.valid)
    assert errors["abs_rel"] == pytest.approx(0.0, abs=1e-6) and errors["delta1"] == 1.0
    angles = [0.0, 10.0, 25.0, 45.0]
    gt = torch.stack([yaw(a) for a in angles])
    identity = torch.eye(3).expand(4, 3, 3)
    result = relative_rotation_errors(identity, gt)
    pairs = [abs(b - a) for i, a in enumerate(angles) for b in angles[i + 1:]]
    assert result["all_pairs"] == pytest.approx(sum(pairs) / len(pairs), abs=1e-4)
    assert result["consecutive"] == pytest.approx((10 + 15 + 20) / 3, abs=1e-4)
    # Relative rotations ignore a wrong world frame: the truth times any fixed rotation scores zero.
    assert relative_rotation_errors(gt @ yaw(33.0), gt)["all_pairs"] == pytest.approx(0.0, abs=1e-4)


# ---------------------------------------------------------------- optimisation and runs


def test_a_few_steps_on_a_fixed_batch_lower_the_loss(clip):
    cfg = dataclasses.replace(TINY, lr=1e-3, steps=10)
    torch.manual_seed(cfg.seed)
    model = build_training_model(cfg).train()
    optimizer = make_optimizer(model, cfg)

    def loss_now() -> float:
        with torch.no_grad():
            return clip_loss(model.forward_clip(clip.images), clip, loss_weights(cfg))[1]["loss"]

    before = loss_now()
    for _ in range(8):
        train_step(model, optimizer, [clip], loss_weights(cfg), cfg.grad_clip, torch.device("cpu"))
    after = loss_now()
    assert after < 0.8 * before, (before, after)


def test_a_chunked_step_weights_its_chunks_as_the_clip_and_truncates_only_the_gradient():
    """chunk_frames: the loss parts of a step in chunks are the one-pass step's (the camera terms are frame
    means, so the chunks' frame-weighted sum is exact; the pixel terms are means over valid pixels, equal
    here where every pixel is valid), and so is every chunk's ground-truth unit (frame 0's); the gradient
    differs (the carried cache is detached) but not wholly."""
    cfg = dataclasses.replace(TINY, frames=5, context_frames=2, chunk_frames=2)
    clip = render_training_clip(train_clip_spec(cfg, 0, 0), cfg, "cpu")
    assert clip.valid.all()
    grads, parts = [], []
    for chunk in (0, 2):
        torch.manual_seed(cfg.seed)
        model = build_training_model(cfg).train()
        parts.append(train_step(model, torch.optim.SGD(model.parameters(), lr=0.0), [clip], loss_weights(cfg),
                                1e9, torch.device("cpu"), context_frames=2, chunk_frames=chunk))
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None]))
    for key in ("loss", "depth", "points", "camera", "camera_translation", "camera_rotation", "camera_fov"):
        assert parts[1][key] == pytest.approx(parts[0][key], rel=1e-5, abs=1e-7), key
    cosine = float(torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0))
    assert 0.5 < cosine < 1 - 1e-6, cosine


def test_chunk_frames_needs_a_bounded_context():
    with pytest.raises(ValueError, match="needs --context-frames"):
        dataclasses.replace(TINY, chunk_frames=4)
    result = CliRunner().invoke(main, ["train-demo-model", "--out", "unused", "--preset", "tiny", "--steps", "1",
                                       "--chunk-frames", "4"])
    assert result.exit_code == 2 and "needs --context-frames" in result.output


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_run")
    return train(out, dataclasses.replace(TINY, steps=3), eval_clips=1, baseline_clips=1, checkpoint_minutes=None,
                 progress=False)


def test_written_weights_load_and_stream(tiny_run):
    assert tiny_run.complete and tiny_run.steps_done == 3 and len(tiny_run.losses) == 3
    model = load_streamvggt(tiny_run.weights, preset="tiny")
    untrained = build_training_model(TINY)
    assert any(not torch.equal(a, b) for a, b in zip(model.state_dict().values(), untrained.state_dict().values()))
    frames = render_training_clip(held_out_clip_spec(TINY, 0), TINY, "cpu").images
    state = model.new_state()
    outs = [model.step(frame, state) for frame in frames]
    assert state.frames_seen == 3
    for out in outs:
        assert out.depth.shape == (56, 70) and torch.isfinite(out.depth).all() and (out.depth > 0).all()
        assert torch.isfinite(out.extrinsic).all()
    # The streamed outputs are what training's whole-clip pass computes.
    with torch.no_grad():
        whole = model.forward_clip(frames)
    torch.testing.assert_close(torch.stack([o.depth for o in outs]), whole["depth"], rtol=1e-4, atol=1e-5)


def test_model_card_records_the_run_and_the_baselines(tiny_run):
    card = json.loads(tiny_run.card_json.read_text())
    assert card["preset"] == "tiny" and card["training"]["steps_done"] == 3 and card["training"]["complete"]
    assert card["parameters"] == sum(t.numel() for t in load_file(str(tiny_run.weights)).values())
    assert card["weights"]["bytes"] == tiny_run.weights.stat().st_size
    assert card["training_data"]["frames"] == 3 and card["training_data"]["width"] == 70
    # The identity-rotation baseline is the true relative rotation of the held-out clip, measured independently.
    held = render_training_clip(held_out_clip_spec(TINY, 0), TINY, "cpu")
    expected = relative_rotation_errors(torch.eye(3).expand(3, 3, 3), held.cam_from_first[:, :3, :3])
    assert card["held_out"]["baseline"]["rotation_deg_all_pairs"] == pytest.approx(expected["all_pairs"], rel=1e-6)
    assert 0 < card["held_out"]["baseline"]["abs_rel"] < 1 and math.isfinite(card["held_out"]["model"]["abs_rel"])
    md = tiny_run.card_md.read_text()
    assert "not a substitute for the official" in md.lower() and "mean depth map" in md


def test_resume_continues_identically_even_past_a_torn_checkpoint(tmp_path):
    cfg = dataclasses.replace(TINY, steps=4)
    whole = train(tmp_path / "whole", cfg, eval_clips=0, checkpoint_minutes=None, progress=False)
    parts = tmp_path / "parts"
    first = train(parts, cfg, eval_clips=0, checkpoint_minutes=0, max_session_steps=3, progress=False)
    assert first.steps_done == 3 and not first.complete and first.losses == whole.losses[:3]
    # Tear the newest checkpoint (step 3): the resume must fall back to step 2 and still match.
    newest = parts / CHECKPOINT_DIR / "snap-00003" / "tensors.safetensors"
    newest.write_bytes(newest.read_bytes()[:1000])
    with pytest.raises(TrainingError, match="--resume"):
        train(parts, cfg, eval_clips=0, progress=False)        # an occupied folder is never overwritten silently
    resumed = train(parts, resume=True, eval_clips=0, checkpoint_minutes=None, progress=False)
    assert resumed.complete and resumed.steps_done == 4
    skipped = [e for e in read_events(parts) if e["event"] == "checkpoint_skipped"]
    assert len(skipped) == 1 and "snap-00003" in skipped[0]["path"]
    assert resumed.losses == whole.losses                          # exact, step by step
    a, b = load_file(str(whole.weights)), load_file(str(resumed.weights))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_cli_errors_are_one_line_usage_errors(tmp_path, tiny_run):
    runner = CliRunner()
    base = ["train-demo-model", "--preset", "tiny", "--frames", "3"]
    bad_size = runner.invoke(main, base + ["--out", str(tmp_path / "a"), "--height", "50", "--steps", "1"])
    assert bad_size.exit_code == 2 and "multiples of 14" in bad_size.output
    no_budget = runner.invoke(main, base + ["--out", str(tmp_path / "b")])
    assert no_budget.exit_code == 2 and "--steps" in no_budget.output
    nothing = runner.invoke(main, ["train-demo-model", "--out", str(tmp_path / "c"), "--resume"])
    assert nothing.exit_code == 1 and "no usable training checkpoint" in nothing.output
    clash = runner.invoke(main, ["train-demo-model", "--out", str(tiny_run.out_dir), "--resume", "--lr", "0.01"])
    assert clash.exit_code == 2 and "lr" in clash.output and "Traceback" not in clash.output


def test_cli_trains_and_reports_against_baselines(tmp_path):
    result = CliRunner().invoke(main, ["train-demo-model", "--out", str(tmp_path / "run"), "--preset", "tiny",
                                       "--frames", "2", "--height", "42", "--width", "56", "--steps", "2",
                                       "--eval-clips", "1"])
    assert result.exit_code == 0, result.output
    assert "trained 2/2 steps" in result.output and "mean depth map" in result.output
    assert (tmp_path / "run" / "model.safetensors").is_file() and (tmp_path / "run" / "model_card.md").is_file()
    chunked = CliRunner().invoke(main, ["train-demo-model", "--out", str(tmp_path / "chunked"), "--preset", "tiny",
                                        "--frames", "5", "--height", "42", "--width", "56", "--steps", "1",
                                        "--context-frames", "2", "--chunk-frames", "2", "--eval-clips", "1"])
    assert chunked.exit_code == 0, chunked.output
    recipe = json.loads((tmp_path / "chunked" / "model_card.json").read_text())["recipe"]
    assert recipe["chunk_frames"] == 2 and recipe["context_frames"] == 2


def test_streamed_held_out_without_eviction_is_the_whole_clip_pass():
    """evaluate_streamed under the full cache scores what forward_clip predicts for the same held-out clip
    (a second computation: the differentiable pass and evaluation.py's metric definitions); with a bound cache
    it scores something else."""
    from ghost_pipe.model import load_streamvggt
    from ghost_pipe.model.pose_encoding import pose_encoding_to_extri_intri
    from ghost_pipe.stages.metrics.pose import relative_rotation_errors
    from ghost_pipe.training.data import held_out_clip_spec, render_training_clip
    from ghost_pipe.training.evaluation import median_scaled_depth_errors
    from ghost_pipe.training.streamed_evaluation import FIRST_CLIP, evaluate_streamed

    model = load_streamvggt(None, preset="tiny", seed=1)
    full = evaluate_streamed(model, 1, 10, 56, 70, policy="full")
    cfg = TrainConfig(preset="tiny", frames=10, height=56, width=70, stride_range=(1, 1))
    clip = render_training_clip(held_out_clip_spec(cfg, FIRST_CLIP), cfg, "cpu")
    with torch.no_grad():
        out = model.forward_clip(clip.images)
    extrinsic, intrinsic = pose_encoding_to_extri_intri(out["pose_enc"], 56, 70)
    # Random weights: a field of view may collapse (fx = inf); those frames leave the rotation means.
    finite = torch.isfinite(extrinsic).flatten(1).all(1) & torch.isfinite(intrinsic).flatten(1).all(1)
    assert finite.sum() >= 5
    expected = {**median_scaled_depth_errors(out["depth"], clip.depth, clip.valid),
                **{f"rotation_deg_{k}": v for k, v in relative_rotation_errors(
                    extrinsic[finite][:, :3, :3], clip.cam_from_first[finite][:, :3, :3]).items()}}
    assert full["model"]["nonfinite"] == int((~finite).sum())
    for key, value in expected.items():
        assert abs(full["model"][key] - value) <= 1e-3 * max(1.0, abs(value)), key
    bounded = evaluate_streamed(model, 1, 10, 56, 70, policy="recent", frames_per_layer=3)
    assert abs(bounded["model"]["rotation_deg_all_pairs"] - full["model"]["rotation_deg_all_pairs"]) > 1e-3


def test_supersampled_clips_are_the_same_views_brought_down_as_decode_brings_frames_down():
    """supersample = 3: the images of a 3x render, Lanczos-reduced in 8 bits (the demo's frames), over the
    same ground truth: the same picture (mean colour, pixel by pixel close) with less aliasing (smaller
    neighbour differences) than the direct render; 1 leaves the direct render."""
    from ghost_pipe.training.data import held_out_clip_spec, render_training_clip

    direct_cfg = TrainConfig(preset="tiny", frames=2, height=56, width=70)
    fine_cfg = TrainConfig(preset="tiny", frames=2, height=56, width=70, supersample=3)
    spec = held_out_clip_spec(direct_cfg, 0)
    direct = render_training_clip(spec, direct_cfg, "cpu")
    fine = render_training_clip(spec, fine_cfg, "cpu")
    assert fine.images.shape == direct.images.shape and torch.equal(fine.depth, direct.depth)
    assert torch.equal(fine.cam_from_first, direct.cam_from_first)
    assert 0.0 <= float(fine.images.min()) and float(fine.images.max()) <= 1.0
    assert torch.equal(fine.images * 255, (fine.images * 255).round())          # 8-bit, as decoded frames
    assert abs(float(fine.images.mean() - direct.images.mean())) < 0.01
    assert 0.0 < float((fine.images - direct.images).abs().mean()) < 0.08

    # Less aliasing, measured against a second computation of the pixels' true colour: the mean of each
    # pixel's 3 x 3 block of the fine render (a box filter, not Lanczos).
    import math

    import torch.nn.functional as F

    from ghost_pipe.datasets.synthetic import SyntheticScene
    focal = (70 / 2.0) / math.tan(math.radians(spec.fov_w_deg) / 2.0)
    scene = SyntheticScene(spec.scene_seed, width=210, height=168, focal=3 * focal, device="cpu")
    area = F.avg_pool2d(scene.render_clip(spec.start, 2, stride=spec.stride).rgb.permute(0, 3, 1, 2), 3)
    # A pool of direct renders is not one of supersampled clips (pool.py refuses a pool whose key differs).
    from ghost_pipe.training.pool import pool_key
    assert pool_key(fine_cfg, 4) != pool_key(direct_cfg, 4) and "supersample" not in pool_key(direct_cfg, 4)
    assert (fine.images - area).abs().mean() < 0.85 * (direct.images - area).abs().mean()   # 0.77 here
