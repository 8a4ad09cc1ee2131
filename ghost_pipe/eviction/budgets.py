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


def check_budgets(budgets: list[int], tokens_per_frame: int) -> None:
    """B_l >= 2P: the anchor frame plus the newest frame must fit in every layer (GHOST.md)."""
    bad = [(l, b) for l, b in enumerate(budgets) if b < 2 * tokens_per_frame]
    if bad:
        l, b = bad[0]
        raise BudgetError(
            f"KV budget too small: layer {l} gets {b} tokens but needs at least {2 * tokens_per_frame} (anchor frame + "
            f"one frame of {tokens_per_frame} tokens); {len(bad)} layer(s) affected. Raise the budget to at least "
            f"{2 * tokens_per_frame * len(budgets)} in total, or lower the resolution")
