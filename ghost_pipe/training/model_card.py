"""The model card written beside the weights: what the model is, how it was trained, how it measures."""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from typing import Any

from ghost_pipe.io.atomic import write_json_atomic, write_text_atomic

CARD_JSON = "model_card.json"
CARD_MD = "model_card.md"
FORMAT = "ghost-pipe-model-card/1"
INTENDED_USE = ("Demos and tests of the ghost-pipe pipeline on synthetic indoor scenes (the project's generator): "
                "a small StreamVGGT of the official architecture and code path whose depth, confidence and poses "
                "the pipeline and GHOST's signals can use.")
NOT_FOR = ("Not a substitute for the official StreamVGGT checkpoint on real video: it has seen only synthetic "
           "rooms of boxes, spheres and cylinders at low resolution.")
# Issue 12's bars: the model must at least halve each trivial baseline's error.
BAR_RATIO = 0.5


def held_out_summary(metrics: dict) -> dict:
    """Model and baseline figures, their ratios, and whether issue 12's bars are met."""
    model, baseline = metrics.get("model", {}), metrics.get("baseline", {})
    ratio = {k: model[k] / baseline[k] for k in model if k in baseline and k != "delta1" and baseline[k]}
    bars = {
        "depth_abs_rel_at_most_half_baseline": _at_most(ratio.get("abs_rel"), BAR_RATIO),
        "rotation_all_pairs_at_most_half_baseline": _at_most(ratio.get("rotation_deg_all_pairs"), BAR_RATIO),
    }
    return {"clips": metrics.get("clips", 0), "model": model, "baseline": baseline,
            "constant_depth": metrics.get("constant", {}), "model_over_baseline": ratio,
            "bars": bars, "per_clip": metrics.get("per_clip", [])}


def _at_most(value: float | None, limit: float) -> bool | None:
    return None if value is None or not math.isfinite(value) else bool(value <= limit)


def write_model_card(out_dir: str | Path, card: dict[str, Any]) -> tuple[Path, Path]:
    """Write the card as JSON (complete) and Markdown (for people); each file atomically."""
    out_dir = Path(out_dir)
    card = {"format": FORMAT, "intended_use": INTENDED_USE, "not_for": NOT_FOR,
            "written_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), **card}
    write_json_atomic(out_dir / CARD_JSON, card)
    write_text_atomic(out_dir / CARD_MD, render_markdown(card))
    return out_dir / CARD_MD, out_dir / CARD_JSON


def _fmt(value: Any, digits: int = 4) -> str:
    if isinstance(value, float):
        return f"{value:.{digits}g}" if math.isfinite(value) else str(value)
    return "n/a" if value is None else str(value)


def render_markdown(card: dict[str, Any]) -> str:
    t, data, recipe, weights = card["training"], card["training_data"], card["recipe"], card["weights"]
    held = card["held_out"]
    status = ("complete" if t["complete"]
              else f"PARTIAL: {t['steps_done']} of {t['steps_planned']} steps (resume to finish)")
    lines = [
        f"# {card['name']}",
        "",
        f"**What it is for.** {card['intended_use']}",
        "",
        f"**What it is not for.** {card['not_for']}",
        "",
        "## Model",
        "",
        f"- preset `{card['preset']}`, {card['parameters']:,} parameters; weights `{weights['file']}` "
        f"({weights['dtype']}, {weights['bytes'] / 2**20:.1f} MiB, sha256 `{weights['sha256'][:16]}...`)",
        f"- load: `{card['load']}`",
        "",
        "## Training",
        "",
        f"- status: {status}; stopped because: {t['stop_reason']}",
        f"- data: {data['description']}",
        f"- clips: {data['frames']} frames at {data['width']}x{data['height']}, frame stride {data['stride_range'][0]}-"
        f"{data['stride_range'][1]}, horizontal FoV {data['fov_range_deg'][0]}-{data['fov_range_deg'][1]} deg; "
        f"{data['clips_seen']:,} clips seen (batch {recipe['batch']})",
        f"- schedule: {t['schedule']}",
        f"- losses: {t['losses']}",
        f"- device: {t['device']} ({t['device_name']}), precision {t['precision']}, torch {t['torch']}",
        f"- wall time: {t['wall_time_s'] / 60:.1f} min of training over {t['sessions']} session(s); "
        f"loss {_fmt(t['first_loss'])} (first 10 % of steps) -> {_fmt(t['last_loss'])} (last 10 %)",
        "",
        f"## Held-out synthetic clips ({held['clips']} clips, scenes never trained on)",
        "",
    ]
    if held["clips"]:
        model, baseline, ratio = held["model"], held["baseline"], held["model_over_baseline"]
        rows = [("depth AbsRel (median-scaled)", "abs_rel", "mean depth map of the training set"),
                ("depth delta < 1.25", "delta1", "mean depth map of the training set"),
                ("relative rotation error, all pairs (deg)", "rotation_deg_all_pairs", "identity rotation"),
                ("relative rotation error, consecutive (deg)", "rotation_deg_consecutive", "identity rotation")]
        lines += ["| metric | model | baseline | model / baseline | baseline is |", "|---|---|---|---|---|"]
        for label, key, what in rows:
            lines.append(f"| {label} | {_fmt(model.get(key))} | {_fmt(baseline.get(key))} | "
                         f"{_fmt(ratio.get(key), 3) if key in ratio else '-'} | {what} |")
        constant = held.get("constant_depth") or {}
        if constant:
            lines += ["", f"A constant depth map (median-scaled) scores AbsRel {_fmt(constant.get('abs_rel'))}, "
                      f"delta < 1.25 {_fmt(constant.get('delta1'))}."]
        bars = held["bars"]
        lines += ["", "Issue 12's bars (at most half the baseline's error): depth "
                  f"{_bar(bars['depth_abs_rel_at_most_half_baseline'])}, rotation "
                  f"{_bar(bars['rotation_all_pairs_at_most_half_baseline'])}."]
    else:
        lines.append("Not evaluated (no held-out clips requested).")
    if card.get("curve"):
        lines += ["", "### Learning curve (held-out, every few hundred steps)", "",
                  "| step | depth AbsRel | rotation error, all pairs (deg) |", "|---|---|---|"]
        lines += [f"| {p['step']} | {_fmt(p['model'].get('abs_rel'))} | "
                  f"{_fmt(p['model'].get('rotation_deg_all_pairs'))} |" for p in card["curve"]]
    for section in card.get("sections", []):       # added after training (demo run, policy bench): title + lines
        lines += ["", f"## {section['title']}", "", *section["lines"]]
    lines += ["", f"Full record: `{CARD_JSON}`.", ""]
    return "\n".join(lines)


def _bar(met: bool | None) -> str:
    return "not measured" if met is None else ("met" if met else "NOT met")

