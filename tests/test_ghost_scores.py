"""Each GHOST score term against a plainly written computation of GHOST.md's formula on hand-made tensors."""

from __future__ import annotations

import math

import torch

from ghost_pipe.eviction.ghost import GhostWeights, ghost_scores
from ghost_pipe.eviction.policy import top_by_score
from ghost_pipe.eviction.signals import (FrameSignals, SignalTable, depth_gradient_variance, patch_saliency,
                                      pooled_confidence, pose_change)


def sig(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_pose_change():
    prev = torch.tensor([0.0, 0, 0, 0, 0, 0, 2.0, 1, 1])          # identity rotation, non-unit quaternion
    a = 0.4
    cur = torch.tensor([3.0, 4.0, 0, 0, 0, math.sin(a / 2), math.cos(a / 2), 1, 1])
    assert math.isclose(pose_change(cur, prev), 5.0 + 1.0 - math.cos(a / 2), rel_tol=1e-6)
    assert pose_change(cur, None) == 0.0


def test_depth_gradient_variance():
    d = torch.tensor([[1.0, 2.0, 4.0], [1.0, 3.0, 9.0]])
    # forward differences with the last column/row replicated (difference 0 there)
    gx = [[1, 2, 0], [2, 6, 0]]
    gy = [[0, 1, 5], [0, 0, 0]]
    mags = [math.hypot(gx[i][j], gy[i][j]) for i in range(2) for j in range(3)]
    mean = sum(mags) / 6
    var = sum((m - mean) ** 2 for m in mags) / 6
    assert math.isclose(depth_gradient_variance(d), var, rel_tol=1e-9)


def test_patch_saliency():
    f = torch.zeros(2, 2, 3)           # grid 2x2, 3 channels
    f[0, 1] = torch.tensor([1.0, 0, 0])
    f[1, 0] = torch.tensor([0, 2.0, 0])
    out = patch_saliency(f.reshape(4, 3), 2, 2)
    # p(0,0): dx = f01 - f00 = (1,0,0), dy = f10 - f00 = (0,2,0) -> sqrt(5); p(0,1): dx = 0 (edge), dy = f11 - f01
    expected = [math.sqrt(5), 1.0, 2.0, 0.0]
    torch.testing.assert_close(out, torch.tensor(expected))


def test_pooled_confidence():
    c = torch.ones(28, 14)
    c[:14] = 2.0                        # c01 = 1 - 1/2 = 0.5 on the top patch
    c[14:, :7] = 5.0                    # bottom patch: half 0.8, half 0 -> 0.4
    torch.testing.assert_close(pooled_confidence(c, 2, 1), torch.tensor([0.5, 0.4]))


def test_pooled_confidence_is_the_patch_mean_of_the_logits_sigmoid():
    """GHOST's c01 is sigmoid(x) of the head's confidence logit x, the head having made c = 1 + exp(x): over
    logits from certainly-wrong to certainly-right, each patch's value is the mean of sig(x) computed here."""
    x = torch.linspace(-8.0, 8.0, 28 * 14).reshape(28, 14)     # two 14 x 14 patches, one above the other
    c = 1 + torch.exp(x)                                        # the DPT head's confidence activation
    expected = [sum(sig(float(v)) for v in x[rows].flatten()) / (14 * 14) for rows in (slice(0, 14), slice(14, 28))]
    torch.testing.assert_close(pooled_confidence(c, 2, 1), torch.tensor(expected), rtol=1e-5, atol=1e-6)


def test_ghost_score_formula_by_hand():
    w = GhostWeights()
    table = SignalTable()
    sal = [torch.tensor([0.1, 0.9]), torch.tensor([0.5, 0.2]), torch.tensor([0.7, 0.3])]
    cd = [torch.tensor([0.2, 0.4]), torch.tensor([0.6, 0.1]), torch.tensor([0.9, 0.5])]
    cp = [torch.tensor([0.3, 0.3]), torch.tensor([0.2, 0.8]), torch.tensor([0.4, 0.6])]
    s_cam, s_geo = [0.0, 0.7, 0.1], [0.5, 0.2, 1.5]
    for u in range(3):
        table.add(u, FrameSignals(s_cam[u], s_geo[u], sal[u], cd[u], cp[u]))
    # positions: frame 0 camera, frame 1 register 2, frame 1 patch 0, frame 2 patch 1, frame 2 camera
    fi = torch.tensor([0, 1, 1, 2, 2])
    ti = torch.tensor([0, 3, 5, 6, 0])
    t = 3
    phi = ghost_scores(fi, ti, table, t, w)

    F = {u: w.w_cam * sig(s_cam[u]) + w.w_geo * sig(s_geo[u]) + w.w_temp * sig(u / t) for u in range(3)}
    Fmax = max(F.values())
    patches = [(1, 0), (2, 1)]
    K = {(u, p): w.w_sal * sig(float(sal[u][p])) + w.w_dc * sig(float(cd[u][p])) + w.w_pc * sig(float(cp[u][p]))
         for u, p in patches}
    Kmax = max(K.values())
    expected = [
        F[0] / (Fmax + 1e-8) + w.boost + 0 * w.eps_tb,
        F[1] / (Fmax + 1e-8) + w.boost + 3 * w.eps_tb,
        w.w_f * F[1] / (Fmax + 1e-8) + w.w_k * K[(1, 0)] / (Kmax + 1e-8),
        w.w_f * F[2] / (Fmax + 1e-8) + w.w_k * K[(2, 1)] / (Kmax + 1e-8),
        F[2] / (Fmax + 1e-8) + w.boost,
    ]
    torch.testing.assert_close(phi, torch.tensor(expected, dtype=torch.float32))


def test_topk_ties_lose_the_older_position():
    score = torch.tensor([0.5, 0.9, 0.5, 0.1, 0.5])
    assert sorted(top_by_score(score, 3).tolist()) == [1, 2, 4]     # of the three 0.5s, index 0 (oldest) loses
    per_head = torch.tensor([[1.0, 1.0, 0.0], [0.0, 2.0, 2.0]])
    assert top_by_score(per_head, 1).tolist() == [[1], [2]]
