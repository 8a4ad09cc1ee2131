"""bf16 on the CPU (issue 17): `load_streamvggt(..., dtype=torch.bfloat16)` and `[model] dtype = "bf16"` run the
official inference's autocast on the CPU: the aggregator in bf16 (its weights held in bf16), the heads in fp32."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import torch

from ghost_pipe.model import load_streamvggt
from tests.conftest import assert_resumes_bit_identically, random_frames


def test_bf16_runs_the_trunk_in_bf16_and_the_heads_in_fp32():
    fp32 = load_streamvggt(None, preset="tiny", seed=1)
    bf16 = load_streamvggt(None, preset="tiny", seed=1, dtype=torch.bfloat16)
    assert all(p.dtype == torch.bfloat16 for p in bf16.aggregator.parameters())
    assert all(p.dtype == torch.float32 for m in (bf16.camera_head, bf16.depth_head, bf16.point_head)
               for p in m.parameters())
    assert bf16.compute_dtype == "bf16 autocast (heads fp32)" and fp32.compute_dtype == "float32"
    frames = random_frames(3, height=28, width=28, seed=1)
    s32, s16 = fp32.new_state(), bf16.new_state()
    for f in frames:
        a, b = fp32.step(f, s32), bf16.step(f, s16)
        for name in ("depth", "points", "pose_enc"):
            x, y = getattr(a, name), getattr(b, name)
            assert y.dtype == torch.float32                    # the heads ran in fp32
            rel = float(((x - y).abs() / x.abs().clamp_min(1e-6)).median())
            assert 0 < rel < 0.05, (name, rel)                 # bf16 rounding: small, never zero
    assert s16.cache.layers[0].keys.dtype == torch.bfloat16 and s32.cache.layers[0].keys.dtype == torch.float32
    assert s16.camera_cache.layers[0].keys.dtype == torch.float32     # the camera head is a head: fp32


def test_bf16_snapshot_resumes_bit_identically():
    model = load_streamvggt(None, preset="tiny", seed=1, dtype=torch.bfloat16)
    frames = random_frames(6, height=28, width=28, seed=2)
    assert_resumes_bit_identically(model, frames, 3, ("depth",), policy="ghost", budget=4 * 3 * 21,
                                   allocation="uniform", image_size=(28, 28))


def test_a_job_asks_for_bf16(tmp_path):
    from ghost_pipe.jobs.queue import run_job
    from ghost_pipe.jobs.spec import JobSpecError, load_job
    from tests.pipeline_support import BUILDING, job_dict, write_job
    runs = {}
    for dtype in ("fp32", "bf16"):
        job = write_job(tmp_path / f"{dtype}.toml", job_dict(dtype, BUILDING, model={"dtype": dtype}))
        runs[dtype], _ = run_job(tmp_path / "out", load_job(job), until="stream")
    meta = pq.read_metadata(next((runs["bf16"] / "stream" / "parts").glob("*.parquet"))).metadata
    assert b"bf16 autocast" in meta[b"compute_dtype"]
    a = np.load(runs["fp32"] / "stream" / "chunk-00000" / "depth.npy")
    b = np.load(runs["bf16"] / "stream" / "chunk-00000" / "depth.npy")
    assert not np.array_equal(a, b) and np.allclose(a, b, rtol=0.1)
    bad = write_job(tmp_path / "bad.toml", job_dict("bad", BUILDING, model={"dtype": "fp8"}))
    try:
        load_job(bad)
    except JobSpecError as exc:
        assert "[model] dtype" in str(exc)
    else:
        raise AssertionError("dtype fp8 accepted")
