"""The track stage on the demo (issue: cameras that track): its cost against the stream's, the focal it
self-calibrated against the truth, the trajectory of the tracked cameras and of the camera head, and the fused
cloud against the scene's GT cloud.

    .venv/bin/python tests/benchmarks/bench_track.py [--run outputs/bench-track] [--frames 240]
    .venv/bin/python tests/benchmarks/bench_track.py --video SCENE [--run outputs/bench-track-video]

Runs `ghost-pipe demo` into --run (or reads the run already there) and prints one Markdown table. --video: a
scene made by `ghost-pipe make-scene ... --video` run as a user's video (`ghost-pipe run SCENE/video.mp4`: no
intrinsics, no ground truth for the pipeline), its cameras then compared with the scene's GT poses here. The fused
cloud is compared as a user would check it by hand: the tracked camera centres Sim(3)-aligned to the GT's
(Umeyama), one point-to-point ICP (Open3D, 2 % of the diagonal), then the mean nearest-neighbour distance both
ways (accuracy: fused -> GT, completeness: GT -> fused), as a share of the GT cloud's bounding-box diagonal.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from ghost_pipe.stages import sim3  # noqa: E402
from ghost_pipe.stages.metrics.pose import relative_rotation_errors  # noqa: E402
from ghost_pipe.stages.metrics.trajectory import trajectory_errors  # noqa: E402


def stage_seconds(run: Path) -> dict[str, float]:
    out = {}
    for line in (run / "events.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e.get("event") == "stage_done":
            out[e["stage"]] = e["seconds"]
    return out


def gt_poses(scene: Path, n: int) -> np.ndarray:
    return np.stack([np.loadtxt(scene / "seq-01" / f"frame-{i:06d}.pose.txt") for i in range(n)])


def rotation_errors(world_from_cam: np.ndarray, gt: np.ndarray) -> dict:
    import torch
    pred = torch.from_numpy(np.linalg.inv(world_from_cam)[:, :3, :3].copy())
    truth = torch.from_numpy(np.linalg.inv(gt)[:, :3, :3].copy())
    return relative_rotation_errors(pred, truth)


def cloud_errors(run: Path, scene: Path, world_from_cam: np.ndarray, gt: np.ndarray) -> dict:
    import open3d as o3d
    fused = o3d.io.read_point_cloud(str(run / "fused.ply"))
    truth = o3d.io.read_point_cloud(str(scene / "seq-01" / "gt_cloud.ply"))
    gt_pts = np.asarray(truth.points)
    diagonal = float(np.linalg.norm(gt_pts.max(0) - gt_pts.min(0)))
    T = sim3.weighted_umeyama(world_from_cam[:, :3, 3], gt[:, :3, 3])
    fused.transform(T)
    icp = o3d.pipelines.registration.registration_icp(
        fused, truth, 0.02 * diagonal, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint())
    fused.transform(icp.transformation)
    acc = np.asarray(fused.compute_point_cloud_distance(truth)).mean()
    comp = np.asarray(truth.compute_point_cloud_distance(fused)).mean()
    return {"diagonal": diagonal, "acc": acc, "comp": comp, "acc_pct": 100 * acc / diagonal,
            "comp_pct": 100 * comp / diagonal, "icp_fitness": icp.fitness}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="outputs/bench-track")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--video", type=Path, default=None, help="a make-scene folder with video.mp4 (module docstring)")
    args = ap.parse_args()
    out = Path(args.run)
    cli = str(Path(sys.executable).with_name("ghost-pipe"))
    if args.video is not None:
        scene, run = args.video, out / "video"
        if not (run / "fused.ply").is_file():
            subprocess.run([cli, "run", str(scene / "video.mp4"), "--name", "video", "--root", str(out),
                            "--no-progress"], check=True)
    else:
        if not (out / "demo" / "demo_summary.json").is_file():
            subprocess.run([cli, "demo", "--out", str(out), "--frames", str(args.frames), "--no-progress"],
                           check=True)
        run, scene = out / "demo", out / "scene"
    seconds = stage_seconds(run)
    track = json.loads((run / "track" / "track.json").read_text())
    if not (run / "track" / "cam_from_world.npy").is_file():
        raise SystemExit(f"the track stage kept the camera head's cameras: {track['source_reason']}")
    metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").is_file() else {}
    true_focal = json.loads((scene / "scene.json").read_text())["intrinsic"][0][0]     # source pixels
    cams = np.load(run / "track" / "cam_from_world.npy")
    gt = gt_poses(scene, len(cams))
    extent = float(np.linalg.norm(np.ptp(gt[:, :3, 3], axis=0)))
    import pyarrow.parquet as pq
    head = np.asarray(pq.read_table(run / "stream" / "parts").column("cam_from_world").to_pylist()).reshape(-1, 4, 4)
    finite = np.isfinite(head).all(axis=(1, 2))
    rows = []
    for name, cam, keep in (("tracked", cams, np.ones(len(cams), bool)), ("head", head, finite)):
        world = np.linalg.inv(cam[keep])
        traj = trajectory_errors(world, gt[keep])
        rot = rotation_errors(world, gt[keep])
        rows.append((name, traj["ate_rmse"], 100 * traj["ate_rmse"] / extent, rot["all_pairs"], rot["consecutive"],
                     int(keep.sum())))
    cloud = cloud_errors(run, scene, np.linalg.inv(cams), gt)
    cal = track["intrinsics"]
    print(f"track {seconds['track']:.2f} s, stream {seconds['stream']:.2f} s: "
          f"{100 * seconds['track'] / seconds['stream']:.1f} % of the stream")
    print(f"focal {cal.get('focal_px', float('nan')):.1f} px self-calibrated, true {true_focal:.1f} px "
          f"({100 * (cal.get('focal_px', true_focal) / true_focal - 1):+.1f} %); source {track['source']}: "
          f"{track['source_reason']}; edges failed {track['edges_failed']}")
    print(f"path extent (GT centres' bounding-box diagonal) {extent:.3f} m")
    print("\n| cameras | ATE m | ATE % of extent | rotation all pairs deg | consecutive deg | frames |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.4f} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.3f} | {r[5]} |")
    rec = metrics.get("reconstruction", {})
    if rec:
        diag = cloud["diagonal"]
        print(f"\nevaluate ({metrics.get('frames_evaluated')} frames, source {metrics.get('source')}): "
              f"Acc {rec['acc']:.4f} m ({100 * rec['acc'] / diag:.2f} %), Comp {rec['comp']:.4f} m "
              f"({100 * rec['comp'] / diag:.2f} %) of the {diag:.2f} m diagonal")
    print(f"\nfused cloud vs GT cloud: Acc {cloud['acc']:.4f} m ({cloud['acc_pct']:.2f} %), Comp {cloud['comp']:.4f} m "
          f"({cloud['comp_pct']:.2f} %), ICP fitness {cloud['icp_fitness']:.3f}")


if __name__ == "__main__":
    main()
