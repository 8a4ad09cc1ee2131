"""Eviction policies on the bounded KV cache, their signals, and layer budgets (GHOST.md)."""

from __future__ import annotations

from ghost_pipe.eviction.budgets import BudgetError, layer_budgets
from ghost_pipe.eviction.camera import bound_camera_cache
from ghost_pipe.eviction.full import FullCache
from ghost_pipe.eviction.ghost import GhostCache, GhostWeights
from ghost_pipe.eviction.keysim import KeySimCache
from ghost_pipe.eviction.policy import EvictionPolicy
from ghost_pipe.eviction.recent import RecentCache

POLICIES = ("full", "ghost", "keysim", "recent")


def new_state(model, policy: str = "full", budget: int | None = None, allocation=None,
              camera_cache: str | int = "full", image_size: tuple[int, int] | None = None, **params):
    """A streaming state for `model` with the named eviction policy built by the registry and bound to it.

    policy: "full" (no eviction, the default), "ghost", "keysim", "recent"; budget: total KV tokens over all
    global layers; allocation: "uniform", "cosine" (the shipped 24-layer profile), a profile path, or for
    keysim "dynamic"; camera_cache: "full" or N (anchor + newest N frames); image_size (H, W) validates the
    budget now rather than at the first frame; params: policy weights (paper defaults otherwise).
    """
    state = model.new_state(make_policy(policy, budget, model.cfg.depth, allocation, **params), image_size=image_size)
    if camera_cache != "full":
        bound_camera_cache(state.camera_cache, int(camera_cache), model.cfg.camera_iterations)
    return state


def make_policy(name: str, budget: int | None, num_layers: int, allocation=None, **params) -> EvictionPolicy:
    """The policy object of `name` (the only list of policy names: POLICIES) for `model.new_state(policy)`."""
    if name == "full":
        if params:
            raise BudgetError(f"policy 'full' takes no parameters (got {', '.join(params)})")
        return FullCache()
    if name not in POLICIES:
        raise BudgetError(f"unknown eviction policy {name!r}; known: {', '.join(POLICIES)}")
    if budget is None or int(budget) <= 0:
        raise BudgetError(f"policy {name!r} needs a positive total KV budget (tokens over all layers)")
    budget = int(budget)
    if name == "keysim":
        dynamic = allocation in (None, "dynamic")
        budgets = layer_budgets("uniform" if dynamic else allocation, budget, num_layers)
        return KeySimCache(budgets, total=budget, dynamic=dynamic, tau=float(params.pop("tau", 0.5)), **params)
    tau = params.pop("tau", None)
    budgets = layer_budgets(allocation, budget, num_layers, tau)
    if name == "recent":
        if params:
            raise BudgetError(f"policy 'recent' takes no parameters (got {', '.join(params)})")
        return RecentCache(budgets)
    unknown = set(params) - set(GhostWeights.__dataclass_fields__)
    if unknown:
        raise BudgetError(f"unknown ghost parameter(s) {', '.join(sorted(unknown))}; "
                          f"known: {', '.join(GhostWeights.__dataclass_fields__)}, tau")
    return GhostCache(budgets, GhostWeights(**{k: float(v) for k, v in params.items()}))


__all__ = ["BudgetError", "EvictionPolicy", "FullCache", "GhostCache", "GhostWeights", "KeySimCache", "POLICIES",
           "RecentCache", "bound_camera_cache", "layer_budgets", "make_policy", "new_state"]
