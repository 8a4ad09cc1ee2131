"""Per-layer token budgets (GHOST.md "Per-layer budgets"): uniform, cosine profile, keysim's dynamic rule."""

from __future__ import annotations

import json
from pathlib import Path

import torch

# The GHOST authors' 24-layer profile, the default for the full-size (24-layer) model.
# Package data (pyproject's package-data), so the cosine allocation works from a wheel, not only a checkout.
DEFAULT_PROFILE = Path(__file__).resolve().parent / "profiles" / "ghost_budget_cosine_24.json"


class BudgetError(ValueError):
    """An eviction configuration that cannot work (reported before any frame is processed)."""


def uniform_budgets(total: int, num_layers: int) -> list[int]:
    """B_l = floor(B_total / L) (the ablation baseline)."""
    return [total // num_layers] * num_layers


def softmax_budgets(importance: list[float] | torch.Tensor, total: int, tau: float = 0.5) -> list[int]:
    """pi = softmax(a / tau), B_l = floor(pi_l * B_total), the residual to argmax pi (GHOST budget rule)."""
    a = torch.as_tensor(importance, dtype=torch.float64)
    pi = torch.softmax(a / tau, dim=0)
    b = torch.floor(pi * total).to(torch.long)
    b[int(torch.argmax(pi))] += total - int(b.sum())
    return b.tolist()


def load_profile(path: str | Path) -> dict:
    path = Path(path)
    try:
        profile = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BudgetError(f"{path}: cannot read the layer profile ({exc})") from exc
    if "importance_per_layer" not in profile:
        raise BudgetError(f"{path}: not a layer profile (no 'importance_per_layer'); make one with "
                          "`ghost-pipe profile-layers`")
    return profile


def cosine_budgets(profile: dict, total: int, num_layers: int, tau: float | None = None) -> list[int]:
    """Budgets from a profile's importance a_l = 1 - rho_l."""
    imp = profile["importance_per_layer"]
    if len(imp) != num_layers:
        raise BudgetError(f"the layer profile has {len(imp)} layers, the model {num_layers}; "
                          "profile this preset with `ghost-pipe profile-layers`")
    return softmax_budgets(imp, total, tau if tau is not None else float(profile.get("temperature", 0.5)))


def layer_budgets(allocation: str | Path | None, total: int, num_layers: int, tau: float | None = None) -> list[int]:
    """"uniform", "cosine" (the shipped 24-layer profile), or a profile file path. None: cosine where the
    shipped profile fits the model's depth, else uniform."""
    if allocation is None:
        allocation = "cosine" if num_layers == 24 else "uniform"
    if allocation == "uniform":
        return uniform_budgets(total, num_layers)
    path = DEFAULT_PROFILE if allocation == "cosine" else Path(allocation)
    return cosine_budgets(load_profile(path), total, num_layers, tau)


def check_budgets(budgets: list[int], tokens_per_frame: int, frames: int = 2) -> None:
    """B_l >= 2P: the anchor frame plus the newest frame must fit in every layer (GHOST.md). frames=1 for a
    policy that appends before it evicts (the reference policies): only the anchor must fit, the new frame's
    tokens being candidates like any other."""
    need = frames * tokens_per_frame
    bad = [(l, b) for l, b in enumerate(budgets) if b < need]
    if bad:
        l, b = bad[0]
        what = "anchor frame + one frame" if frames == 2 else "the anchor frame"
        raise BudgetError(
            f"KV budget too small: layer {l} gets {b} tokens but needs at least {need} ({what} of {tokens_per_frame} "
            f"tokens); {len(bad)} layer(s) affected. Raise the budget to at least {need * len(budgets)} in total, "
            "or lower the resolution")


# ---- the authors' code's arithmetic (ghost-reference, keysim-reference; spec/GHOST_REFERENCE_CODE.md s.6-7) ----
def reference_dynamic_budgets(last_scores: torch.Tensor, total: int, tau: float = 0.5) -> list[int]:
    """B_l = int(softmax((1 - last_scores) / tau)_l * total) in float32, truncated, no residual, no floor
    (InfiniteVGGT's rule, GHOST's without a budget file), recomputed before every frame."""
    pi = torch.softmax((1.0 - last_scores.to(torch.float32)) / tau, dim=0)
    return (pi * total).int().tolist()


def reference_proportion_budgets(proportions: list[float], total: int) -> list[int]:
    """B_l = int(float32(prop_l) * total), no residual: how GHOST's code reads its budget file (the file's
    own budgets_per_layer, with the residual, is never read)."""
    return (torch.tensor(proportions, dtype=torch.float32) * total).int().tolist()


def profile_proportions(allocation: str | Path, num_layers: int, tau: float | None = None) -> list[float]:
    """The `proportions` of a layer profile ("cosine": the shipped one), or softmax(importance / tau) in
    float32 (how the authors' profiler writes them) where a profile has none."""
    profile = load_profile(DEFAULT_PROFILE if allocation == "cosine" else Path(allocation))
    if len(profile["importance_per_layer"]) != num_layers:
        raise BudgetError(f"the layer profile has {len(profile['importance_per_layer'])} layers, the model "
                          f"{num_layers}; profile this preset with `ghost-pipe profile-layers`")
    if "proportions" in profile and tau is None:
        return [float(p) for p in profile["proportions"]]
    a = torch.tensor(profile["importance_per_layer"], dtype=torch.float32)
    t = tau if tau is not None else float(profile.get("temperature", 0.5))
    return torch.softmax(a / t, dim=0).tolist()
