"""`ghost-pipe demo` end to end with a small frame count: every output is there and readable, and the summary
names the model: the built-in demo model trained on synthetic rooms, for demos and tests."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import open3d as o3d
import pyarrow.dataset as ds
import pytest
from click.testing import CliRunner

from ghost_pipe.cli import main
from ghost_pipe.model import get_config


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--out", str(out), "--frames", "16", "--width", "126",
                                       "--no-progress"])
    assert result.exit_code == 0, result.output
    text = result.output
    assert "demo: the built-in" in text and "trained on synthetic rooms" in text and "MODEL_CARD.md" in text
    assert "FIXED RANDOM" not in text and "its geometry means nothing" not in text
    run = out / "demo"
    for name in ("job.toml", "fused.ply", "mesh.ply", "metrics.json", "events.jsonl", "frames/frames.parquet"):
        assert (run / name).is_file(), name
    assert (out / "scene" / "video.mp4").stat().st_size > 0
    cloud = o3d.io.read_point_cloud(str(run / "fused.ply"))
    assert len(cloud.points) > 0 and cloud.has_colors()
    mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
    assert len(mesh.triangles) > 0
    table = ds.dataset(run / "stream" / "parts").to_table()
    assert table.num_rows == 16
    tokens = np.array(table.column("kv_tokens").to_pylist())
    # GHOST at 12 frames per layer: the global cache stops growing at frame 12 although 16 frames were streamed.
    per_frame = 5 + 18 * 14                    # 126 x 98 input: 18 x 14 patches of 7 pixels
    layers = get_config("demo").depth
    assert tokens[-1] == tokens[12] == 12 * per_frame * layers and tokens[5] == 6 * per_frame * layers
    assert tomllib.loads((run / "job.toml").read_text())["mesh"]["method"] == "tsdf"     # a trained model: TSDF
    metrics = json.loads((run / "metrics.json").read_text())
    assert {"acc", "comp", "nc"} <= set(metrics["reconstruction"])
    assert f"Acc {metrics['reconstruction']['acc']:.4f}" in text
    assert "full cache would hold" in text


def test_default_demo_reproduces_the_model_cards_figures(tmp_path):
    """The README's first command, as shipped (240 frames, built-in weights): its metrics are the ones the
    model card reports (measured by tests/benchmarks/ship_demo_model.py), so a regression anywhere in the
    model, the stream, fusion or evaluation shows here."""
    from ghost_pipe.jobs.demo import run_demo
    from ghost_pipe.model.builtin import builtin_card

    card = json.loads(builtin_card("demo").read_text())
    pinned = next(s for s in card["sections"] if s["key"] == "demo")["figures"]
    result = run_demo(tmp_path / "demo", show_progress=False)
    metrics = json.loads((result.run_dir / "metrics.json").read_text())
    got = {"acc": metrics["reconstruction"]["acc"], "comp": metrics["reconstruction"]["comp"],
           "nc": metrics["reconstruction"]["nc"], "abs_rel": metrics["depth"]["abs_rel"],
           "rre_deg": metrics["pose"]["rre_deg"]}
    assert result.summary["frames"] == pinned["frames"] == 240
    for key, value in got.items():
        # Same code and weights: equal up to float summation order on another CPU (ICP can amplify a little).
        assert value == pytest.approx(pinned[key], rel=0.03, abs=1e-3), key
    assert result.summary["kv_bytes_peak"] == pinned["kv_bytes_peak"]
