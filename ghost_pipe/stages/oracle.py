"""The oracle predictor: ground truth in place of the model's outputs, through the same stream stage.

`[model] predictor = "oracle"` on an input with ground truth (the synthetic scenes, 7-Scenes, NRGBD, Bonn) streams
each decoded frame's GT depth, the GT points and cameras expressed in the first decoded frame's camera (the
model's world frame), and the GT intrinsics on the model's pixel grid, in the model's output types. Chunks,
snapshots, Parquet, fuse, mesh, evaluate and export then run on geometry whose right answer is known: a check
of everything after the model, for tests and for users checking a set-up.

Units are the GT's (metres), not normalised; confidences are 2 where GT depth is valid and 1 elsewhere, and
invalid pixels have depth 0 (TSDF integration skips them) and non-finite points (fusion drops them). There is
no KV cache: the oracle runs with policy "full", and its state is the frame counter alone.

Head noise (`[oracle] head_noise_*`, 0 by default): each frame's camera alone perturbed, independently, the
depth and points left exact: a weak camera head over good geometry (the built-in demo model's), what the
track stage (stages/track.py) must see through.

Drift (`[oracle] drift_*`, all 0 by default: the exact ground truth, the same bytes as without drift): a
seeded random walk of Sim(3) errors that grows along the path, as a streaming model's drift does. Each frame
adds an increment about the current (drifted) camera centre: a rotation of `drift_rotation_deg` / 100
degrees about an axis, a translation of `drift_translation` / 100 x the scene scale (frame 0's median GT
depth) along a direction, and a log-scale step of +-`drift_scale` / 100; axis, direction and the scale
step's sign wander slowly (seeded by `drift_seed`), so the error after 100 frames is about the given
figures and keeps growing. Frame t's points are the drift D_t applied to its GT points, its depth is s_t
times the GT depth, its camera the GT camera seen from the drifted world (still rigid): a consistent
prediction in a slowly warped world, which only loop closure can undo. `window_outputs` answers a short
window of frames without drift, in the first window frame's GT camera: what a fresh run of a model (no
state) gives, locally consistent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from ghost_pipe.datasets.frame import DatasetError, IndexedFrameSource
from ghost_pipe.model import StepOutput, StreamState
from ghost_pipe.model.kv_cache import KVCache
from ghost_pipe.model.pose_encoding import rotation_to_quat
from ghost_pipe.stages import sim3
from ghost_pipe.stages.context import StageError
from ghost_pipe.io.run_folder import FRAMES_TABLE
from ghost_pipe.stages.inputs import DecodeParams, open_source
from ghost_pipe.stages.evaluate import gt_at_model_resolution
from ghost_pipe.stages.params import param

VALID_CONF, INVALID_CONF = 2.0, 1.0
DRIFT_WANDER = 0.05        # radians per frame the drift's axis, direction and scale phase wander by


@dataclass(frozen=True)
class OracleParams:
    """[oracle]: the oracle predictor's seeded drift (module docstring); only read with predictor = "oracle"."""

    drift_rotation_deg: float = param(0.0, "degrees of rotation drift per 100 frames")
    drift_translation: float = param(0.0, "translation drift per 100 frames, a fraction of the scene scale")
    drift_scale: float = param(0.0, "scale drift per 100 frames (0.02: 2 %)")
    drift_seed: int = param(0, "seed of the drift's random walk (its axis, direction and scale phase)")
    # A weak camera head (the demo model's): every frame's camera alone is off, the depth and points are not.
    head_noise_rotation_deg: float = param(0.0, "standard deviation of each frame's camera-head rotation noise "
                                                "(the camera only: depth and points stay exact), degrees")
    head_noise_translation: float = param(0.0, "the same for its translation, a fraction of the scene scale")

    def validate(self) -> None:
        if min(self.drift_rotation_deg, self.drift_translation, self.drift_scale, self.head_noise_rotation_deg,
               self.head_noise_translation) < 0:
            raise ValueError("[oracle] drift_* and head_noise_* must be >= 0")

    @property
    def noisy_head(self) -> bool:
        return bool(self.head_noise_rotation_deg or self.head_noise_translation)

    @property
    def drifts(self) -> bool:
        return bool(self.drift_rotation_deg or self.drift_translation or self.drift_scale)


def _wander(rng: np.random.Generator, n: int) -> np.ndarray:
    """n unit vectors, each a small random turn of the one before."""
    out = np.empty((n, 3))
    v = rng.normal(size=3)
    for i in range(n):
        v = v / np.linalg.norm(v)
        out[i] = v
        v = v + DRIFT_WANDER * rng.normal(size=3)
    return out


def drift_walk(p: OracleParams, camera_centres: np.ndarray, scene_scale: float) -> np.ndarray:
    """The drift D_t [n, 4, 4] (Sim(3), module docstring) of frames with true camera centres [n, 3] (in the
    model's world); D_0 = identity."""
    n = len(camera_centres)
    rng = np.random.default_rng(p.drift_seed)
    axes, directions = _wander(rng, n), _wander(rng, n)
    phase = rng.choice([0.0, np.pi]) + np.cumsum(DRIFT_WANDER * rng.normal(size=n))
    drift = np.empty((n, 4, 4))
    drift[0] = np.eye(4)
    for t in range(1, n):
        centre = sim3.apply(drift[t - 1], camera_centres[t])
        rotation = sim3.so3_exp(np.deg2rad(p.drift_rotation_deg / 100.0) * axes[t])
        scale = float(np.exp(p.drift_scale / 100.0 * np.cos(phase[t])))
        step = sim3.matrix(scale, rotation, centre - scale * rotation @ centre
                           + p.drift_translation / 100.0 * scene_scale * directions[t])
        drift[t] = step @ drift[t - 1]
    return drift


def head_noise(p: OracleParams, n: int, scene_scale: float) -> np.ndarray:
    """[n, 4, 4] rigid perturbations of each frame's camera (independent, seeded by drift_seed + 1; frame 0's the
    identity: the world stays frame 0's camera): rotation about a random axis by N(0, head_noise_rotation_deg),
    translation N(0, head_noise_translation x scene_scale) per axis."""
    rng = np.random.default_rng(p.drift_seed + 1)
    out = np.repeat(np.eye(4)[None], n, axis=0)
    for t in range(1, n):
        out[t, :3, :3] = sim3.so3_exp(np.deg2rad(p.head_noise_rotation_deg) * rng.normal(size=3) / math.sqrt(3))
        out[t, :3, 3] = p.head_noise_translation * scene_scale * rng.normal(size=3)
    return out


class OraclePredictor:
    """`new_state()` and `step(image, state)` as StreamVGGT's, answering from the input's ground truth."""

    has_kv_cache = False

    def __init__(self, run_dir: str | Path, input_path: str | Path, input_kind: str, decode: DecodeParams,
                 params: OracleParams | None = None) -> None:
        try:
            source, kind = open_source(input_path, input_kind)
        except DatasetError as exc:
            raise StageError(str(exc)) from None
        if not isinstance(source, IndexedFrameSource):
            raise StageError(f"{input_path}: the oracle needs ground truth read by frame index; input kind "
                             f"{kind!r} has none")
        self.source, self.decode = source, decode
        table = pq.read_table(Path(run_dir) / FRAMES_TABLE,
                              columns=["source_frame_index", "height_px", "width_px"]).to_pylist()
        self.source_index = [row["source_frame_index"] for row in table]
        self.height, self.width = table[0]["height_px"], table[0]["width_px"]
        self.first_from_world = self._pose(0)
        self.device = torch.device("cpu")
        self.compute_dtype = "ground truth (no model)"
        self.params = params or OracleParams()
        self.drift = None
        if self.params.drifts:
            self.compute_dtype = "ground truth with seeded drift (no model)"
            centres = np.stack([sim3.inverse(self._pose(t) @ np.linalg.inv(self.first_from_world))[:3, 3]
                                for t in range(len(self.source_index))])
            depth, _ = self._gt(0)
            self.drift = drift_walk(self.params, centres, float(np.median(depth[depth > 0])))
        self.head_noise = None
        if self.params.noisy_head:
            self.compute_dtype = "ground truth with a noisy camera head (no model)"
            depth, _ = self._gt(0)
            self.head_noise = head_noise(self.params, len(self.source_index), float(np.median(depth[depth > 0])))

    def _pose(self, frame_index: int) -> np.ndarray:
        pose = self.source[self.source_index[frame_index]].cam_from_world
        if pose is None or not np.all(np.isfinite(pose)):
            raise StageError(f"{self.source.path if hasattr(self.source, 'path') else 'input'}: frame "
                             f"{self.source_index[frame_index]} has no finite GT pose; the oracle needs one per frame")
        return np.asarray(pose, dtype=np.float64)

    def new_state(self, policy=None, image_size=None) -> StreamState:
        """The frame counter alone: no KV cache, so no policy is bound (the job spec allows only "full")."""
        return StreamState(cache=KVCache([]), camera_cache=KVCache([]), device="cpu")

    def _gt(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        frame = self.source[self.source_index[t]]
        depth, K = gt_at_model_resolution(frame, self.decode, self.height, self.width)
        if K is None:
            raise StageError(f"frame {self.source_index[t]}: no GT intrinsics; the oracle needs them")
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0), K

    def geometry(self, t: int, reference_from_world: np.ndarray, drift: np.ndarray | None = None) -> dict:
        """Frame t's depth, K, points, confidence and cam_from_reference in the world of the camera
        `reference_from_world` (GT units), moved by the Sim(3) `drift` when given (module docstring)."""
        depth, K = self._gt(t)
        valid = depth > 0
        cam_from_ref = self._pose(t) @ np.linalg.inv(reference_from_world)
        v, u = np.meshgrid(np.arange(self.height, dtype=np.float64), np.arange(self.width, dtype=np.float64),
                           indexing="ij")
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], axis=-1)
        rotation, translation = cam_from_ref[:3, :3], cam_from_ref[:3, 3]
        points = (cam - translation) @ rotation                    # R^T (X_cam - t), row vectors
        if drift is not None:
            points = sim3.apply(drift, points)
            cam_from_ref = sim3.correct_camera(cam_from_ref, drift)
            depth = depth * sim3.parts(drift)[0]
        points[~valid] = np.nan
        conf = np.where(valid, VALID_CONF, INVALID_CONF)
        return {"depth": depth, "K": K, "points": points, "conf": conf, "cam_from_world": cam_from_ref}

    def window_outputs(self, frames: list[int]) -> list[dict]:
        """Frames answered as one fresh run would answer them: no drift, in the first frame's GT camera."""
        reference = self._pose(frames[0])
        return [self.geometry(t, reference) for t in frames]

    def retrieval_descriptor(self, image: torch.Tensor) -> np.ndarray:
        """The oracle has no encoder tokens: its retrieval descriptor is the image's own (stages/retrieval.py)."""
        from ghost_pipe.stages.retrieval import image_descriptor
        return image_descriptor(image)

    @torch.no_grad()
    def step(self, image: torch.Tensor, state: StreamState) -> StepOutput:
        t = state.frames_seen
        g = self.geometry(t, self.first_from_world, None if self.drift is None else self.drift[t])
        depth, K, points, conf, cam_from_first = g["depth"], g["K"], g["points"], g["conf"], g["cam_from_world"]
        if self.head_noise is not None:
            cam_from_first = self.head_noise[t] @ cam_from_first
        rotation = cam_from_first[:3, :3]
        extrinsic = torch.from_numpy(cam_from_first[:3, :4]).float()
        quat = rotation_to_quat(torch.from_numpy(rotation).float())
        fov_h = 2.0 * math.atan((self.height / 2.0) / K[1, 1])
        fov_w = 2.0 * math.atan((self.width / 2.0) / K[0, 0])
        pose_enc = torch.cat([extrinsic[:, 3], quat, torch.tensor([fov_h, fov_w])]).float()
        state.frames_seen = t + 1
        grid = 14                                                    # signals only: a 14-pixel token grid
        return StepOutput(
            depth=torch.from_numpy(depth).float(), depth_conf=torch.from_numpy(conf).float(),
            points=torch.from_numpy(points).float(), points_conf=torch.from_numpy(conf).float(),
            pose_enc=pose_enc, extrinsic=extrinsic, intrinsic=torch.from_numpy(K).float(),
            patch_tokens=torch.zeros((self.height // grid) * (self.width // grid), 1), frame_index=t,
            patch_size=grid,
        )
