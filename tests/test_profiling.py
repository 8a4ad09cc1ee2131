"""Layer profiling: closed-form cases and the written profile used as an allocation."""

from __future__ import annotations

import json

import torch

from ghost_pipe.eviction import new_state
from ghost_pipe.eviction.profiling import profile_layers
from ghost_pipe.model import load_streamvggt
from tests.conftest import random_frames


def test_identity_layer_has_cosine_one_and_profile_drives_budgets(tmp_path):
    model = load_streamvggt(None, preset="tiny", seed=3)
    with torch.no_grad():   # layer 2's residual branches off: its output equals its input
        model.aggregator.global_blocks[2].ls1.gamma.zero_()
        model.aggregator.global_blocks[2].ls2.gamma.zero_()
    seqs = [random_frames(2, seed=1), random_frames(3, seed=2)]
    prof = profile_layers(model, seqs, total_budget=4000, tau=0.5)
    assert prof["frames_profiled"] == 5
    assert abs(prof["cos_sim_per_layer"][2] - 1.0) < 1e-6
    assert all(r < 0.9999 for i, r in enumerate(prof["cos_sim_per_layer"]) if i != 2)
    assert sum(prof["budgets_per_layer"]) == 4000
    assert prof["budgets_per_layer"][2] == min(prof["budgets_per_layer"])   # least change -> smallest share
    path = tmp_path / "tiny_profile.json"
    path.write_text(json.dumps(prof))
    state = new_state(model, policy="ghost", budget=4000, allocation=str(path))
    assert [layer.budget for layer in state.cache.layers] == prof["budgets_per_layer"]
