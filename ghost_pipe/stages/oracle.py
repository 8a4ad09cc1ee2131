"""The oracle predictor: ground truth in place of the model's outputs, through the same stream stage.

`[model] predictor = "oracle"` on an input with ground truth (the synthetic scenes, 7-Scenes, NRGBD, Bonn) streams
each decoded frame's GT depth, the GT points and cameras expressed in the first decoded frame's camera (the
model's world frame), and the GT intrinsics on the model's pixel grid, in the model's output types. Chunks,
snapshots, Parquet, fuse, mesh, evaluate and export then run on geometry whose right answer is known: a check
of everything after the model, for tests and for users checking a set-up.

Units are the GT's (metres), not normalised; confidences are 2 where GT depth is valid and 1 elsewhere, and
invalid pixels have depth 0 (TSDF integration skips them) and non-finite points (fusion drops them). There is
no KV cache: the oracle runs with policy "full", and its state is the frame counter alone.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from ghost_pipe.datasets.frame import DatasetError, IndexedFrameSource
from ghost_pipe.model import StepOutput, StreamState
from ghost_pipe.model.kv_cache import KVCache
from ghost_pipe.model.pose_encoding import rotation_to_quat
from ghost_pipe.stages.context import StageError
from ghost_pipe.io.run_folder import FRAMES_TABLE
from ghost_pipe.stages.decode import DecodeParams, open_source
from ghost_pipe.stages.evaluate_stage import gt_at_model_resolution

VALID_CONF, INVALID_CONF = 2.0, 1.0


class OraclePredictor:
    """`new_state()` and `step(image, state)` as StreamVGGT's, answering from the input's ground truth."""

    has_kv_cache = False

    def __init__(self, run_dir: str | Path, input_path: str | Path, input_kind: str, decode: DecodeParams) -> None:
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

    def _pose(self, frame_index: int) -> np.ndarray:
        pose = self.source[self.source_index[frame_index]].cam_from_world
        if pose is None or not np.all(np.isfinite(pose)):
            raise StageError(f"{self.source.path if hasattr(self.source, 'path') else 'input'}: frame "
                             f"{self.source_index[frame_index]} has no finite GT pose; the oracle needs one per frame")
        return np.asarray(pose, dtype=np.float64)

    def new_state(self, policy=None, image_size=None) -> StreamState:
        """The frame counter alone: no KV cache, so no policy is bound (the job spec allows only "full")."""
        return StreamState(cache=KVCache([]), camera_cache=KVCache([]), device="cpu")

    @torch.no_grad()
    def step(self, image: torch.Tensor, state: StreamState) -> StepOutput:
        t = state.frames_seen
        frame = self.source[self.source_index[t]]
        depth, K = gt_at_model_resolution(frame, self.decode, self.height, self.width)
        if K is None:
            raise StageError(f"frame {self.source_index[t]}: no GT intrinsics; the oracle needs them")
        valid = np.isfinite(depth) & (depth > 0)
        depth = np.where(valid, depth, 0.0)
        # Camera i in the model's world (frame 0's camera): cam_i_from_first = cam_i_from_world world_from_first.
        cam_from_first = self._pose(t) @ np.linalg.inv(self.first_from_world)
        v, u = np.meshgrid(np.arange(self.height, dtype=np.float64), np.arange(self.width, dtype=np.float64),
                           indexing="ij")
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], axis=-1)
        rotation, translation = cam_from_first[:3, :3], cam_from_first[:3, 3]
        points = (cam - translation) @ rotation                    # R^T (X_cam - t), row vectors
        points[~valid] = np.nan
        conf = np.where(valid, VALID_CONF, INVALID_CONF)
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
