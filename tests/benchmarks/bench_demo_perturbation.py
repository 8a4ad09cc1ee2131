"""How far the demo's figures move when the model's input moves by one grey level: the spread another CPU's
rounding can cause, which tests/test_demo.py's TOLERANCE must cover.

    .venv/bin/python tests/benchmarks/bench_demo_perturbation.py OUT [--runs 3] [--fraction 0.005]

Runs `ghost-pipe demo` into OUT/demo, then the same job on copies of its rendered room where a seeded random
`fraction` of the colour values moved by +-1 (of 255), and prints each run's figures beside the model card's
(Acc, Comp, NC, depth AbsRel, RRE, and the retention profile: mean age of the retained positions, share of the
last 12 frames). A deliberate break of the eviction or of fusion is a one-line patch of a copy of the package,
run the same way with PYTHONPATH pointing at it (the README's table says which lines).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from ghost_pipe.stages.stream_outputs import retention_profile  # noqa: E402

CLI = [sys.executable, "-c", "from ghost_pipe.cli import main; main()"]


def perturb_scene(scene: Path, out: Path, seed: int, fraction: float) -> None:
    shutil.copytree(scene, out)
    rng = np.random.default_rng(seed)
    for path in sorted((out / "seq-01").glob("*.color.png")):
        image = cv2.imread(str(path)).astype(np.int16)
        moved = rng.random(image.shape) < fraction
        image = np.clip(image + moved * rng.choice([-1, 1], image.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(path), image)


def figures(run: Path) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    r = retention_profile(run, 12)
    return {"acc": m["reconstruction"]["acc"], "comp": m["reconstruction"]["comp"], "nc": m["reconstruction"]["nc"],
            "abs_rel": m["depth"]["abs_rel"], "rre_deg": m["pose"]["rre_deg"],
            "retained_mean_age_frames": r["mean_age_frames"], "retained_recent_share": r["recent_share"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--fraction", type=float, default=0.005)
    args = ap.parse_args()
    out = args.out.resolve()
    subprocess.run([*CLI, "demo", "--out", str(out), "--no-progress"], check=True)
    rows = {"demo": figures(out / "demo")}
    job = (out / "demo.toml").read_text()
    for seed in range(1, args.runs + 1):
        name = f"perturbed-{seed}"
        root = out / name
        shutil.rmtree(root, ignore_errors=True)
        perturb_scene(out / "scene", root / "scene", seed, args.fraction)
        (root / "demo.toml").write_text(job.replace(str(out / "scene"), str(root / "scene")))
        subprocess.run([*CLI, "run", str(root / "demo.toml"), "--root", str(root), "--no-progress"], check=True)
        rows[name] = figures(root / "demo")
    card = json.loads((REPO / "ghost_pipe" / "weights" / "model_card.json").read_text())
    pinned = next(s for s in card["sections"] if s["key"] == "demo")["figures"]
    keys = list(rows["demo"])
    print("| run | " + " | ".join(keys) + " |")
    print("|---|" + "---:|" * len(keys))
    print("| card | " + " | ".join(f"{pinned[k]:.4g}" if k in pinned else "" for k in keys) + " |")
    for name, row in rows.items():
        print(f"| {name} | " + " | ".join(f"{row[k]:.4g}" for k in keys) + " |")


if __name__ == "__main__":
    main()
